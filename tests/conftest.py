"""Shared fixtures: small real datasets, made once per session."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from llm4marl.pipeline.backends import LlamaCppBackend, default_model_path
from llm4marl.pipeline.collect import CollectConfig, collect


@pytest.fixture(scope="session")
def llm() -> LlamaCppBackend:
    """The embedded model in this process, loaded once."""
    return LlamaCppBackend()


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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def server():
    """A real llama-cpp-python server with the embedded model on loopback (n_ubatch 1: the server
    cannot be told to skip the AMX kernels that crash on these CPUs, see NOTES.md)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "llama_cpp.server", "--model", str(default_model_path()),
                             "--host", "127.0.0.1", "--port", str(port), "--n_ctx", "2048", "--n_ubatch", "1",
                             "--n_threads", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 180
    while time.time() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                break
        except OSError:
            time.sleep(0.3)
    yield url
    proc.terminate()
    proc.wait(timeout=20)
