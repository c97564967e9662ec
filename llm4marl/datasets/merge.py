"""``merge``: several datasets of one env into a new, compacted one (one source: compaction).

The sources are read as :mod:`llm4marl.datasets.share` reads a shared dataset: read-only, only the
plain part files their table directories hold, each checked against its manifest checksum. The
output is built in a temporary directory beside ``out`` and renamed at the end, so a failed merge
leaves nothing. Every key is kept once: an episode ``(run, episode)`` or a label ``(teacher_id,
context_id, agent, round)`` found twice must have the same contents (two copies of one dataset
merge to one), other contents are an error naming the key and both sources. Transcripts are kept
once per ``call_id`` (the first source wins), and only those of a labelled situation.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
import shutil
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from llm4marl.datasets.card import DEFAULT_LICENSE, check_license
from llm4marl.datasets.format import (
    LABEL_PART,
    LABEL_PART_RE,
    LABELS,
    OBSERVATION_PART,
    OBSERVATIONS,
    SCHEMAS,
    TABLES,
    TMP_SUFFIX,
    TRANSCRIPTS,
)
from llm4marl.datasets.share import (
    list_parts,
    load_part,
    name_mismatch,
    plain_part_name,
    read_bytes,
    read_manifest,
    same_schema,
    show,
)
from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError

PART_ROWS = 200_000  # rows per output part at most (an episode or situation is never split)
PROBS_TOLERANCE = 1e-9
#: Teacher settings that may differ between two copies of one teacher (where and how it ran).
LOCAL_TEACHER_KEYS = {"created_at", "model_path", "prompt_source", "backend", "base_url", "model_name", "n_ctx",
                      "aggregate"}


@dataclass
class Source:
    root: Path
    manifest: dict[str, Any]
    parts: dict[str, dict[str, Path]]  # table -> part name -> file


@dataclass
class MergeResult:
    out: Path
    sources: list[Path]
    episodes: int
    parts: dict[str, int]
    duplicate_episodes: int            # found in more than one place, kept once
    duplicate_labels: int
    labels_per_teacher: dict[str, dict[str, int]] = field(default_factory=dict)


def open_source(root: str | Path) -> Source:
    """A source dataset, listed safely (a link or an odd part name is an error)."""
    root = Path(root)
    manifest = read_manifest(root)
    parts = {}
    for table in TABLES:
        odd = [n for n in manifest.get("parts", {}).get(table, {}) if not plain_part_name(table, n)]
        if odd:
            raise UserError(f"{root}: the manifest lists {table} part {show(odd[0])}, not a plain part name "
                            f"(damaged or forged); `llm4marl datasets verify {root}`.")
        found = list_parts(root, table)
        if found.problems:
            raise UserError(f"{root}: {found.problems[0]} Fix it before merging (`llm4marl datasets verify {root}`).")
        parts[table] = found.parts
    return Source(root, manifest, parts)


def _read(source: Source, table: str, name: str) -> pa.Table:
    """A source part, checked against its manifest checksum and the format's schema."""
    where = f"{source.root}/{table}/{name}"
    try:
        data = read_bytes(source.parts[table][name])
    except OSError as e:
        raise UserError(f"cannot open {where} ({e.strerror}).") from None
    entry = (source.manifest.get("parts", {}).get(table) or {}).get(name)
    want = entry.get("sha256") if isinstance(entry, dict) else None
    if want is not None and want != hashlib.sha256(data).hexdigest():
        raise UserError(f"{where} does not match its checksum: it is damaged "
                        f"(`llm4marl datasets verify {source.root}`).")
    try:
        rows = load_part(data)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise UserError(f"{where} cannot be read ({e}); `llm4marl datasets verify {source.root}`.") from None
    if not same_schema(table, rows.schema):
        raise UserError(f"{where} has other columns than format v1's; it is not a part this tool wrote.")
    mismatch = name_mismatch(table, name, rows)
    if mismatch:
        raise UserError(f"{where}: {mismatch}; it is not a part this tool wrote.")
    return rows.replace_schema_metadata(SCHEMAS[table].metadata)


def _teacher_of(name: str) -> str:
    m = LABEL_PART_RE.fullmatch(name)
    assert m is not None  # listed parts have plain names
    return m["teacher"]


class _Parts:
    """Source parts read on demand, the last few kept (consecutive episodes share parts)."""

    def __init__(self, sources: list[Source], size: int = 4) -> None:
        self.sources, self.size, self.cache = sources, size, OrderedDict[tuple[int, str, str], pa.Table]()

    def get(self, i: int, table: str, name: str) -> pa.Table:
        key = (i, table, name)
        if key not in self.cache:
            self.cache[key] = _read(self.sources[i], table, name)
            if len(self.cache) > self.size:
                self.cache.popitem(last=False)
        self.cache.move_to_end(key)
        return self.cache[key]


