"""Sharing datasets: read one safely without changing it, ``verify`` it, describe it (``info``).

A shared dataset is untrusted input. Everything here reads it read-only (never through
:meth:`Dataset.open`, which reconciles and may write) and opens only plain files with plain part
names found by listing the dataset's own table directories: a manifest entry, a part name or a
symbolic link can never make the tool read or write outside the dataset directory.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from llm4marl import __version__
from llm4marl.datasets import card
from llm4marl.datasets.format import (
    LABEL_PART_RE,
    LABELS,
    MANIFEST,
    OBSERVATION_PART,
    OBSERVATION_PART_RE,
    OBSERVATIONS,
    RUN_NAME_RE,
    SCHEMA_VERSION,
    SCHEMAS,
    TABLES,
    TMP_SUFFIX,
    TRANSCRIPTS,
)
from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError

#: What makes a row unique in each table.
KEYS = {OBSERVATIONS: ["run", "episode", "step", "agent"], LABELS: ["teacher_id", "context_id", "agent", "round"],
        TRANSCRIPTS: ["call_id"]}


def plain_part_name(table: str, name: str) -> bool:
    """Whether ``name`` is a part name this tool writes for ``table`` (nothing else is ever opened)."""
    if table == OBSERVATIONS:
        m = OBSERVATION_PART_RE.fullmatch(name)
        return bool(m and RUN_NAME_RE.fullmatch(m["run"]) and m["first"].isascii() and m["last"].isascii()
                    and int(m["first"]) <= int(m["last"])
                    and name == OBSERVATION_PART.format(run=m["run"], first=int(m["first"]), last=int(m["last"])))
    return bool(LABEL_PART_RE.fullmatch(name))


def show(name: str) -> str:
    """A file name as it is safe to print (odd characters escaped)."""
    return name if name.isprintable() and "'" not in name else ascii(name)


def read_bytes(path: Path) -> bytes:
    """The bytes of a plain file; a symbolic link is refused, not followed."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    with os.fdopen(fd, "rb") as f:
        return f.read()


def read_manifest(root: str | Path) -> dict[str, Any]:
    """A dataset's manifest, read without touching anything (UserError if it is not one we read)."""
    root = Path(root)
    path = root / MANIFEST
    if not root.is_dir():
        raise UserError(f"no dataset at {root}: it is not a directory.")
    if path.is_symlink() or not path.is_file():
        raise UserError(f"{root} is not a dataset: {MANIFEST} is missing or not a plain file.")
    try:
        manifest = json.loads(read_bytes(path))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path} is corrupt ({e}); restore it from the dataset's source.") from None
    version = manifest.get("schema_version") if isinstance(manifest, dict) else None
    if version != SCHEMA_VERSION:
        raise UserError(f"{root} has dataset schema version {version!r}; this llm4marl ({__version__}) reads version "
                        f"{SCHEMA_VERSION}.")
    if not isinstance(manifest.get("parts", {}), dict) or not all(
            isinstance(v, dict) for v in manifest.get("parts", {}).values()):
        raise UserError(f"{path} is damaged: its parts are not a mapping of table to parts.")
    return manifest


@dataclass
class Listing:
    """A table directory as found on disk."""

    parts: dict[str, Path] = field(default_factory=dict)  # plain part files, by name
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    unsafe: set[str] = field(default_factory=set)  # names there that are not opened (links, odd names)


def list_parts(root: Path, table: str) -> Listing:
    """The plain part files of ``root/table``; links and odd names are problems and never opened."""
    out, directory = Listing(), root / table
    if directory.is_symlink() or (directory.exists() and not directory.is_dir()):
        out.problems.append(f"{table}/ is a symbolic link or not a directory: not read.")
        return out
    if not directory.exists():
        return out
    try:
        entries = sorted(os.scandir(directory), key=lambda e: e.name)
    except OSError as e:
        out.problems.append(f"{table}/ cannot be listed ({e.strerror}).")
        return out
    for entry in entries:
        name, shown = entry.name, f"{table}/{show(entry.name)}"
        if entry.is_symlink():
            out.unsafe.add(name)
            out.problems.append(f"{shown} is a symbolic link: not opened (a part must be a plain file).")
        elif name.startswith(".") and name.endswith(TMP_SUFFIX):
            out.notes.append(f"{shown} is a temporary file a killed writer left; it is not part of the data.")
        elif plain_part_name(table, name) and entry.is_file(follow_symlinks=False):
            out.parts[name] = Path(entry.path)
        elif name.endswith(".parquet") or name.startswith("part-"):
            out.unsafe.add(name)
            out.problems.append(f"{shown} is not a plain part name of {table}/: not opened (rename or remove it).")
        else:
            out.notes.append(f"{shown} is not a part; ignored.")
    return out


