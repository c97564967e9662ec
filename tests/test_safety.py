"""Shared run folders and stores are safe: a checkpoint never runs code, concurrent writers of one
teacher never store a label twice, labels of another env configuration are refused."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from llm4marl.cli import app
from llm4marl.datasets import claims
from llm4marl.datasets.format import LABELS
from llm4marl.datasets.store import Dataset
from llm4marl.distill.runs import BEST, CONFIG, LATEST
from llm4marl.distill.train import TrainConfig, Trainer, train
from llm4marl.pipeline.backends import Scores
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, distinct_contexts, label

runner = CliRunner()
TINY = {"num_envs": 2, "rollout_steps": 32, "epochs": 1, "eval_every": 1, "eval_episodes": 2}


class StandIn:
    """A deterministic stand-in for an LLM (unit tests only): an option's score is a hash of its text."""

    name, sha256, n_ctx, can_score = "stand-in", "0" * 64, 4096, True

    def count_tokens(self, text: str) -> int:
        return len(text) // 4 + 1

    def score(self, prefix: str, continuations: Sequence[str], batch_options: bool = False,
              header: str = "") -> Scores:
        logprobs = [-(zlib.crc32((prefix[-60:] + c).encode()) % 1000) / 300.0 for c in continuations]
        return Scores(logprobs, [len(c) // 4 + 1 for c in continuations], len(prefix) // 4, 0, 0.0)


def _label_keys(data: Path) -> tuple[int, int]:
    return duckdb.sql(f"""select count(*), count(distinct (teacher_id, context_id, agent, round))
                          from '{data}/labels/*.parquet'""").fetchall()[0]


# -- 1. a shared run folder never executes code --------------------------------------------------------


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "mappo"
    train(TrainConfig(env="RedBlueDoors-6x6", out=out, total_steps=2 * 64, **TINY))
    return out


def test_a_malicious_checkpoint_is_refused_and_runs_nothing(trained, tmp_path):
    run = tmp_path / "shared-run"
    shutil.copytree(trained, run)
    marker = tmp_path / "pwned"
    state = torch.load(run / LATEST, weights_only=True)  # what a real one holds, plus a payload
    for name in (LATEST, BEST):
        torch.save({**state, "config": _Payload(marker)}, run / name)
    cases = [["eval", str(run), "--episodes", "1"], ["eval", str(run), "--checkpoint", "best", "--episodes", "1"],
             ["train", "--resume", str(run), "--total-steps", "1000"]]
    for args in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert "refusing to load" in result.output and "posix.system" in result.output, result.output
        assert result.output.strip().count("\n") == 0 and "Traceback" not in result.output
    report = runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "report")])
    assert report.exit_code == 0, report.output  # report reads config, metrics and eval.json: never a checkpoint
    assert not marker.exists()


def test_damaged_checkpoint_is_one_line(trained, tmp_path):
    run = tmp_path / "r"
    shutil.copytree(trained, run)
    (run / LATEST).write_bytes((run / LATEST).read_bytes()[:100])
    result = runner.invoke(app, ["eval", str(run), "--episodes", "1"])
    assert result.exit_code == 2 and "damaged or not an llm4marl checkpoint" in result.output


def test_checkpoints_hold_only_plain_data(trained):
    """What train writes loads with weights_only=True (older checkpoints hold the same; test_distill
    resumes runs through the same loader)."""
    state = torch.load(trained / LATEST, weights_only=True)
    assert set(state) >= {"actor", "critic", "optim", "value_norm", "torch_rng", "config"}


# -- 2. one store, many writers of the same teacher -------------------------------------------------------


