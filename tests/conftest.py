"""Shared fixtures: small real datasets, made once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from llm4marl.pipeline.collect import CollectConfig, collect


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A RedBlueDoors-6x6 dataset of 8 skills episodes (real collect, real files)."""
    out = tmp_path_factory.mktemp("data") / "rbd"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=8, policy="skills", seed=0))
    return out