def human_size(n: int) -> str:
    return f"{n / 1e6:,.1f} MB" if n >= 1e6 else f"{n / 1e3:,.1f} kB"


def load_part(data: bytes) -> pa.Table:
    return pq.read_table(pa.BufferReader(data))


def same_schema(table: str, schema: pa.Schema) -> bool:
    return schema.equals(SCHEMAS[table], check_metadata=False)


def name_mismatch(table: str, name: str, data: pa.Table) -> str | None:
    """What in a part's rows its name does not cover (None: nothing)."""
    if data.num_rows == 0:
        return None
    if table == OBSERVATIONS:
        m = OBSERVATION_PART_RE.fullmatch(name)
        assert m is not None
        runs = pc.unique(data["run"]).to_pylist()
        low, high = pc.min_max(data["episode"]).values()
        if runs != [m["run"]] or low.as_py() < int(m["first"]) or high.as_py() > int(m["last"]):
            return f"it holds rows of run(s) {runs}, episodes {low}..{high}, which its name does not cover"
        return None
    teachers = pc.unique(data["teacher_id"]).to_pylist()
    m = LABEL_PART_RE.fullmatch(name)
    assert m is not None
    return None if teachers == [m["teacher"]] else f"it holds rows of teacher(s) {teachers}, not {m['teacher']}"


def duplicate_keys(table: str, keys: list[pa.Table]) -> str | None:
    """A problem line if a key of ``table`` appears more than once across ``keys`` (one table per part)."""
    if not keys:
        return None
    counts = pa.concat_tables(keys).group_by(KEYS[table]).aggregate([([], "count_all")])
    dup = counts.filter(pc.greater(counts["count_all"], 1))
    if dup.num_rows == 0:
        return None
    example = tuple(dup.slice(0, 1).to_pylist()[0][k] for k in KEYS[table])
    return (f"{table}: {dup.num_rows} keys ({', '.join(KEYS[table])}) appear more than once, e.g. {example}; "
            "merge the dataset into a new directory to keep each once.")


# -- verify -------------------------------------------------------------------------------------------
@dataclass
class Check:
    problems: list[str]
    notes: list[str]
    parts: int = 0
    bytes: int = 0
    counts: dict[str, Any] = field(default_factory=dict)

    @property
    def summary(self) -> str:
        c = self.counts
        return (f"{self.parts} parts ({human_size(self.bytes)}) whole, of the format's schemas and matching the "
                f"manifest; {c.get('episodes', 0)} episodes, {c.get('observation_rows', 0):,} observation rows, "
                f"{c.get('labels_rows', 0):,} label rows, {c.get('transcripts_rows', 0):,} transcript rows.")


def _check_part(table: str, name: str, path: Path, entry: Any) -> tuple[list[str], bool, pa.Table | None]:
    """(issues, checksummed, the part's key columns) of one listed part."""
    try:
        data = read_bytes(path)
    except OSError as e:
        return [f"it cannot be opened ({e.strerror})"], False, None
    entry = entry if isinstance(entry, dict) else {}
    issues = []
    want = entry.get("sha256")
    if want is not None and want != hashlib.sha256(data).hexdigest():
        issues.append("its sha256 is not the manifest's (damaged or changed since it was written)")
    try:
        rows = load_part(data)
    except (pa.ArrowException, OSError, ValueError) as e:
        return [*issues, f"it cannot be read ({str(e).splitlines()[0] if str(e) else type(e).__name__})"], \
            want is not None, None
    if not same_schema(table, rows.schema):
        return [*issues, "its columns are not those of the format's schema"], want is not None, None
    if entry.get("rows") != rows.num_rows:
        issues.append(f"it holds {rows.num_rows} rows, the manifest says {entry.get('rows')}")
    mismatch = name_mismatch(table, name, rows)
    if mismatch:
        issues.append(mismatch)
    return issues, want is not None, rows.select(KEYS[table])