def test_two_identical_label_runs_at_once_store_each_label_once(tiny, tmp_path):
    data = tmp_path / "d"
    shutil.copytree(tiny, data)
    cli = str(Path(sys.executable).with_name("llm4marl"))
    procs = [subprocess.Popen([cli, "label", str(data), "--rounds", "1", "--limit", "4", "--threads", "1"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    n, keys = _label_keys(data)
    contexts = list(distinct_contexts(Dataset.open(data)).values())[:4]
    assert n == keys == sum(len(texts) for texts, _ in contexts)
    assert not list((data / claims.CLAIMS).glob("*.json"))  # every claim released


_SLOW_LABEL = """
import sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from test_safety import StandIn
from llm4marl.pipeline.label import LabelConfig, label

class Slow(StandIn):
    def score(self, prefix, continuations, batch_options=False, header=""):
        time.sleep(0.05)
        return super().score(prefix, continuations, batch_options, header)

r = label(LabelConfig(data=Path(sys.argv[1]), rounds=2, batch_contexts=4), backend=Slow())
print(r.contexts_labelled, r.llm_calls)
"""


def test_concurrent_label_runs_share_the_work(small_dataset, tmp_path):
    """Two identical runs started together split the situations between them: none is asked twice."""
    data = tmp_path / "d"
    shutil.copytree(small_dataset, data)
    procs = [subprocess.Popen([sys.executable, "-c", _SLOW_LABEL, str(data), str(Path(__file__).parent)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    done = [int(out.split()[0]) for out, _ in outs]
    total = len(distinct_contexts(Dataset.open(data)))
    assert sum(done) == total and min(done) > 0  # both worked, neither did the other's work
    n, keys = _label_keys(data)
    assert n == keys
    calls = duckdb.sql(f"select count(*), count(distinct call_id) from '{data}/transcripts/*.parquet'").fetchall()[0]
    assert calls[0] == calls[1]


def _claim(data: Path, teacher_id: str, contexts: list[str], host: str, pid: int, age_s: float = 0.0) -> Path:
    (data / claims.CLAIMS).mkdir(exist_ok=True)
    path = data / claims.CLAIMS / f"{teacher_id}-{host}-{pid}-test.json"
    path.write_text(json.dumps({"host": host, "pid": pid, "teacher_id": teacher_id, "contexts": contexts}))
    if age_s:
        t = time.time() - age_s
        os.utime(path, (t, t))
    return path


def test_claims_of_crashed_or_live_writers(tiny, tmp_path):
    import socket

    data = tmp_path / "d"
    shutil.copytree(tiny, data)
    backend = StandIn()
    probe = label(LabelConfig(data=data, rounds=1, limit=0), backend=backend)  # no work: just the teacher id
    tid, every = probe.teacher_id, list(distinct_contexts(Dataset.open(data)))
    host = socket.gethostname()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _claim(data, tid, every, host, dead.pid)                        # a crashed writer on this machine
    _claim(data, tid, every, "elsewhere", 1, age_s=2 * claims.CLAIM_TTL_S)  # silent too long, on another host
    result = label(LabelConfig(data=data, rounds=1), backend=backend)
    assert result.contexts_labelled == len(every) and not result.elsewhere
    assert not list((data / claims.CLAIMS).glob("*.json"))  # stale claims removed, our own released
    # a live writer's claim is left to it, and said so
    again = tmp_path / "e"
    shutil.copytree(tiny, again)
    _claim(again, tid, every[:3], host, os.getppid())
    result = label(LabelConfig(data=again, rounds=1), backend=backend)
    assert result.contexts_labelled == len(every) - 3 and sum(result.elsewhere.values()) == 3
    assert f"{host} pid {os.getppid()}" in result.elsewhere


def test_two_refreshing_trainings_on_one_store(labelled, tmp_path):
    """Two trainings on the same seed meet the same unlabelled situations and refresh them into one
    store at once: each (context, agent, round) lands once, and both runs end up with all of them."""
    store = tmp_path / "store"
    shutil.copytree(labelled, store)
    before = _label_keys(store)[0]
    config = tmp_path / "tiny.toml"
    config.write_text("num_envs = 2\nrollout_steps = 24\nepochs = 1\neval_episodes = 1\nrefresh_contexts = 2\n"
                      "total_steps = 96\nanneal_steps = 100000\n")
    cli = str(Path(sys.executable).with_name("llm4marl"))
    procs = [subprocess.Popen([cli, "train", "--env", "RedBlueDoors-6x6", "--labels", str(store), "--refresh",
                               "--config", str(config), "--out", str(tmp_path / f"run{i}")],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outputs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    n, keys = _label_keys(store)
    assert n == keys > before
    new = [duckdb.sql(f"select sum(new_labels) from '{tmp_path}/run{i}/metrics.parquet'").fetchall()[0][0]
           for i in range(2)]
    assert sum(new) == _contexts_in(store) - _contexts_in(labelled)  # each new situation stored by one run
    assert not list((store / claims.CLAIMS).glob("*.json"))


def _contexts_in(data: Path) -> int:
    return duckdb.sql(f"select count(distinct context_id) from '{data}/labels/*.parquet'").fetchall()[0][0]


# -- 3. labels mean what they say only in their own env configuration --------------------------------


@pytest.fixture(scope="module")
def three_agents(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RedBlueDoors-8x8 with agents=3, labelled by the stand-in."""
    data = tmp_path_factory.mktemp("a3") / "rbd8"
    collect(CollectConfig(env="RedBlueDoors-8x8", out=data, episodes=2, policy="oracle", seed=0,
                          env_kwargs={"agents": 3}))
    label(LabelConfig(data=data, rounds=1), backend=StandIn())
    return data


def test_train_and_eval_default_to_the_datasets_env_kwargs(three_agents, tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(TrainConfig(env="RedBlueDoors-8x8", out=out, labels=three_agents, refresh=False, **TINY))
    assert trainer.n_agents == 3 and trainer.config.env_kwargs == {"agents": 3}
    config = tmp_path / "tiny.toml"
    config.write_text("num_envs = 2\nrollout_steps = 32\nepochs = 1\neval_episodes = 1\ntotal_steps = 64\n")
    result = runner.invoke(app, ["train", "--labels", str(three_agents), "--no-refresh", "--config", str(config),
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads((out / CONFIG).read_text())["env_kwargs"] == {"agents": 3}
    result = runner.invoke(app, ["eval", "--teacher", str(three_agents), "--episodes", "1", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output


def test_labels_of_another_configuration_are_refused(three_agents, tmp_path):
    cases = [
        ["train", "--env", "RedBlueDoors-8x8", "--env-arg", "agents=2", "--labels", str(three_agents),
         "--out", str(tmp_path / "a")],
        ["train", "--env", "RedBlueDoors-6x6", "--env-arg", "agents=3", "--labels", str(three_agents),
         "--out", str(tmp_path / "b")],
        ["eval", "--teacher", str(three_agents), "--env-arg", "agents=2", "--out", str(tmp_path / "c")],
    ]
    for args in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert "RedBlueDoors-8x8-v1" in result.output and "Traceback" not in result.output
        assert result.output.strip().count("\n") == 0, result.output
    assert "agents=3" in result.output and "agents=2" in result.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_run_that_meets_no_label_says_so(tiny, tmp_path, caplog):
    """Labels that cover nothing the run meets: the KL term is off, and the log says so, once."""
    data = tmp_path / "d"
    shutil.copytree(tiny, data)
    label(LabelConfig(data=data, rounds=1, limit=1), backend=StandIn())
    store = Dataset.open(data)
    (part,) = store.part_paths(LABELS)
    table = pq.read_table(part)
    never = pa.array(["0123456789abcdef"] * table.num_rows)  # a situation no run can meet
    store.write_part(LABELS, part.name.replace(part.name[-12:-8], "ffff"),
                     table.set_column(table.schema.get_field_index("context_id"), "context_id", never),
                     {"teacher_id": table["teacher_id"][0].as_py(), "contexts": 1, "llm_calls": 0,
                      "invalid_contexts": 0})
    store.remove_part(LABELS, part.name)
    cfg = TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "run", labels=data, refresh=False,
                      total_steps=2 * 64, anneal_steps=10_000, **TINY)
    with caplog.at_level(logging.WARNING, logger="llm4marl"):
        result = train(cfg)
    assert [row["label_hit_rate"] for row in result.metrics] == [0.0, 0.0]
    assert "iteration 1: no agent-step had a label" in caplog.text and caplog.text.count("no agent-step") == 1
