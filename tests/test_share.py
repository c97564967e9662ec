"""Sharing datasets: the card, part checksums, verify, merge (and compaction), info, and their safety."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import yaml
from typer.testing import CliRunner

from llm4marl.cli import app
from llm4marl.datasets.card import CARD, render_card
from llm4marl.datasets.format import LABEL_PART, LABELS, MANIFEST, OBSERVATIONS, TRANSCRIPTS
from llm4marl.datasets.merge import merge
from llm4marl.datasets.share import verify
from llm4marl.datasets.store import Dataset
from llm4marl.pipeline.collect import CollectConfig, collect

runner = CliRunner()


# -- helpers ------------------------------------------------------------------------------------------
def tree(root: Path) -> dict[str, str]:
    """Every file, link and directory under ``root``: its sha256, link target or 'dir'."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = f"link:{os.readlink(path)}"
        elif path.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def cli(*args: object):
    return runner.invoke(app, [str(a) for a in args])


def lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.strip()]


def manifest(root: Path) -> dict:
    return json.loads((root / MANIFEST).read_text())


def write_manifest(root: Path, data: dict) -> None:
    (root / MANIFEST).write_text(json.dumps(data, indent=2))


def rows(root: Path, table: str, drop: tuple[str, ...] = ()) -> list[dict]:
    """A table's rows, sorted, as comparable tuples."""
    parts = sorted((root / table).glob("part-*.parquet"))
    if not parts:
        return []
    data = pa.concat_tables([pq.read_table(p).replace_schema_metadata(None) for p in parts])
    data = data.drop_columns(list(drop))
    return sorted(data.to_pylist(), key=repr)


def first_part(root: Path, table: str) -> Path:
    return sorted((root / table).glob("part-*.parquet"))[0]


_OPENED: list[str] | None = None


def _audit(event: str, args: tuple) -> None:
    if event == "open" and _OPENED is not None and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


@contextmanager
def opened_files() -> Iterator[list[str]]:
    """Every path Python opens meanwhile (pyarrow is only ever given bytes read in Python)."""
    global _OPENED
    _OPENED = []
    try:
        yield _OPENED
    finally:
        _OPENED = None


def inside(path: str, root: Path) -> bool:
    return Path(os.path.abspath(path)).is_relative_to(os.path.abspath(root))


def read_outside(opened: list[str], tmp_path: Path, allowed: list[Path]) -> list[str]:
    """The paths under ``tmp_path`` opened outside the ``allowed`` directories, or through a link."""
    return [p for p in opened if inside(p, tmp_path) and (os.path.islink(p) or not any(inside(p, a) for a in allowed))]


# -- card ---------------------------------------------------------------------------------------------
def front_matter(root: Path) -> dict:
    text = (root / CARD).read_text()
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_card_of_a_collected_dataset_declares_only_tables_with_parts(tiny: Path, tmp_path: Path):
    data = copy(tiny, tmp_path / "d")
    meta = front_matter(data)
    assert meta["license"] == "unknown"
    assert meta["configs"] == [{"config_name": "observations", "data_files": "observations/part-*.parquet",
                                "default": True}]
    text = (data / CARD).read_text()
    assert ("llm4marl collect --env RedBlueDoors-6x6-v1 --episodes 2 --policy oracle --seed 3 --option-steps 20 "
            "--primitive-prob 0.3 --out DATA") in text
    assert "Tables with no part yet (labels, transcripts) are not declared as configs" in text
    assert "edits here are overwritten" in text
    assert text == render_card(manifest(data))  # a pure function of the manifest: no path, no clock
    assert str(tmp_path) not in text and str(tiny) not in text


