"""Opening, creating and writing datasets (format in :mod:`llm4marl.datasets.format`).

Nothing is lost and nothing is half-written: every file (part or manifest) is written under a
temporary name in its own directory, flushed to disk and renamed over its final name. The manifest
is written after each part, and a dataset is reconciled with its parts when opened: a part that
landed just before a kill is counted, temporary files left by a kill are removed. So after Ctrl-C or
``kill -9`` only whole parts remain, and the manifest's counts match them.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import tempfile
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from llm4marl import __version__
from llm4marl.datasets.card import DEFAULT_LICENSE, write_card
from llm4marl.datasets.files import STATS_KEY, atomic_write_bytes, atomic_write_parquet, file_sha256, pid_alive
from llm4marl.datasets.format import (
    LABELS,
    MANIFEST,
    OBSERVATION_PART_RE,
    OBSERVATIONS,
    PART_GLOB,
    PART_NAME_RE,
    SCHEMA_VERSION,
    TABLES,
    TMP_SUFFIX,
)
from llm4marl.errors import UserError

LOCK = ".lock"


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _remove_orphan_tmp(root: Path) -> None:
    host = socket.gethostname()
    for tmp in [*root.glob(f".*{TMP_SUFFIX}"), *(p for t in TABLES for p in (root / t).glob(f".*{TMP_SUFFIX}"))]:
        head, pid, _random, _suffix = [*tmp.name.rsplit(".", 3), "", "", ""][:4]
        if not pid.isdigit() or not head.endswith(f".{host}") or pid_alive(int(pid)):
            continue
        with contextlib.suppress(OSError):
            tmp.unlink()


def _ensure_directory(root: Path) -> None:
    if root.exists() and not root.is_dir():
        raise UserError(f"{root} is a file, not a directory: give --out a directory (new or a dataset).")
    try:
        root.mkdir(parents=True, exist_ok=True)
        for table in TABLES:
            (root / table).mkdir(exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=root, prefix=".write-probe.", suffix=TMP_SUFFIX)
        os.close(fd)
        os.unlink(probe)
    except NotADirectoryError:
        raise UserError(f"cannot create {root}: a part of that path is a file, not a directory.") from None
    except OSError as e:
        raise UserError(f"cannot write to {root} ({e.strerror}): choose a writable --out.") from None


def _check_part_file(path: Path) -> None:
    """A part of a dataset is a plain file with a plain name: a shared dataset can never make a
    stage read outside its directory (a symbolic link) or smuggle SQL into a DuckDB view (a quote)."""
    if not PART_NAME_RE.match(path.name):
        raise UserError(f"{path.parent} holds a part named {path.name!r}, which is not a name this tool writes "
                        "(letters, digits, '_', '.', '-'); rename or remove it.")
    if path.is_symlink() or not path.is_file():
        raise UserError(f"{path} is a symbolic link or not a plain file; a dataset holds its parts as plain files "
                        "(copy the file in place of the link, e.g. `cp --remove-destination \"$(readlink -f P)\" P`).")


def _part_entry(path: Path) -> dict[str, Any]:
    """The manifest entry of a part, read from its footer."""
    try:
        meta = pq.read_metadata(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise UserError(f"part {path} is corrupt ({e}); delete it and rerun the stage.") from None
    kv = meta.metadata or {}
    stats = json.loads(kv[STATS_KEY]) if STATS_KEY in kv else {}
    return {**stats, "rows": meta.num_rows, "sha256": file_sha256(path)}


class Dataset:
    """A dataset directory and its manifest. Use :meth:`open` or :meth:`create`."""

    def __init__(self, root: Path, manifest: dict[str, Any]) -> None:
        self.root = root
        self.manifest = manifest
        self._lock_depth = 0

    # -- lifecycle --------------------------------------------------------------------------------
    @classmethod
    def open(cls, root: str | Path) -> Dataset:
        """Open an existing dataset, reconciling its manifest with the parts on disk."""
        root = Path(root)
        path = root / MANIFEST
        if not root.exists():
            raise UserError(f"no dataset at {root}: the directory does not exist (run `llm4marl collect` first).")
        if not path.is_file():
            raise UserError(f"{root} is not a dataset: it has no {MANIFEST} (run `llm4marl collect --out {root}`).")
        try:
            manifest = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise UserError(f"{path} is corrupt ({e}); restore it or rebuild the dataset.") from None
        version = manifest.get("schema_version") if isinstance(manifest, dict) else None
        if version != SCHEMA_VERSION:
            raise UserError(
                f"{root} has dataset schema version {version!r}; this llm4marl ({__version__}) reads version "
                f"{SCHEMA_VERSION}. Use a matching llm4marl or re-collect the dataset."
            )
        dataset = cls(root, manifest)
        dataset.reconcile()
        return dataset

    @classmethod
    def create(cls, root: str | Path, env: dict[str, Any], option_vocabulary: list[str],
               text_version: int = 1) -> Dataset:
        """Open the dataset at ``root`` for appending, or create it. ``env`` is ``{"id", "kwargs"}``;
        an existing dataset must hold the same env, kwargs, option vocabulary and text version."""
        root = Path(root)
        _ensure_directory(root)
        if (root / MANIFEST).exists():
            dataset = cls.open(root)
            have = dataset.manifest["env"]
            if have != env:
                raise UserError(
                    f"{root} holds a dataset of {have['id']} {have['kwargs']}; this run is for {env['id']} "
                    f"{env['kwargs']}. Use another --out, or the same --env and options."
                )
            if dataset.manifest["option_vocabulary"] != list(option_vocabulary):
                raise UserError(f"{root} was made with another option vocabulary; use another --out.")
            if dataset.text_version != text_version:
                raise UserError(f"{root} holds text version {dataset.text_version} situations; this run writes "
                                f"version {text_version}. Use --text {dataset.text_version} or another --out.")
            return dataset
        leftovers = [p for t in TABLES for p in (root / t).glob(PART_GLOB)]
        if leftovers:
            raise UserError(
                f"{root} has parts but no {MANIFEST}: it is not a dataset this tool wrote; use another --out.")
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "created_by": f"llm4marl {__version__}",
            "created_at": now_iso(),
            "env": env,
            "license": DEFAULT_LICENSE,
            "option_vocabulary": list(option_vocabulary),
            "text_version": text_version,
            "runs": {},
            "parts": {t: {} for t in TABLES},
            "counts": {},
        }
        dataset = cls(root, manifest)
        dataset._recount()
        dataset.save()
        return dataset

    @property
    def text_version(self) -> int:
        """Which text c(s) its rows hold (:mod:`llm4marl.pipeline.text`); datasets older than the
        field hold version 1."""
        return int(self.manifest.get("text_version", 1))

    # -- parts ------------------------------------------------------------------------------------
    def part_paths(self, table: str) -> list[Path]:
        return sorted((self.root / table).glob(PART_GLOB))

    @contextlib.contextmanager
    def locked(self) -> Iterator[dict[str, Any]]:
        """Read-modify-write the manifest under an exclusive lock, so that several writers (label
        shards, say) never lose each other's updates. Yields the freshly read manifest. Re-entrant:
        a block inside another one shares its lock, and the manifest is saved when the outer ends."""
        if self._lock_depth:
            self._lock_depth += 1
            try:
                yield self.manifest
            finally:
                self._lock_depth -= 1
            return
        with open(self.root / LOCK, "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            self._lock_depth = 1
            try:
                with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
                    self.manifest = json.loads((self.root / MANIFEST).read_text())
                yield self.manifest
                self._recount()
                self.save()
            finally:
                self._lock_depth = 0
                fcntl.flock(lock, fcntl.LOCK_UN)

    def write_part(self, table: str, name: str, data: pa.Table, stats: dict[str, Any] | None = None) -> Path:
        """Write one part atomically, then record it (and its ``stats``) in the manifest."""
        path = self.root / table / name
        if path.exists():
            raise FileExistsError(f"part {path} exists already")
        entry = {"rows": data.num_rows, **(stats or {})}
        digest = atomic_write_parquet(path, data, entry)
        with self.locked() as manifest:
            manifest["parts"][table][name] = {**entry, "sha256": digest}
        return path

    def remove_part(self, table: str, name: str) -> None:
        with self.locked() as manifest:
            with contextlib.suppress(FileNotFoundError):
                (self.root / table / name).unlink()
            manifest["parts"][table].pop(name, None)

    def _scan(self) -> dict[str, tuple[set[str], dict[str, Path]]]:
        """Per table: the part names the manifest lists that are gone, and the parts it misses."""
        out = {}
        for table in TABLES:
            directory = self.root / table
            listed = self.manifest.setdefault("parts", {}).setdefault(table, {})
            on_disk = {p.name: p for p in directory.glob(PART_GLOB)} if directory.is_dir() else {}
            for path in on_disk.values():
                _check_part_file(path)
            out[table] = (set(listed) - set(on_disk), {n: p for n, p in on_disk.items() if n not in listed})
        return out

    def reconcile(self) -> bool:
        """Make the manifest list exactly the parts on disk and remove temporary files that no live
        writer owns. True if the manifest had to change (a kill between a part's rename and the
        manifest's write). A dataset that needs no change is never written to (it may be read-only)."""
        _remove_orphan_tmp(self.root)
        if not any(gone or new for gone, new in self._scan().values()):
            return False
        with self.locked() as manifest:
            for table, (gone, new) in self._scan().items():
                for name in gone:
                    del manifest["parts"][table][name]
                for name, path in new.items():
                    manifest["parts"][table][name] = _part_entry(path)
        return True

    def episodes_done(self, run: str) -> set[int]:
        """Episode indices of ``run`` that are in observation parts."""
        done: set[int] = set()
        for name in self.manifest["parts"][OBSERVATIONS]:
            m = OBSERVATION_PART_RE.match(name)
            if m and m["run"] == run:
                done.update(range(int(m["first"]), int(m["last"]) + 1))
        return done

    def _recount(self) -> None:
        parts = self.manifest["parts"]
        episodes: dict[str, int] = {}
        for name in parts[OBSERVATIONS]:
            m = OBSERVATION_PART_RE.match(name)
            if m:
                episodes[m["run"]] = episodes.get(m["run"], 0) + int(m["last"]) - int(m["first"]) + 1
        per_teacher: dict[str, dict[str, int]] = {}
        for entry in parts[LABELS].values():
            counts = per_teacher.setdefault(entry.get("teacher_id", "?"), {"contexts": 0, "invalid_contexts": 0,
                                                                           "llm_calls": 0})
            for key in counts:
                counts[key] += int(entry.get(key, 0))
        self.manifest["counts"] = {
            "observation_rows": sum(e["rows"] for e in parts[OBSERVATIONS].values()),
            "episodes": sum(episodes.values()),
            "episodes_per_run": dict(sorted(episodes.items())),
            **{f"{t}_parts": len(parts[t]) for t in TABLES},
            **{f"{t}_rows": sum(e["rows"] for e in parts[t].values()) for t in TABLES if t != OBSERVATIONS},
            "labels_per_teacher": dict(sorted(per_teacher.items())),
        }

    def save(self) -> None:
        atomic_write_bytes(self.root / MANIFEST, (json.dumps(self.manifest, indent=2) + "\n").encode())
        write_card(self.root, self.manifest)  # README.md, the dataset card

    def glob(self, table: str) -> str:
        """The glob DuckDB or pyarrow reads a table's parts with."""
        return str(self.root / table / PART_GLOB)

    def sql_glob(self, table: str) -> str:
        """:meth:`glob` as a DuckDB string literal (quotes in the path escaped)."""
        return sql_string(self.glob(table))


def sql_string(text: str | Path) -> str:
    """A DuckDB string literal of ``text``: a path holding a quote cannot end it early."""
    return "'" + str(text).replace("'", "''") + "'"
