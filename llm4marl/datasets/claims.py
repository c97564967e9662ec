"""Claims: who is labelling which situations right now, so that any number of writers of the same
teacher on one store (two ``label`` runs, refreshing trainings) never do or store the same work twice.

A writer claims a batch of contexts under the store's lock (``DATA/.claims/{teacher}-{host}-{pid}-
{random}.json``), labels them, and writes the parts and drops the claim under the lock again. Other
writers skip contexts a live claim holds. A claim is stale -- ignored and removed -- when its process
is gone (same host) or when it has not been touched for ``CLAIM_TTL_S`` seconds (any host: a writer
touches its claim after every context), so a crashed claimant never blocks a later run for long.
Every function here must be called with the store locked (:meth:`Dataset.locked`).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from llm4marl.datasets.files import atomic_write_bytes, pid_alive
from llm4marl.datasets.store import Dataset

CLAIMS = ".claims"
CLAIM_TTL_S = 600.0


@dataclass(frozen=True)
class Claim:
    path: Path
    owner: str          # "host pid N"
    contexts: frozenset[str]

    def touch(self) -> None:
        """Say this claim's owner is alive and working."""
        with contextlib.suppress(OSError):
            os.utime(self.path)


def _owner() -> tuple[str, int]:
    return socket.gethostname(), os.getpid()


def _stale(host: str, pid: int, age_s: float, ttl_s: float) -> bool:
    if host == socket.gethostname() and not pid_alive(pid):
        return True
    return age_s > ttl_s


def held_by_others(dataset: Dataset, teacher_id: str, ttl_s: float = CLAIM_TTL_S) -> dict[str, str]:
    """context_id -> owner, for the live claims of other processes on ``teacher_id``'s labels.
    Stale claims are removed on the way."""
    directory = dataset.root / CLAIMS
    if not directory.is_dir():
        return {}
    me = _owner()
    held: dict[str, str] = {}
    now = time.time()
    for path in directory.glob(f"{teacher_id}-*.json"):
        try:
            blob = json.loads(path.read_text())
            host, pid, contexts = str(blob["host"]), int(blob["pid"]), blob["contexts"]
            age = now - path.stat().st_mtime
        except (OSError, ValueError, KeyError, TypeError):
            continue  # being written, or removed meanwhile; never a reason to fail
        if (host, pid) == me:
            continue
        if _stale(host, pid, age, ttl_s):
            with contextlib.suppress(OSError):
                path.unlink()
            continue
        for cid in contexts:
            held[cid] = f"{host} pid {pid}"
    return held


def take(dataset: Dataset, teacher_id: str, contexts: list[str]) -> Claim:
    """Claim ``contexts`` for this process."""
    host, pid = _owner()
    directory = dataset.root / CLAIMS
    directory.mkdir(exist_ok=True)
    path = directory / f"{teacher_id}-{host}-{pid}-{uuid.uuid4().hex[:8]}.json"
    atomic_write_bytes(path, json.dumps({"host": host, "pid": pid, "teacher_id": teacher_id,
                                         "contexts": list(contexts)}).encode())
    return Claim(path, f"{host} pid {pid}", frozenset(contexts))


def release(claim: Claim) -> None:
    with contextlib.suppress(OSError):
        claim.path.unlink()