def test_card_loads_with_hugging_face_datasets_offline(labelled: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch):
    data = copy(labelled, tmp_path / "d")
    before = tree(data)
    for var, value in (("HF_DATASETS_OFFLINE", "1"), ("HF_HUB_OFFLINE", "1"), ("HF_HOME", str(tmp_path / "hf")),
                       ("HF_DATASETS_CACHE", str(tmp_path / "hf" / "datasets"))):
        monkeypatch.setenv(var, value)
    import datasets

    meta = front_matter(data)
    assert [c["config_name"] for c in meta["configs"]] == [OBSERVATIONS, LABELS, TRANSCRIPTS]
    counts = manifest(data)["counts"]
    want = {OBSERVATIONS: counts["observation_rows"], LABELS: counts["labels_rows"],
            TRANSCRIPTS: counts["transcripts_rows"]}
    assert all(n > 0 for n in want.values())
    for name, n in want.items():
        loaded = datasets.load_dataset(str(data), name, cache_dir=str(tmp_path / "hf" / "cache"))
        assert loaded["train"].num_rows == n, name
    labels = datasets.load_dataset(str(data), LABELS, cache_dir=str(tmp_path / "hf" / "cache"))["train"]
    assert set(labels["teacher_id"]) == set(manifest(data)["teachers"])
    assert tree(data) == before  # loading it wrote nothing into the dataset
    text = (data / CARD).read_text()
    teacher = next(iter(manifest(data)["teachers"]))
    assert f"`{teacher}`" in text and "llm4marl label DATA --prompt kshot --mode score --rounds 1" in text


def test_card_command_sets_the_license(tiny: Path, tmp_path: Path):
    data = copy(tiny, tmp_path / "d")
    result = cli("datasets", "card", data, "--license", "cc-by-4.0")
    assert result.exit_code == 0, result.output
    assert front_matter(data)["license"] == "cc-by-4.0" and manifest(data)["license"] == "cc-by-4.0"
    bad = cli("datasets", "card", data, "--license", "not a license")
    assert bad.exit_code == 2 and "is not a license id" in bad.output
    assert manifest(data)["license"] == "cc-by-4.0"


# -- checksums and verify ---------------------------------------------------------------------------------
def test_parts_carry_their_sha256(labelled: Path):
    for table in (OBSERVATIONS, LABELS, TRANSCRIPTS):
        listed = manifest(labelled)["parts"][table]
        assert listed
        for name, entry in listed.items():
            assert entry["sha256"] == hashlib.sha256((labelled / table / name).read_bytes()).hexdigest()


def test_a_part_found_by_reconcile_gets_its_sha256(tiny: Path, tmp_path: Path):
    data = copy(tiny, tmp_path / "d")
    m = manifest(data)
    name = next(iter(m["parts"][OBSERVATIONS]))
    del m["parts"][OBSERVATIONS][name]  # as after a kill between the part's rename and the manifest's write
    write_manifest(data, m)
    entry = Dataset.open(data).manifest["parts"][OBSERVATIONS][name]
    assert entry["sha256"] == hashlib.sha256((data / OBSERVATIONS / name).read_bytes()).hexdigest()


def test_verify_passes_on_a_good_dataset_and_changes_nothing(labelled: Path, tmp_path: Path):
    data = copy(labelled, tmp_path / "d")
    before = tree(data)
    assert verify(data) == []
    result = cli("datasets", "verify", data)
    assert result.exit_code == 0, result.output
    assert lines(result.output) == [line for line in lines(result.output) if line.startswith(("OK:", "note:"))]
    assert lines(result.output)[-1].startswith(f"OK: {data}:")
    assert tree(data) == before


def test_an_old_dataset_without_checksums_verifies_with_a_note(tiny: Path, tmp_path: Path):
    data = copy(tiny, tmp_path / "d")
    m = manifest(data)
    for entry in m["parts"][OBSERVATIONS].values():
        del entry["sha256"]
    write_manifest(data, m)
    result = cli("datasets", "verify", data)
    assert result.exit_code == 0, result.output
    assert "have no sha256" in result.output and "datasets merge" in result.output
    merged = merge([data], tmp_path / "m")
    assert verify(merged.out) == [] and all("sha256" in e for e in manifest(merged.out)["parts"][OBSERVATIONS].values())


