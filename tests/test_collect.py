"""Stage one end to end: collect writes plain Parquet that DuckDB reads, resumes, appends, and
refuses bad input with a clear error."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest

from llm4marl.datasets.format import MANIFEST, OBSERVATION_SCHEMA
from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError
from llm4marl.pipeline.collect import CollectConfig, collect


def _sql(query: str):
    return duckdb.sql(query).fetchall()


def test_round_trip_through_duckdb(small_dataset: Path):
    glob = f"{small_dataset}/observations/*.parquet"
    manifest = json.loads((small_dataset / MANIFEST).read_text())
    (rows,) = _sql(f"select count(*) from '{glob}'")[0]
    assert rows == manifest["counts"]["observation_rows"] > 0
    # rows = sum over episodes of (episode length x agents), and episodes end exactly once
    per_episode = _sql(f"""select episode, count(*), max(step) + 1, count(distinct agent),
                              sum(case when terminated or truncated then 1 else 0 end),
                              min(case when terminated or truncated then step end)
                           from '{glob}' group by episode order by episode""")
    assert [e[0] for e in per_episode] == list(range(8))
    for _, count, length, agents, ends, first_end in per_episode:
        assert count == length * agents == length * 2
        assert ends == agents and first_end == length - 1
    assert sum(e[1] for e in per_episode) == rows
    assert manifest["counts"]["episodes"] == 8


def test_every_context_id_recomputes_from_its_text(small_dataset: Path):
    glob = f"{small_dataset}/observations/*.parquet"
    joint = _sql(f"""select any_value(context_id), string_agg(text, chr(10) order by agent),
                            count(distinct context_id)
                     from '{glob}' group by run, episode, step""")
    assert len(joint) > 10
    for cid, texts, distinct in joint:
        assert distinct == 1
        assert cid == hashlib.sha256(texts.encode()).hexdigest()[:16]


def test_columns_and_values(small_dataset: Path):
    table = pq.read_table(small_dataset / "observations")
    assert table.schema.names == OBSERVATION_SCHEMA.names
    row = table.slice(0, 1).to_pylist()[0]
    assert len(row["obs"]) == 7 * 7 * 3 and row["env_id"] == "RedBlueDoors-6x6-v1"
    assert row["run"] == "skills-s0" and row["text"].startswith("You are agent")
    options = table.column("options").to_pylist()
    oracle = table.column("oracle_option").to_pylist()
    behaviour = table.column("option").to_pylist()
    assert all(o in opts for o, opts in zip(oracle, options, strict=True))
    assert all(b in opts for b, opts in zip(behaviour, options, strict=True) if b is not None)
    image = np.frombuffer(row["obs"], np.uint8).reshape(7, 7, 3)
    assert image[..., 0].max() <= 10


def test_same_seed_same_data(tmp_path: Path):
    a = collect(CollectConfig(env="LockedHallway-2Rooms", out=tmp_path / "a", episodes=3, policy="mixed", seed=4))
    b = collect(CollectConfig(env="LockedHallway-2Rooms", out=tmp_path / "b", episodes=3, policy="mixed", seed=4))
    assert a.agent_steps == b.agent_steps
    ta, tb = pq.read_table(tmp_path / "a" / "observations"), pq.read_table(tmp_path / "b" / "observations")
    assert ta.equals(tb)
    collect(CollectConfig(env="LockedHallway-2Rooms", out=tmp_path / "c", episodes=3, policy="mixed", seed=5))
    assert not pq.read_table(tmp_path / "c" / "observations").equals(ta)


def test_rerun_resumes_and_extends(tmp_path: Path):
    config = CollectConfig(env="SimpleDoorKey", out=tmp_path / "d", episodes=4, policy="random", seed=0)
    first = collect(config)
    assert first.episodes_written == 4
    again = collect(config)
    assert again.episodes_written == 0 and again.episodes_skipped == 4
    more = collect(CollectConfig(env="SimpleDoorKey", out=tmp_path / "d", episodes=6, policy="random", seed=0))
    assert more.episodes_written == 2
    (n, distinct) = _sql(f"""select count(*), count(distinct (run, episode, step, agent))
                             from '{tmp_path}/d/observations/*.parquet'""")[0]
    assert n == distinct
    assert Dataset.open(tmp_path / "d").manifest["counts"]["episodes"] == 6


def test_append_same_env_adds_a_run(tmp_path: Path):
    out = tmp_path / "d"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=2, policy="random", seed=0))
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=3, policy="skills", seed=1))
    counts = Dataset.open(out).manifest["counts"]
    assert counts["episodes_per_run"] == {"random-s0": 2, "skills-s1": 3}
    assert _sql(f"select count(distinct run) from '{out}/observations/*.parquet'")[0][0] == 2


def test_append_other_env_is_a_clear_error(tmp_path: Path):
    out = tmp_path / "d"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, policy="random"))
    with pytest.raises(UserError, match=r"holds a dataset of RedBlueDoors-6x6-v1.*LockedHallway-2Rooms-v1"):
        collect(CollectConfig(env="LockedHallway-2Rooms", out=out, episodes=1, policy="random"))
    with pytest.raises(UserError, match="holds a dataset of RedBlueDoors-6x6-v1"):
        collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, env_kwargs={"agents": 3}))


def test_text_version_is_the_datasets_and_another_is_a_clear_error(tmp_path: Path):
    out = tmp_path / "d"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, policy="skills", text=2))
    dataset = Dataset.open(out)
    assert dataset.manifest["text_version"] == dataset.text_version == 2
    texts = [t for (t,) in _sql(f"select distinct text from '{out}/observations/*.parquet'")]
    assert any(" is nearest to the " in t for t in texts)
    with pytest.raises(UserError, match=r"holds text version 2 situations; this run writes version 1\. Use --text 2"):
        collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, policy="skills", seed=1))
    with pytest.raises(UserError, match="--text must be one of 1, 2, got 3"):
        collect(CollectConfig(env="RedBlueDoors-6x6", out=tmp_path / "e", episodes=1, text=3))
    old = tmp_path / "old"  # a dataset made before the field: version 1
    collect(CollectConfig(env="RedBlueDoors-6x6", out=old, episodes=1))
    manifest = json.loads((old / MANIFEST).read_text())
    del manifest["text_version"]
    (old / MANIFEST).write_text(json.dumps(manifest))
    assert Dataset.open(old).text_version == 1


def test_same_run_with_other_settings_is_a_clear_error(tmp_path: Path):
    out = tmp_path / "d"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, policy="mixed"))
    with pytest.raises(UserError, match="already has a run mixed-s0"):
        collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, policy="mixed", primitive_prob=0.9))


@pytest.mark.parametrize("bad", ["file", "under_file", "unwritable"])
def test_bad_out_is_a_clear_error(tmp_path: Path, bad: str):
    target = tmp_path / "f"
    target.write_text("not a dataset")
    out = {"file": target, "under_file": target / "sub", "unwritable": Path("/sys/llm4marl-test")}[bad]
    expected = {"file": "is a file, not a directory", "under_file": "a part of that path is a file",
                "unwritable": "cannot write to /sys/llm4marl-test"}[bad]
    with pytest.raises(UserError, match=expected):
        collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1))


def test_unknown_env_and_policy_are_clear_errors(tmp_path: Path):
    with pytest.raises(UserError, match=r"unknown env id 'Nope'.*Valid ids: BlockedUnlockPickup-v1"):
        collect(CollectConfig(env="Nope", out=tmp_path / "d"))
    with pytest.raises(UserError, match="unknown --policy 'greedy'"):
        collect(CollectConfig(env="RedBlueDoors-6x6", out=tmp_path / "d", policy="greedy"))


def test_corrupt_or_foreign_datasets_are_clear_errors(tmp_path: Path):
    out = tmp_path / "d"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=1, policy="random"))
    manifest = json.loads((out / MANIFEST).read_text())
    (out / MANIFEST).write_text(json.dumps({**manifest, "schema_version": 99}))
    with pytest.raises(UserError, match=r"schema version 99; this llm4marl .* reads version 1"):
        Dataset.open(out)
    (out / MANIFEST).write_text("{not json")
    with pytest.raises(UserError, match=r"manifest\.json is corrupt"):
        Dataset.open(out)
    (out / MANIFEST).write_text(json.dumps(manifest))
    part = next((out / "observations").glob("part-*.parquet"))
    garbage = out / "observations" / "part-random-s1-e000000-000000.parquet"
    garbage.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(UserError, match=re.escape(f"part {garbage} is corrupt")):
        Dataset.open(out)
    garbage.unlink()
    entry = {"rows": pq.read_metadata(part).num_rows, "sha256": hashlib.sha256(part.read_bytes()).hexdigest()}
    assert Dataset.open(out).manifest["parts"]["observations"] == {part.name: entry}
    with pytest.raises(UserError, match="no dataset at"):
        Dataset.open(tmp_path / "missing")


_CHILD = """
import signal, sys
from pathlib import Path
from llm4marl.pipeline.collect import CollectConfig, collect
signal.signal(signal.SIGINT, signal.default_int_handler)  # a background shell starts us with SIGINT ignored
collect(CollectConfig(env="RedBlueDoors-6x6", out=Path(sys.argv[1]), episodes=int(sys.argv[2]),
                      policy="skills", part_rows=300))