# -- manifests ------------------------------------------------------------------------------------------
def _describe_env(manifest: dict[str, Any]) -> str:
    env = manifest.get("env") or {}
    return f"{env.get('id')} {env.get('kwargs')}"


def check_compatible(sources: list[Source]) -> None:
    first = sources[0]
    for other in sources[1:]:
        if first.manifest.get("env") != other.manifest.get("env"):
            raise UserError(f"{first.root} is a dataset of {_describe_env(first.manifest)}, {other.root} of "
                            f"{_describe_env(other.manifest)}: merge only datasets of one env (id and kwargs).")
        if first.manifest.get("option_vocabulary") != other.manifest.get("option_vocabulary"):
            raise UserError(f"{first.root} and {other.root} have other option vocabularies (made by "
                            f"{first.manifest.get('created_by')} and {other.manifest.get('created_by')}): "
                            "merge only datasets of one vocabulary.")
        if first.manifest.get("text_version", 1) != other.manifest.get("text_version", 1):
            raise UserError(f"{first.root} holds text version {first.manifest.get('text_version', 1)} situations, "
                            f"{other.root} version {other.manifest.get('text_version', 1)}: their context ids "
                            "name different texts; merge only datasets of one text version.")


def merge_runs(sources: list[Source]) -> dict[str, Any]:
    """The union of the sources' runs; one run name made with two configs is an error."""
    runs: dict[str, dict[str, Any]] = {}
    origin: dict[str, Path] = {}
    for source in sources:
        for name, entry in (source.manifest.get("runs") or {}).items():
            have = runs.get(name)
            if have is None:
                runs[name], origin[name] = dict(entry), source.root
            elif (have.get("config"), have.get("vocabulary_version")) != (entry.get("config"),
                                                                             entry.get("vocabulary_version")):
                raise UserError(f"run {name} was made with {have.get('config')} in {origin[name]} but with "
                                f"{entry.get('config')} in {source.root}: they cannot be merged.")
            else:
                have["episodes"] = max(have.get("episodes", 0), entry.get("episodes", 0))
                have["created_at"] = min(have.get("created_at", ""), entry.get("created_at", ""))
    return dict(sorted(runs.items()))


def merge_teachers(sources: list[Source]) -> dict[str, Any]:
    """The union of the sources' teachers (the first source's entry wins for where it ran)."""
    teachers: dict[str, dict[str, Any]] = {}
    origin: dict[str, Path] = {}
    for source in sources:
        for tid, entry in (source.manifest.get("teachers") or {}).items():
            have = teachers.get(tid)
            if have is None:
                teachers[tid], origin[tid] = dict(entry), source.root
                continue
            differ = sorted(k for k in set(have) & set(entry) - LOCAL_TEACHER_KEYS if have[k] != entry[k])
            if differ:
                raise UserError(f"teacher {tid} has other {', '.join(differ)} in {origin[tid]} and in {source.root}: "
                                "they cannot be merged.")
    return dict(sorted(teachers.items()))


def merge_license(sources: list[Source], license: str | None) -> str:
    if license is not None:
        return check_license(license)
    first = sources[0].manifest.get("license", DEFAULT_LICENSE)
    for other in sources[1:]:
        theirs = other.manifest.get("license", DEFAULT_LICENSE)
        if theirs != first:
            raise UserError(f"{sources[0].root} is licensed {first}, {other.root} {theirs}: say the merged "
                            "dataset's license (--license ID).")
    return first


# -- observations ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Slice:
    source: int
    name: str
    offset: int
    rows: int


def _episode_slices(table: pa.Table) -> dict[int, tuple[int, int]]:
    """episode -> (offset, rows) of a part whose rows are grouped by episode."""
    episodes = table["episode"].to_numpy()
    if len(episodes) == 0:
        return {}
    starts = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]])
    ends = np.r_[starts[1:], len(episodes)]
    out = {int(episodes[s]): (int(s), int(e - s)) for s, e in zip(starts, ends, strict=True)}
    if len(out) != len(starts):
        raise UserError("an observation part holds an episode in two places; it is not a part this tool wrote.")
    return out