def flip_bytes(root: Path) -> str:
    part = first_part(root, OBSERVATIONS)
    data = bytearray(part.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 8] = bytes(b ^ 0xFF for b in data[middle:middle + 8])
    part.write_bytes(bytes(data))
    return part.name


def truncate(root: Path) -> str:
    part = first_part(root, LABELS)
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    return part.name


def remove(root: Path) -> str:
    part = first_part(root, TRANSCRIPTS)
    part.unlink()
    return part.name


def escape_in_manifest(root: Path) -> str:
    evil = root.parent / "evil.parquet"
    shutil.copy(first_part(root, OBSERVATIONS), evil)
    m = manifest(root)
    m["parts"][OBSERVATIONS]["../../evil.parquet"] = {"rows": 1, "sha256": "0" * 64}
    write_manifest(root, m)
    return "../../evil.parquet"


def symlinked_part(root: Path) -> str:
    outside = root.parent / "outside.parquet"
    shutil.copy(first_part(root, OBSERVATIONS), outside)
    link = root / OBSERVATIONS / "part-oracle-s3-e000100-000100.parquet"
    link.symlink_to(outside)
    return link.name


def quoted_name(root: Path) -> str:
    odd = root / OBSERVATIONS / "part-ora'cle-s3-e000000-000001.parquet"
    shutil.copy(first_part(root, OBSERVATIONS), odd)
    return "ora'cle"


