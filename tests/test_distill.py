"""Stage three: the loss math pinned on hand-computed cases, and tiny real training runs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from llm4marl.distill.losses import (
    RunningNorm,
    clipped_value_loss,
    gae,
    kl_to_teacher,
    ppo_policy_loss,
)
from llm4marl.distill.schedules import linear as teacher_coef
from llm4marl.distill.teacher import TeacherPolicy, parse_teacher, sharpen
from llm4marl.distill.train import METRICS, TrainConfig, Trainer, train
from llm4marl.envs import make
from llm4marl.errors import UserError
from llm4marl.pipeline.situation import SituationTracker


def test_gae_against_a_hand_computed_case():
    g, lam = 0.9, 0.8
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    values = torch.tensor([[0.5], [0.4], [0.3]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    last = torch.tensor([0.2])
    adv, ret = gae(rewards, values, dones, last, g, lam)
    d2 = 2.0 + g * 0.2 - 0.3                     # t = 2 bootstraps from last
    d1 = 0.0 - 0.4                               # t = 1 ends an episode: no bootstrap
    d0 = 1.0 + g * 0.4 - 0.5
    a2, a1 = d2, d1                              # the episode boundary cuts the sum
    a0 = d0 + g * lam * a1
    assert adv.squeeze().tolist() == pytest.approx([a0, a1, a2])
    assert ret.squeeze().tolist() == pytest.approx([a0 + 0.5, a1 + 0.4, a2 + 0.3])


def test_clipped_policy_loss():
    old = torch.zeros(2)
    adv = torch.tensor([1.0, -1.0])
    new = torch.log(torch.tensor([1.5, 0.5])).requires_grad_()
    loss, approx_kl, clip_frac = ppo_policy_loss(new, old, adv, clip=0.2)
    # both ratios are outside [0.8, 1.2] on the side where clipping binds: min(r A, clip(r) A)
    assert loss.item() == pytest.approx(-(1.2 * 1.0 + 0.8 * -1.0) / 2)
    loss.backward()
    assert new.grad.abs().max().item() == 0.0  # clipped: no gradient
    assert clip_frac.item() == 1.0 and approx_kl.item() > 0
    inside = torch.log(torch.tensor([1.1, 0.9])).requires_grad_()
    loss2, _, frac2 = ppo_policy_loss(inside, old, adv, clip=0.2)
    loss2.backward()
    assert loss2.item() == pytest.approx(-(1.1 - 0.9) / 2) and frac2.item() == 0 and inside.grad.abs().min() > 0


def test_clipped_value_loss_takes_the_worse_error():
    old, ret = torch.tensor([0.0]), torch.tensor([1.0])
    # the new value moved past the clip range towards the return: the clipped error (1 - 0.2) counts
    assert clipped_value_loss(torch.tensor([0.9]), old, ret, 0.2).item() == pytest.approx(0.5 * 0.8 ** 2)
    # moving away: the unclipped error is the worse one
    assert clipped_value_loss(torch.tensor([-0.5]), old, ret, 0.2).item() == pytest.approx(0.5 * 1.5 ** 2)
    # Huber beyond delta is linear
    assert clipped_value_loss(torch.tensor([0.0]), old, torch.tensor([30.0]), 0.2, 10.0).item() == \
        pytest.approx(10 * (30 - 5))
    # no clip (--no-value-clip): the plain error, so the critic may follow the return at once
    assert clipped_value_loss(torch.tensor([0.9]), old, ret, None).item() == pytest.approx(0.5 * 0.1 ** 2)


def test_critic_fit_is_cleanrl_explained_variance():
    from llm4marl.distill.train import _critic_fit

    returns = torch.tensor([0.0, 1.0, 2.0, 3.0])
    assert _critic_fit(returns.clone(), returns)["explained_variance"] == pytest.approx(1.0)   # exact values
    flat = _critic_fit(torch.full((4,), 1.5), returns)                                         # the mean alone
    assert flat["explained_variance"] == pytest.approx(0.0)
    assert (flat["value_mean"], flat["return_mean"]) == pytest.approx((1.5, 1.5))
    assert _critic_fit(-returns, returns)["explained_variance"] < 0  # worse than the mean
    assert math.isnan(_critic_fit(torch.ones(4), torch.ones(4))["explained_variance"])  # no variance to explain


def test_kl_is_a_mean_over_labelled_steps():
    teacher = torch.tensor([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0], [0.2, 0.3, 0.5]])
    student = torch.log_softmax(torch.tensor([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0], [3.0, 0.0, 0.0]]), -1)
    mask = torch.tensor([1.0, 1.0, 0.0])
    manual = [sum(p * (math.log(p) - q) for p, q in zip(t, s, strict=True) if p > 0)
              for t, s in zip(teacher.tolist(), student.tolist(), strict=True)]
    kl = kl_to_teacher(teacher, student, mask)
    assert kl.item() == pytest.approx((manual[0] + manual[1]) / 2)
    # duplicating the batch leaves it unchanged: a mean, not a sum
    assert kl_to_teacher(teacher.repeat(3, 1), student.repeat(3, 1), mask.repeat(3)).item() == pytest.approx(kl.item())
    assert kl_to_teacher(teacher, student, torch.zeros(3)).item() == 0.0
    assert kl_to_teacher(teacher[:1], torch.log(teacher[:1].clamp_min(1e-12)), mask[:1]).item() == pytest.approx(0.0)


def test_teacher_coefficient_schedule():
    assert teacher_coef(0, 2.0, 100) == 2.0
    assert teacher_coef(50, 2.0, 100) == pytest.approx(1.0)
    assert teacher_coef(100, 2.0, 100) == 0.0 and teacher_coef(500, 2.0, 100) == 0.0
    assert teacher_coef(0, 2.0, 0) == 0.0


def test_running_norm_matches_numpy():
    norm = RunningNorm()
    a, b = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 20.0])
    norm.update(a)
    norm.update(b)
    allx = torch.cat([a, b]).double()
    assert norm.mean == pytest.approx(allx.mean().item(), rel=1e-4)
    assert norm.var == pytest.approx(allx.var(unbiased=False).item(), rel=1e-4)
    x = torch.tensor([5.0])
    assert norm.denormalise(norm.normalise(x)).item() == pytest.approx(5.0)


def test_teacher_sources():
    assert parse_teacher("oracle:0.25") == ("oracle", 0.25)
    assert parse_teacher("oracle-local") == ("oracle-local", 1.0)
    assert parse_teacher("oracle-local:0.5") == ("oracle-local", 0.5)
    assert TeacherPolicy("oracle-local").chooser == "local" and TeacherPolicy("oracle").chooser == "full"
    assert TeacherPolicy("uniform").chooser is None
    with pytest.raises(UserError, match="unknown --teacher 'oracle:2'"):
        parse_teacher("oracle:2")
    env = make("RedBlueDoors-6x6")
    obs, _ = env.reset(seed=0)
    tracker = SituationTracker(env)
    tracker.reset(obs)
    uniform = TeacherPolicy("uniform").distribution(tracker, 0)
    oracle = TeacherPolicy("oracle").distribution(tracker, 0)
    half = TeacherPolicy("oracle:0.5").distribution(tracker, 0)
    assert uniform.sum() == pytest.approx(1) and oracle.max() == pytest.approx(1)
    assert half == pytest.approx(0.5 * oracle + 0.5 * uniform)
    table = {(tracker.context_id, 0): (tracker.options[0], [1.0] + [0.0] * (len(tracker.options[0]) - 1))}
    labels = TeacherPolicy("labels", table)
    assert labels.distribution(tracker, 0) is not None and labels.distribution(tracker, 1) is None


def test_teacher_temperature_sharpens_and_softens():
    assert sharpen([0.5, 0.3, 0.2, 0.0], 1.0) == [0.5, 0.3, 0.2, 0.0]
    sharp = sharpen([0.5, 0.3, 0.2, 0.0], 0.5)  # squares, renormalised
    assert sharp == pytest.approx([0.25 / 0.38, 0.09 / 0.38, 0.04 / 0.38, 0.0])
    soft = sharpen([0.5, 0.3, 0.2, 0.0], 1e6)  # towards uniform over the options the teacher allows
    assert soft == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.0], abs=1e-5)
    env = make("RedBlueDoors-6x6")
    obs, _ = env.reset(seed=0)
    tracker = SituationTracker(env)
    tracker.reset(obs)
    options = tracker.options[0]
    probs = [0.6] + [0.4 / (len(options) - 1)] * (len(options) - 1)
    table = {(tracker.context_id, 0): (options, probs)}
    _, sharpened = TeacherPolicy("labels", table, temperature=0.25).option_probs(tracker, 0)
    assert sharpened[0] > 0.95 and sum(sharpened) == pytest.approx(1.0)
    assert TeacherPolicy("labels", table).option_probs(tracker, 0) == (options, probs)  # as labelled
    _, half = TeacherPolicy("oracle:0.5", temperature=0.5).option_probs(tracker, 0)
    assert max(half) > 0.5 + 0.5 / len(options)  # the chooser's option gains
    with pytest.raises(UserError, match="--teacher-temperature must be > 0"):
        TeacherPolicy("uniform", temperature=0.0)


TINY = {"num_envs": 2, "rollout_steps": 32, "epochs": 2, "eval_every": 2, "eval_episodes": 2}


@pytest.fixture()
def store(labelled: Path, tmp_path: Path) -> Path:
    """A private copy of the labelled dataset: training with refresh appends to its store."""
    import shutil

    copy = tmp_path / "store"
    shutil.copytree(labelled, copy)
    return copy


def test_training_on_text_v2_labels_looks_them_up_in_text_v2(llm, tmp_path: Path):
    from llm4marl.datasets.store import Dataset
    from llm4marl.pipeline.collect import CollectConfig, collect
    from llm4marl.pipeline.label import LabelConfig, label

    data = tmp_path / "v2"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=data, episodes=2, policy="oracle", seed=3, text=2))
    label(LabelConfig(data=data, rounds=1, limit=6), backend=llm)  # the most visited situations
    config = TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "run", labels=data, total_steps=2 * 32,
                         anneal_steps=1000, refresh=False, **TINY)
    trainer = Trainer(config)
    assert trainer.teacher.text_version == 2 and all(t.text_version == 2 for t in trainer.trackers)
    stored = {cid for cid, _ in trainer.teacher.table}
    assert Dataset.open(data).text_version == 2 and stored
    metrics = train(config).metrics
    assert metrics[0]["label_hit_rate"] > 0  # a v1 tracker would find none of these ids


def test_tiny_training_run_from_real_labels(store, tmp_path: Path):
    result = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "run", labels=store,
                               total_steps=2 * 32 * 3, anneal_steps=1000, **TINY))
    assert result.iterations == 3
    metrics = pq.read_table(tmp_path / "run" / METRICS).to_pylist()
    assert [m["iteration"] for m in metrics] == [1, 2, 3]
    # the first steps are situations the labels know; later ones drift away from a two-episode dataset
    assert metrics[0]["label_hit_rate"] > 0 and math.isfinite(metrics[0]["kl_to_teacher"])
    assert all(0 <= m["label_hit_rate"] <= 1 for m in metrics)
    assert metrics[0]["teacher_coef"] == 1.0 and metrics[2]["teacher_coef"] < 1.0
    assert math.isfinite(metrics[1]["eval_success_rate"])
    for name in ("config.json", "checkpoint-latest.pt", "checkpoint-best.pt"):
        assert (tmp_path / "run" / name).exists()


def test_a_student_of_the_local_chooser(tmp_path: Path, monkeypatch):
    config = TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "run", teacher="oracle-local", total_steps=2 * 32 * 2,
                         **TINY)
    trainer = Trainer(config)
    assert all(tr._local is not None and tr._chooser is None for tr in trainer.trackers)
    metrics = train(config).metrics
    assert metrics[0]["label_hit_rate"] == 1.0 and metrics[0]["kl_to_teacher"] > 0  # a teacher at every step
    assert json.loads((tmp_path / "run" / "config.json").read_text())["teacher"] == "oracle-local"
    from llm4marl.pipeline import oracle

    monkeypatch.delitem(oracle._LOCAL_CHOOSERS, "blockedunlockpickup")  # as a family of a user's own would be
    with pytest.raises(UserError, match="no local chooser for the 'blockedunlockpickup' envs"):
        train(TrainConfig(env="BlockedUnlockPickup", out=tmp_path / "bup", teacher="oracle-local", **TINY))
    assert not (tmp_path / "bup").exists()  # refused before anything was written


def _metrics(path: Path) -> list[dict]:
    rows = pq.read_table(path / METRICS).to_pylist()
    timing = ("sps", "seconds")
    return [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items() if k not in timing}
            for r in rows]


def test_same_seed_same_metrics(tmp_path: Path):
    for name in ("a", "b"):
        train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / name, teacher="oracle", total_steps=2 * 32 * 2,
                          **TINY))
    a, b = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert a == b


def test_resume_gives_the_uninterrupted_result(tmp_path: Path):
    full = TrainConfig(env="LockedHallway-2Rooms", out=tmp_path / "full", teacher="uniform",
                       total_steps=2 * 32 * 4, **TINY)
    train(full)
    half = TrainConfig(env="LockedHallway-2Rooms", out=tmp_path / "half", teacher="uniform",
                       total_steps=2 * 32 * 2, **TINY)
    train(half)
    train(TrainConfig(env="-", out=tmp_path / "half", total_steps=2 * 32 * 4), resume=True)
    assert _metrics(tmp_path / "half") == _metrics(tmp_path / "full")


def test_bad_inputs(labelled, tmp_path: Path):
    with pytest.raises(UserError, match="were made on RedBlueDoors-6x6-v1, this run is on LockedHallway-2Rooms-v1: "):
        train(TrainConfig(env="LockedHallway-2Rooms", out=tmp_path / "x", labels=labelled, **TINY))
    with pytest.raises(UserError, match="nothing to resume"):
        train(TrainConfig(env="-", out=tmp_path / "none"), resume=True)
    with pytest.raises(UserError, match="needs --labels"):
        train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "y", teacher="labels", **TINY))
    train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "z", total_steps=64, **TINY))
    with pytest.raises(UserError, match="already holds a training run"):
        train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "z", total_steps=64, **TINY))


def test_a_run_folder_has_one_trainer_at_a_time(tmp_path: Path):
    import subprocess
    import sys

    run = tmp_path / "run"
    train(TrainConfig(env="RedBlueDoors-6x6", out=run, total_steps=64, **TINY))
    holder = subprocess.Popen(  # another process training this folder, as far as the lock can tell
        [sys.executable, "-c", "import sys, time; from pathlib import Path; from llm4marl.distill.runs import "
         "training_lock\nwith training_lock(Path(sys.argv[1])):\n print('held', flush=True); time.sleep(60)", str(run)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        before = (run / "checkpoint-latest.pt").read_bytes()
        with pytest.raises(UserError, match=rf"{run} is being trained right now \(host .*, pid {holder.pid}, since "):
            train(TrainConfig(env="-", out=run, total_steps=64 * 2), resume=True)
        assert (run / "checkpoint-latest.pt").read_bytes() == before
    finally:
        holder.kill()  # dies without releasing anything: the kernel drops its lock
        holder.wait()
    assert f"pid {holder.pid}" in (run / ".train.lock").read_text()  # its note is left, and means nothing now
    assert train(TrainConfig(env="-", out=run, total_steps=64 * 2), resume=True).iterations == 2


def test_a_live_runs_metrics_are_read_whole(tmp_path: Path):
    """`report` or a progress check reading metrics.parquet while a trainer replaces it: pyarrow's
    read_table(path) opens the path twice and tore ~1 read in 10 this way (measured); read_metrics never."""
    import threading
    import time

    import pyarrow as pa

    from llm4marl.datasets.files import atomic_write_parquet
    from llm4marl.distill.runs import read_metrics

    assert read_metrics(tmp_path) == []
    path, stop = tmp_path / METRICS, threading.Event()
    atomic_write_parquet(path, pa.table({"iteration": [1.0]}))

    def trainer() -> None:
        n = 1
        while not stop.is_set():
            n += 1
            atomic_write_parquet(path, pa.table({"iteration": [float(i) for i in range(1, n + 1)]}))

    thread = threading.Thread(target=trainer)
    thread.start()
    try:
        reads, end = [], time.monotonic() + 1.5
        while time.monotonic() < end:
            reads.append([r["iteration"] for r in read_metrics(tmp_path)])
    finally:
        stop.set()
        thread.join()
    assert len(reads) > 100 and all(r == [float(i) for i in range(1, len(r) + 1)] for r in reads)
    assert len({len(r) for r in reads}) > 10  # the file did change under the reads


def test_nan_stops_and_keeps_the_last_good_checkpoint(tmp_path: Path, monkeypatch):
    import llm4marl.distill.train as module

    run = tmp_path / "run"
    train(TrainConfig(env="RedBlueDoors-6x6", out=run, total_steps=2 * 32, **TINY))
    good = (run / "checkpoint-latest.pt").read_bytes()
    real = module.ppo_policy_loss

    def broken(*args, **kwargs):  # type: ignore[no-untyped-def]
        loss, kl, frac = real(*args, **kwargs)
        return loss * float("nan"), kl, frac

    monkeypatch.setattr(module, "ppo_policy_loss", broken)
    with pytest.raises(module.TrainingDiverged, match="the loss became nan at iteration 2"):
        train(TrainConfig(env="-", out=run, total_steps=2 * 32 * 2), resume=True)
    assert (run / "checkpoint-latest.pt").read_bytes() == good
    assert len(pq.read_table(run / METRICS)) == 1


def test_refresh_adds_labels_that_a_second_run_finds(store, tmp_path: Path):
    from llm4marl.datasets.store import Dataset

    before = Dataset.open(store).manifest["counts"]["labels_rows"]
    first = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "a", labels=store, total_steps=2 * 32 * 2,
                              refresh_contexts=3, anneal_steps=10_000, **TINY))
    new = sum(m["new_labels"] for m in first.metrics)
    assert new > 0
    after = Dataset.open(store).manifest["counts"]
    assert after["labels_rows"] == before + sum(  # one round: one row per agent of each new context
        2 for _ in range(new))
    second = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "b", labels=store, total_steps=2 * 32,
                               refresh=False, anneal_steps=10_000, **TINY))
    assert second.metrics[0]["label_hit_rate"] > first.metrics[0]["label_hit_rate"]
    assert second.metrics[0]["new_labels"] == 0
