"""The run folder ``train`` writes, and its checkpoints.

    RUN/
      config.json             the resolved TrainConfig (plain JSON)
      metrics.parquet         one row per iteration
      checkpoint-latest.pt    networks, optimiser, value normaliser, RNG state, counters
      checkpoint-best.pt      the same, at the best periodic greedy evaluation
      envs-latest.json        each env's episode so far (resuming replays it)
      eval.json               what ``llm4marl eval RUN`` measured
      .train.lock             held while a ``train`` writes here: who it is (host, pid, since when)

Run folders are shared (tarred, copied, downloaded), so a checkpoint is data, never code: it holds
only tensors and plain Python values (dicts, lists, numbers, strings) and is read with
``torch.load(weights_only=True)``, which refuses anything else. A checkpoint that holds other
objects -- a pickle payload that would run a command when unpickled -- is refused with one line,
before anything in it runs. Checkpoints written by earlier llm4marl versions hold only such values
and load unchanged.

One run folder has one writer at a time: ``train`` holds ``.train.lock`` (an exclusive ``flock``, which
the kernel drops when the process dies, so a crashed trainer never leaves a folder locked) and a
second trainer of the same folder is refused with the first one's host and pid.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pickle
import socket
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from llm4marl.datasets.files import atomic_write, read_parquet
from llm4marl.errors import UserError

CONFIG, METRICS, LATEST, BEST = "config.json", "metrics.parquet", "checkpoint-latest.pt", "checkpoint-best.pt"
STATE = "envs-latest.json"
EVAL_FILE = "eval.json"
TRAIN_LOCK = ".train.lock"
CHECKPOINTS = {"latest": LATEST, "best": BEST}


def checkpoint_path(run: Path, which: str = "latest") -> Path:
    if which not in CHECKPOINTS:
        raise UserError(f"--checkpoint must be latest or best, not {which!r}.")
    return run / CHECKPOINTS[which]


@contextlib.contextmanager
def training_lock(run: Path) -> Iterator[None]:
    """Hold ``run`` for one trainer; raise a :class:`UserError` naming the holder if another has it."""
    try:
        handle = open(run / TRAIN_LOCK, "a+")  # noqa: SIM115 -- held for the whole block
    except OSError as e:
        raise UserError(f"cannot write in {run} ({e.strerror}).") from None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise UserError(
                f"{run} is being trained right now ({holder}): two trainers of one run folder would overwrite "
                "each other's checkpoints. Wait for it to end or stop it, then --resume; or train into another --out."
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"host {socket.gethostname()}, pid {os.getpid()}, since "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime())}\n")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (tensors and plain values only) atomically."""
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint without running any code it may carry.

    Only tensors and plain values are unpickled; anything else (a class, a function, a
    ``__reduce__`` payload) makes this raise a :class:`UserError` before it is built."""
    if not zipfile.is_zipfile(path):
        raise UserError(f"cannot read the checkpoint {path}: it is damaged or not an llm4marl checkpoint.")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = [line.strip() for line in str(e).splitlines() if "GLOBAL" in line or "nsupported" in line]
        what = found[0] if found else "an object that is not data"
        raise UserError(
            f"refusing to load {path}: it holds Python objects besides weights and plain data ({what}), "
            "which could run code when loaded; llm4marl never writes such checkpoints. Delete it, or retrain."
        ) from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError) as e:
        raise UserError(f"cannot read the checkpoint {path} ({str(e).splitlines()[0] if str(e) else e!r}); "
                        "it is damaged or not an llm4marl checkpoint.") from None
    if not isinstance(state, dict) or "actor" not in state:
        raise UserError(f"{path} is not an llm4marl checkpoint (it holds no actor weights).")
    return state


def read_metrics(run: Path) -> list[dict[str, Any]]:
    """The run's metrics rows ([] before its first iteration), whole even while a trainer rewrites them."""
    return read_parquet(run / METRICS).to_pylist() if (run / METRICS).is_file() else []


def read_config(run: Path, need: str = LATEST) -> dict[str, Any]:
    """The run's config.json, checking ``need`` (a file of the run) exists."""
    if not (run / CONFIG).is_file() or not (run / need).is_file():
        raise UserError(f"{run} is not a training run with a {need} (train one with `llm4marl train`).")
    try:
        config = json.loads((run / CONFIG).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{run / CONFIG} is corrupt ({e}).") from None
    if not isinstance(config, dict) or "env" not in config:
        raise UserError(f"{run / CONFIG} is not a training config.")
    return config