DAMAGES: dict[str, tuple[Callable[[Path], str], str, str]] = {
    # name: (damage, what verify says, what merge says)
    "flipped bytes": (flip_bytes, "sha256 is not the manifest's", "does not match its checksum"),
    "truncated": (truncate, "cannot be read", "does not match its checksum"),
    "missing": (remove, "listed in the manifest but missing", None),  # merge reads what is on disk
    "../ in manifest": (escape_in_manifest, "not a plain part name", "not a plain part name"),
    "symlinked part": (symlinked_part, "is a symbolic link: not opened", "is a symbolic link"),
    "quote in a name": (quoted_name, "not a plain part name", "not a plain part name"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_verify_names_each_damage_in_one_line_and_changes_nothing(damage: str, labelled: Path, tmp_path: Path):
    data = copy(labelled, tmp_path / "box" / "d")
    do, says, _ = DAMAGES[damage]
    name = do(data)
    before, around = tree(data), tree(tmp_path / "box")
    with opened_files() as opened:
        result = cli("datasets", "verify", data)
    assert result.exit_code == 1, result.output
    out = lines(result.output)
    assert len(out) == 1, result.output
    assert says in out[0] and name in out[0], out[0]
    assert tree(data) == before and tree(tmp_path / "box") == around
    assert opened and read_outside(opened, tmp_path, [data]) == []


@pytest.mark.parametrize("damage", [d for d, (_, _, says) in DAMAGES.items() if says])
def test_merge_refuses_a_damaged_source_and_leaves_nothing(damage: str, labelled: Path, tmp_path: Path):
    good = copy(labelled, tmp_path / "box" / "good")
    bad = copy(labelled, tmp_path / "box" / "bad")
    do, _, says = DAMAGES[damage]
    do(bad)
    before = tree(tmp_path / "box")
    with opened_files() as opened:
        result = cli("datasets", "merge", good, bad, "--out", tmp_path / "box" / "out")
    assert result.exit_code == 2, result.output
    out = lines(result.output)
    assert len(out) == 1 and says in out[0] and str(bad) in out[0], result.output
    assert tree(tmp_path / "box") == before  # no --out, no temporary directory, sources untouched
    building = [p for p in opened if p.startswith(f"{tmp_path / 'box'}/.out.merge-")]  # the new dataset, removed
    assert read_outside([p for p in opened if p not in building], tmp_path, [good, bad]) == []


def test_verify_finds_a_key_stored_twice_and_merge_keeps_it_once(tiny: Path, tmp_path: Path):
    data = copy(tiny, tmp_path / "d")
    shutil.copy(first_part(data, OBSERVATIONS), data / OBSERVATIONS / "part-oracle-s3-e000000-000002.parquet")
    Dataset.open(data)  # reconcile lists the new part
    problems = verify(data)
    assert len(problems) == 1 and "keys (run, episode, step, agent) appear more than once" in problems[0], problems
    merged = merge([data], tmp_path / "m")
    assert merged.duplicate_episodes == 2 and verify(merged.out) == []
    assert rows(merged.out, OBSERVATIONS) == rows(tiny, OBSERVATIONS)


def test_info_reads_what_the_card_says(labelled: Path, tmp_path: Path):
    data = copy(labelled, tmp_path / "d")
    before = tree(data)
    result = cli("datasets", "info", data)
    assert result.exit_code == 0, result.output
    teacher = next(iter(manifest(data)["teachers"]))
    for text in ("RedBlueDoors-6x6-v1", "oracle-s3", "--policy oracle", teacher, "license unknown",
                 "schema version 1", "on disk"):
        assert text in result.output, text
    assert tree(data) == before


# -- merge --------------------------------------------------------------------------------------------
def test_merging_two_copies_equals_one_copy(labelled: Path, tmp_path: Path):
    a, b = copy(labelled, tmp_path / "a"), copy(labelled, tmp_path / "b")
    result = cli("datasets", "merge", a, b, "--out", tmp_path / "m")
    assert result.exit_code == 0, result.output
    out = tmp_path / "m"
    for table in (OBSERVATIONS, TRANSCRIPTS):
        assert rows(out, table) == rows(a, table)
    assert rows(out, LABELS, drop=("created_at",)) == rows(a, LABELS, drop=("created_at",))
    assert manifest(out)["runs"] == manifest(a)["runs"] and manifest(out)["teachers"] == manifest(a)["teachers"]
    assert manifest(out)["counts"]["labels_per_teacher"] == manifest(a)["counts"]["labels_per_teacher"]
    assert verify(out) == []
    again = merge([a], tmp_path / "m2")  # deterministic: the same sources give the same dataset, card included
    assert (again.out / CARD).read_text() == (out / CARD).read_text()
    assert sorted(p.name for p in (again.out / LABELS).iterdir()) == sorted(p.name for p in (out / LABELS).iterdir())


def test_merging_datasets_of_other_runs_holds_both(tiny: Path, tmp_path: Path):
    other = tmp_path / "other"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=other, episodes=3, policy="random", seed=5))
    result = merge([tiny, other], tmp_path / "m")
    counts = manifest(result.out)["counts"]
    assert counts["episodes_per_run"] == {"oracle-s3": 2, "random-s5": 3}
    assert set(manifest(result.out)["runs"]) == {"oracle-s3", "random-s5"}
    assert rows(result.out, OBSERVATIONS) == sorted(rows(tiny, OBSERVATIONS) + rows(other, OBSERVATIONS), key=repr)
    assert verify(result.out) == []


def split_labels(root: Path) -> None:
    """Rewrite a labelled dataset's label and transcript parts as one pair per context (as small batches)."""
    dataset = Dataset.open(root)
    for part in sorted((root / LABELS).glob("part-*.parquet")):
        labels, calls = pq.read_table(part), pq.read_table(root / TRANSCRIPTS / part.name)
        dataset.remove_part(LABELS, part.name)
        dataset.remove_part(TRANSCRIPTS, part.name)
        for k, context in enumerate(dict.fromkeys(labels["context_id"].to_pylist())):
            mine = labels.filter(pc.equal(labels["context_id"], context))
            theirs = calls.filter(pc.equal(calls["context_id"], context))
            tid = mine["teacher_id"][0].as_py()
            name = LABEL_PART.format(teacher=tid, batch=f"{k:04x}{part.name[-16:-8]}")
            dataset.write_part(TRANSCRIPTS, name, theirs, {"teacher_id": tid})
            dataset.write_part(LABELS, name, mine, {"teacher_id": tid, "contexts": 1, "llm_calls": theirs.num_rows,
                                                    "invalid_contexts": int(not all(mine["valid"].to_pylist()))})