def index_episodes(sources: list[Source], parts: _Parts) -> dict[tuple[str, int], list[_Slice]]:
    """(run, episode) -> every place it is stored, in source order."""
    index: dict[tuple[str, int], list[_Slice]] = {}
    for i, source in enumerate(sources):
        for name in sorted(source.parts[OBSERVATIONS]):
            table = parts.get(i, OBSERVATIONS, name)
            run = table["run"][0].as_py() if table.num_rows else None
            for episode, (offset, rows) in _episode_slices(table).items():
                index.setdefault((run, episode), []).append(_Slice(i, name, offset, rows))
    return index


def _episode(sources: list[Source], parts: _Parts, key: tuple[str, int], places: list[_Slice]) -> pa.Table:
    """The rows of one episode, checked equal wherever it is stored."""
    first = places[0]
    rows = parts.get(first.source, OBSERVATIONS, first.name).slice(first.offset, first.rows)
    for other in places[1:]:
        again = parts.get(other.source, OBSERVATIONS, other.name).slice(other.offset, other.rows)
        if not again.equals(rows):
            raise UserError(f"episode {key[1]} of run {key[0]} differs between {sources[first.source].root} and "
                            f"{sources[other.source].root}: they cannot be merged (keep one of them).")
    return rows


def _episode_chunks(index: dict[tuple[str, int], list[_Slice]], part_rows: int) -> list[list[tuple[str, int]]]:
    """Consecutive episodes of one run, grouped into parts of at most ``part_rows`` rows."""
    chunks: list[list[tuple[str, int]]] = []
    rows = 0
    for key in sorted(index):
        n = index[key][0].rows
        last = chunks[-1][-1] if chunks else None
        if last is None or last[0] != key[0] or last[1] + 1 != key[1] or rows + n > part_rows:
            chunks.append([])
            rows = 0
        chunks[-1].append(key)
        rows += n
    return chunks


def write_observations(out: Dataset, sources: list[Source], part_rows: int) -> tuple[int, int]:
    """(episodes, duplicates kept once)."""
    parts = _Parts(sources)
    index = index_episodes(sources, parts)
    for chunk in _episode_chunks(index, part_rows):
        table = pa.concat_tables([_episode(sources, parts, key, index[key]) for key in chunk])
        name = OBSERVATION_PART.format(run=chunk[0][0], first=chunk[0][1], last=chunk[-1][1])
        out.write_part(OBSERVATIONS, name, table.combine_chunks())
    return len(index), sum(len(places) > 1 for places in index.values())