def check(root: str | Path) -> Check:
    """Verify a dataset without changing it: problems (one line each) and notes."""
    root = Path(root)
    try:
        manifest = read_manifest(root)
    except UserError as e:
        return Check([str(e)], [])
    result = Check([], [], counts=manifest.get("counts") or {})
    unsummed = 0
    for table in TABLES:
        listed = manifest.get("parts", {}).get(table, {})
        found = list_parts(root, table)
        result.problems += found.problems
        result.notes += found.notes
        for name in sorted(listed):
            if not plain_part_name(table, name):
                result.problems.append(f"the manifest lists {table} part {show(name)}, not a plain part name: "
                                       "not opened (the manifest is damaged or forged).")
            elif name not in found.parts and name not in found.unsafe:
                result.problems.append(f"{table}/{name} is listed in the manifest but missing.")
        keys = []
        for name, path in found.parts.items():
            if name not in listed:
                result.problems.append(f"{table}/{name} is not listed in the manifest.")
                continue
            issues, summed, part_keys = _check_part(table, name, path, listed[name])
            unsummed += not summed
            result.parts += 1
            result.bytes += path.stat().st_size
            if issues:
                result.problems.append(f"{table}/{name}: " + "; ".join(issues) + ".")
            if part_keys is not None:
                keys.append(part_keys)
        dup = duplicate_keys(table, keys)
        if dup:
            result.problems.append(dup)
    if unsummed:
        result.notes.append(f"{unsummed} parts have no sha256 in the manifest (written by an older llm4marl); "
                            f"`llm4marl datasets merge {root} --out NEW` writes a copy that has them.")
    result.notes += _card_note(root, manifest)
    return result


def _card_note(root: Path, manifest: dict[str, Any]) -> list[str]:
    path = root / card.CARD
    if path.is_symlink() or not path.is_file():
        return [f"{card.CARD} (the dataset card) is missing; `llm4marl datasets card {root}` writes it."]
    if read_bytes(path) != card.render_card(manifest).encode():
        return [f"{card.CARD} (the dataset card) is not the one the manifest gives; "
                f"`llm4marl datasets card {root}` rewrites it."]
    return []


def verify(root: str | Path) -> list[str]:
    """The problems of the dataset at ``root``, one line each (empty: it is whole); changes nothing."""
    return check(root).problems


# -- info ---------------------------------------------------------------------------------------------
@dataclass
class Info:
    root: Path
    env: dict[str, Any]
    license: str
    schema_version: int
    created: str
    runs: list[dict[str, Any]]
    teachers: list[dict[str, Any]]
    counts: dict[str, Any]
    parts: dict[str, int]
    bytes: int


def info(root: str | Path) -> Info:
    """What the dataset card says, read without changing anything."""
    root = Path(root)
    manifest = read_manifest(root)
    parts, size = {}, 0
    for table in TABLES:
        found = list_parts(root, table).parts
        parts[table] = len(found)
        size += sum(p.stat().st_size for p in found.values())
    return Info(root, manifest.get("env") or {}, manifest.get("license", card.DEFAULT_LICENSE),
                manifest["schema_version"], f"{manifest.get('created_by', '?')} at {manifest.get('created_at', '?')}",
                card.runs(manifest), card.teachers(manifest), manifest.get("counts") or {}, parts, size)


def rewrite_card(root: str | Path, license: str | None = None) -> dict[str, Any]:
    """Rewrite the card of the dataset at ``root`` (setting its license first); returns the manifest."""
    if license is not None:
        card.check_license(license)
    dataset = Dataset.open(root)
    with dataset.locked() as manifest:  # saving the manifest writes the card
        if license is not None:
            manifest["license"] = license
    path = Path(root) / card.CARD
    if path.is_symlink() or not path.is_file() or path.read_bytes() != card.render_card(dataset.manifest).encode():
        raise UserError(f"cannot write {path}: make the dataset directory writable (or remove a link named so).")
    return dataset.manifest