def test_merge_compacts_and_counts_right(labelled: Path, tmp_path: Path):
    data = copy(labelled, tmp_path / "d")
    split_labels(data)
    source = manifest(data)
    assert source["counts"]["labels_parts"] > 2
    observations = tmp_path / "o"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=observations, episodes=3, policy="oracle", seed=3,
                          part_rows=1))  # a part per episode; episodes 0, 1 are those of `labelled`
    assert manifest(observations)["counts"]["observations_parts"] == 3
    result = cli("datasets", "merge", data, observations, "--out", tmp_path / "m")
    assert result.exit_code == 0, result.output
    out = manifest(tmp_path / "m")
    teachers = source["teachers"]
    assert out["counts"]["labels_parts"] == len(teachers) == out["counts"]["transcripts_parts"]
    assert list(out["parts"][OBSERVATIONS]) == ["part-oracle-s3-e000000-000002.parquet"]
    assert out["counts"]["labels_per_teacher"] == source["counts"]["labels_per_teacher"]
    labels = rows(tmp_path / "m", LABELS)
    for tid, counts in out["counts"]["labels_per_teacher"].items():
        assert counts["contexts"] == len({r["context_id"] for r in labels if r["teacher_id"] == tid})
        assert counts["llm_calls"] == len(rows(tmp_path / "m", TRANSCRIPTS))
    assert rows(tmp_path / "m", LABELS) == rows(data, LABELS)
    assert verify(tmp_path / "m") == []
    (name, part), = out["parts"][LABELS].items()
    assert (tmp_path / "m" / TRANSCRIPTS / name).is_file() and part["teacher_id"] in teachers


def test_merge_keeps_observation_parts_over_contiguous_episodes(tmp_path: Path):
    data = tmp_path / "d"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=data, episodes=4, policy="oracle", seed=3, part_rows=1))
    Dataset.open(data).remove_part(OBSERVATIONS, "part-oracle-s3-e000002-000002.parquet")
    result = merge([data], tmp_path / "m")
    assert sorted(manifest(result.out)["parts"][OBSERVATIONS]) == [
        "part-oracle-s3-e000000-000001.parquet", "part-oracle-s3-e000003-000003.parquet"]
    small = merge([data], tmp_path / "m1", part_rows=1)  # an episode is never split
    assert manifest(small.out)["counts"]["observations_parts"] == 3 and verify(small.out) == []


def test_a_conflicting_merge_names_the_key_and_both_sources(labelled: Path, tmp_path: Path):
    a, b = copy(labelled, tmp_path / "box" / "a"), copy(labelled, tmp_path / "box" / "b")
    part = first_part(b, LABELS)
    table = pq.read_table(part)
    probs = table["probs"].to_pylist()
    probs[0] = [p + 1e-6 for p in probs[0]]  # beyond the 1e-9 tolerance
    assert probs[0] != table["probs"][0].as_py()
    field = table.schema.field("probs")
    pq.write_table(table.set_column(table.schema.get_field_index("probs"), field, pa.array(probs, field.type)), part)
    m = manifest(b)  # b stays self-consistent: only its contents disagree with a's
    m["parts"][LABELS][part.name]["sha256"] = hashlib.sha256(part.read_bytes()).hexdigest()
    write_manifest(b, m)
    assert verify(b) == []
    before = tree(tmp_path / "box")
    result = cli("datasets", "merge", a, b, "--out", tmp_path / "box" / "m")
    assert result.exit_code == 2, result.output
    out = lines(result.output)
    key = (table["teacher_id"][0].as_py(), table["context_id"][0].as_py(), table["agent"][0].as_py(),
           table["round"][0].as_py())
    assert len(out) == 1 and str(key) in out[0] and "probs" in out[0], result.output
    assert str(a) in out[0] and str(b) in out[0]
    assert tree(tmp_path / "box") == before