"""


def _start(out: Path, episodes: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(out), str(episodes)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_interrupted_collect_leaves_whole_parts_and_resumes(tmp_path: Path, sig: int):
    out, episodes = tmp_path / "d", 3000
    child = _start(out, episodes)
    deadline = time.time() + 300  # a cold numba cache on a busy machine is slow
    while time.time() < deadline and len(list((out / "observations").glob("part-*.parquet"))) < 3:
        time.sleep(0.05)
    os.kill(child.pid, sig)
    child.wait(timeout=120)
    assert child.returncode != 0  # it was interrupted, not finished
    dataset = Dataset.open(out)  # reconciles: counts match the whole parts on disk
    parts = dataset.part_paths("observations")
    assert len(parts) >= 3
    rows = sum(pq.read_metadata(p).num_rows for p in parts)
    assert dataset.manifest["counts"]["observation_rows"] == rows
    assert not list(out.rglob("*.tmp"))
    done = dataset.manifest["counts"]["episodes"]
    assert 0 < done < episodes
    # a rerun completes the run: every episode exactly once
    result = collect(CollectConfig(env="RedBlueDoors-6x6", out=out, episodes=episodes, policy="skills",
                                   part_rows=300))
    assert result.episodes_skipped == done and result.episodes_written == episodes - done
    (n, distinct, eps) = _sql(f"""select count(*), count(distinct (episode, step, agent)),
                                         count(distinct episode) from '{out}/observations/*.parquet'""")[0]
    assert n == distinct and eps == episodes
