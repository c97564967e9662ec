"""Writing files so that nothing is ever half-written: every file is written under a temporary name
beside its final one (the writer's host and pid in the name), flushed to disk and renamed over it."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from llm4marl.datasets.format import TMP_SUFFIX

STATS_KEY = b"llm4marl.stats"


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be opened
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _tmp_prefix(path: Path) -> str:
    # the owner's host and pid are in the name: only a dead writer's leftovers are ever removed
    return f".{path.name}.{socket.gethostname()}.{os.getpid()}."


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this host is alive."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


def atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Create ``path`` so that readers see the old file or the new one, never a part of it:
    ``write(tmp)`` fills a temporary file beside it, which is flushed to disk and renamed."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_tmp_prefix(path), suffix=TMP_SUFFIX)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # as open() would make it: mkstemp's 0600 would hide shared datasets
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


STATS_KEY = b"llm4marl.stats"


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def atomic_write_parquet(path: Path, table: pa.Table, stats: dict[str, Any] | None = None) -> str:
    """Write a Parquet part atomically; ``stats`` travel in its footer (the manifest can be rebuilt
    from the parts alone). Returns the sha256 of the file written."""
    if stats is not None:
        meta = dict(table.schema.metadata or {})
        meta[STATS_KEY] = json.dumps(stats).encode()
        table = table.replace_schema_metadata(meta)
    digest = ""

    def write(tmp: str) -> None:
        nonlocal digest
        pq.write_table(table, tmp, compression="zstd")
        digest = file_sha256(tmp)

    atomic_write(path, write)
    return digest


def read_parquet(path: Path) -> pa.Table:
    """A Parquet file read in one go. ``pq.read_table(path)`` opens the path more than once, so a file
    replaced meanwhile (:func:`atomic_write_parquet` of a live run's metrics) can be read torn; the
    bytes read at once are one version or the other."""
    return pq.read_table(pa.BufferReader(path.read_bytes()))

