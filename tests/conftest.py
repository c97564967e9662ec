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


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RedBlueDoors-6x6, two oracle episodes: a handful of distinct contexts."""
    out = tmp_path_factory.mktemp("tiny") / "rbd"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=2, policy="oracle", seed=3))
    return out


@pytest.fixture(scope="session")
def labelled(tiny: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tiny`` labelled by the real embedded model (one round)."""
    import shutil

    from llm4marl.pipeline.label import LabelConfig, label

    out = tmp_path_factory.mktemp("labelled") / "rbd"
    shutil.copytree(tiny, out)
    label(LabelConfig(data=out, rounds=1))
    return out