def test_an_episode_stored_twice_with_other_rows_is_a_conflict(tiny: Path, tmp_path: Path):
    a, b = copy(tiny, tmp_path / "box" / "a"), copy(tiny, tmp_path / "box" / "b")
    part = first_part(b, OBSERVATIONS)
    table = pq.read_table(part)
    field = table.schema.field("reward")
    rewards = pa.array([r + 1.0 for r in table["reward"].to_pylist()], field.type)
    pq.write_table(table.set_column(table.schema.get_field_index("reward"), field, rewards), part)
    m = manifest(b)
    m["parts"][OBSERVATIONS][part.name]["sha256"] = hashlib.sha256(part.read_bytes()).hexdigest()
    write_manifest(b, m)
    before = tree(tmp_path / "box")
    result = cli("datasets", "merge", a, b, "--out", tmp_path / "box" / "m")
    out = lines(result.output)
    assert result.exit_code == 2 and len(out) == 1, result.output
    assert "episode 0 of run oracle-s3 differs between" in out[0] and str(a) in out[0] and str(b) in out[0]
    assert tree(tmp_path / "box") == before


def test_one_run_name_with_two_configs_is_a_conflict(tiny: Path, tmp_path: Path):
    a, b = copy(tiny, tmp_path / "box" / "a"), copy(tiny, tmp_path / "box" / "b")
    m = manifest(b)
    m["runs"]["oracle-s3"]["config"]["option_steps"] = 5
    write_manifest(b, m)
    before = tree(tmp_path / "box")
    result = cli("datasets", "merge", a, b, "--out", tmp_path / "box" / "m")
    out = lines(result.output)
    assert result.exit_code == 2 and len(out) == 1 and "run oracle-s3 was made with" in out[0], result.output
    assert str(a) in out[0] and str(b) in out[0] and tree(tmp_path / "box") == before


def test_merge_refuses_datasets_of_other_envs(tiny: Path, tmp_path: Path):
    other = tmp_path / "box" / "dk"
    collect(CollectConfig(env="SimpleDoorKey", out=other, episodes=1, policy="random"))
    a = copy(tiny, tmp_path / "box" / "a")
    before = tree(tmp_path / "box")
    result = cli("datasets", "merge", a, other, "--out", tmp_path / "box" / "m")
    assert result.exit_code == 2
    out = lines(result.output)
    assert len(out) == 1 and "RedBlueDoors-6x6-v1" in out[0] and "SimpleDoorKey-v1" in out[0], result.output
    assert str(a) in out[0] and str(other) in out[0]
    assert tree(tmp_path / "box") == before


def test_merge_refuses_datasets_of_other_text_versions(tiny: Path, tmp_path: Path):
    other = tmp_path / "box" / "v2"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=other, episodes=1, policy="skills", seed=5, text=2))
    a = copy(tiny, tmp_path / "box" / "a")
    before = tree(tmp_path / "box")
    result = cli("datasets", "merge", a, other, "--out", tmp_path / "box" / "m")
    out = lines(result.output)
    assert result.exit_code == 2 and len(out) == 1, result.output
    assert "merge only datasets of one text version" in out[0]
    assert tree(tmp_path / "box") == before


def test_merge_refuses_a_non_empty_out(tiny: Path, tmp_path: Path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    result = cli("datasets", "merge", tiny, "--out", tmp_path / "full")
    assert result.exit_code == 2 and "not an empty directory" in result.output
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["x"]
    (tmp_path / "empty").mkdir()
    assert cli("datasets", "merge", tiny, "--out", tmp_path / "empty").exit_code == 0
    assert verify(tmp_path / "empty") == []


def test_help_says_merge_compacts():
    result = cli("datasets", "merge", "--help")
    assert result.exit_code == 0 and "compact" in result.output and "Examples" in result.output
    for verb in ("verify", "info", "card"):
        assert "Examples" in cli("datasets", verb, "--help").output