# -- labels and transcripts --------------------------------------------------------------------------------
def _same_label(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The columns in which two label rows differ (probs within the tolerance)."""
    differ = [k for k in a if k not in ("probs", "created_at") and a[k] != b[k]]
    if len(a["probs"]) != len(b["probs"]) or any(abs(x - y) > PROBS_TOLERANCE for x, y in zip(a["probs"], b["probs"],
                                                                                              strict=False)):
        differ.append("probs")
    return differ


def _teacher_parts(sources: list[Source], table: str, teacher: str) -> list[tuple[int, str]]:
    return [(i, name) for i, s in enumerate(sources) for name in sorted(s.parts[table])
            if _teacher_of(name) == teacher]


def dedupe_labels(sources: list[Source], teacher: str) -> tuple[pa.Table, int]:
    """One teacher's label rows, each key once; (rows, duplicates dropped)."""
    seen: dict[tuple, tuple[int, dict[str, Any]]] = {}
    kept, dropped = [], 0
    for i, name in _teacher_parts(sources, LABELS, teacher):
        table = _read(sources[i], LABELS, name)
        keep = []
        for j, row in enumerate(table.to_pylist()):
            key = (row["teacher_id"], row["context_id"], row["agent"], row["round"])
            if key not in seen:
                seen[key] = (i, row)
                keep.append(j)
                continue
            dropped += 1
            differ = _same_label(seen[key][1], row)
            if differ:
                raise UserError(f"label (teacher_id, context_id, agent, round) = {key} has other {', '.join(differ)} "
                                f"in {sources[seen[key][0]].root} and in {sources[i].root}: they cannot be merged.")
        kept.append(table.take(pa.array(keep, pa.int64())))
    return pa.concat_tables(kept) if kept else SCHEMAS[LABELS].empty_table(), dropped


def dedupe_transcripts(sources: list[Source], teacher: str, contexts: set[str]) -> pa.Table:
    """One teacher's calls, each call_id once (the first source wins), of labelled contexts only."""
    seen: set[str] = set()
    kept = []
    for i, name in _teacher_parts(sources, TRANSCRIPTS, teacher):
        table = _read(sources[i], TRANSCRIPTS, name)
        keep = []
        for j, (call, context) in enumerate(zip(table["call_id"].to_pylist(), table["context_id"].to_pylist(),
                                                strict=True)):
            if call not in seen and context in contexts:
                seen.add(call)
                keep.append(j)
        kept.append(table.take(pa.array(keep, pa.int64())))
    return pa.concat_tables(kept) if kept else SCHEMAS[TRANSCRIPTS].empty_table()


def _context_chunks(labels: pa.Table, part_rows: int) -> list[list[str]]:
    """Contexts in first-seen order, grouped whole into chunks of at most ``part_rows`` label rows."""
    rows: dict[str, int] = {}
    for context in labels["context_id"].to_pylist():
        rows[context] = rows.get(context, 0) + 1
    chunks: list[list[str]] = [[]]
    size = 0
    for context, n in rows.items():
        if chunks[-1] and size + n > part_rows:
            chunks.append([])
            size = 0
        chunks[-1].append(context)
        size += n
    return [c for c in chunks if c]


def write_teacher(out: Dataset, sources: list[Source], teacher: str, part_rows: int) -> int:
    """One teacher's labels and transcripts, compacted; the duplicates kept once."""
    labels, dropped = dedupe_labels(sources, teacher)
    contexts = labels["context_id"]
    calls = dedupe_transcripts(sources, teacher, set(contexts.to_pylist()))
    for chunk in _context_chunks(labels, part_rows):
        members = pa.array(chunk)
        label_part = labels.filter(pc.is_in(contexts, members))
        call_part = calls.filter(pc.is_in(calls["context_id"], members))
        invalid = label_part.filter(pc.invert(label_part["valid"]))
        name = LABEL_PART.format(teacher=teacher, batch=hashlib.sha256("\n".join(chunk).encode()).hexdigest()[:16])
        out.write_part(TRANSCRIPTS, name, call_part.combine_chunks(), {"teacher_id": teacher})
        out.write_part(LABELS, name, label_part.combine_chunks(), {
            "teacher_id": teacher, "contexts": len(chunk), "llm_calls": call_part.num_rows,
            "invalid_contexts": len(pc.unique(invalid["context_id"]))})
    return dropped


# -- the merge ------------------------------------------------------------------------------------------
def _check_out(out: Path, sources: list[Source]) -> None:
    if out.is_symlink() or (out.exists() and (not out.is_dir() or any(out.iterdir()))):
        raise UserError(f"{out} exists and is not an empty directory: merge writes a new dataset; give a new --out.")
    for source in sources:
        if out.resolve().is_relative_to(source.root.resolve()):
            raise UserError(f"--out {out} lies inside the source {source.root}; give a directory outside it.")


def _missing_parents(path: Path) -> list[Path]:
    return [p for p in path.parents if not p.exists()][::-1]


def merge(sources: list[str | Path], out: str | Path, license: str | None = None,
          part_rows: int = PART_ROWS) -> MergeResult:
    """Merge ``sources`` (datasets of one env) into the new dataset ``out``, compacted."""
    if not sources:
        raise UserError("merge needs at least one source dataset.")
    if part_rows < 1:
        raise UserError(f"--part-rows must be at least 1, got {part_rows}.")
    opened = [open_source(s) for s in sources]
    out = Path(out)
    _check_out(out, opened)
    check_compatible(opened)
    first = opened[0].manifest
    runs, teachers, chosen = merge_runs(opened), merge_teachers(opened), merge_license(opened, license)
    created = _missing_parents(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.merge-{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}"
    try:
        dataset = Dataset.create(tmp, first["env"], first["option_vocabulary"], first.get("text_version", 1))
        dataset.manifest.update(runs=runs, teachers=teachers, license=chosen,
                                created_at=min(s.manifest.get("created_at", "") for s in opened) or
                                dataset.manifest["created_at"])
        dataset.save()
        episodes, duplicate_episodes = write_observations(dataset, opened, part_rows)
        in_parts = sorted({_teacher_of(n) for s in opened for n in s.parts[LABELS]})
        duplicate_labels = sum(write_teacher(dataset, opened, t, part_rows) for t in in_parts)
        with contextlib.suppress(FileNotFoundError):
            (tmp / ".lock").unlink()
        os.rename(tmp, out)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        for parent in reversed(created):
            with contextlib.suppress(OSError):
                parent.rmdir()
        if isinstance(e, OSError):
            raise UserError(f"cannot write {out} ({e.strerror}); nothing was written.") from None
        raise
    counts = dataset.manifest["counts"]
    return MergeResult(out, [s.root for s in opened], episodes,
                       {t: counts[f"{t}_parts"] for t in TABLES}, duplicate_episodes, duplicate_labels,
                       counts["labels_per_teacher"])
