"""The student's options: what each actor sees, lambda schedules, the distillation pass."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from llm4marl.distill import schedules
from llm4marl.distill.actors import (
    LOG_VISITS,
    REVISITS,
    LogRevisitsInput,
    MapInput,
    RevisitsInput,
    ViewInput,
    build_actor,
    observe,
)
from llm4marl.distill.config import TrainConfig, check
from llm4marl.distill.evaluate import evaluate_run
from llm4marl.distill.networks import CELL, Critic, CriticInput, fuse
from llm4marl.distill.train import METRICS, Trainer, train
from llm4marl.envs import make
from llm4marl.errors import UserError
from llm4marl.pipeline.situation import SituationTracker

TINY = {"num_envs": 2, "rollout_steps": 32, "epochs": 1, "eval_every": 1, "eval_episodes": 2}


def test_llm4teach_schedule():
    assert schedules.llm4teach(0, 10.0) == 10.0
    assert schedules.llm4teach(100, 10.0) == pytest.approx(9.5)
    assert schedules.llm4teach(1980, 10.0) == pytest.approx(0.1)  # 10 - 0.005 * 1980 = 0.1
    assert schedules.llm4teach(2500, 10.0) == pytest.approx(0.1)  # the floor
    assert schedules.llm4teach(3000, 10.0) == 0.0 and schedules.llm4teach(5000, 10.0) == 0.0


def test_adaptive_schedule_follows_the_gap_to_the_teacher():
    assert schedules.adaptive(0.0, 0.8, 2.0) == 2.0
    assert schedules.adaptive(0.4, 0.8, 2.0) == pytest.approx(1.0)
    assert schedules.adaptive(0.8, 0.8, 2.0) == 0.0 and schedules.adaptive(0.9, 0.8, 2.0) == 0.0
    assert schedules.adaptive(-1.0, 0.8, 2.0) == 2.0  # never above lambda_0
    assert schedules.adaptive(0.3, 0.0, 2.0) == 0.0 and schedules.adaptive(0.3, math.nan, 2.0) == 0.0


def test_plateau_schedule_halves_lambda_when_the_kl_stops_falling():
    p = schedules.Plateau(1.0, patience=2)
    assert [p.update(k) for k in (1.0, 0.8, 0.6)] == [1.0, 1.0, 1.0]   # improving
    assert [p.update(k) for k in (0.6, 0.599)] == [1.0, 0.5]           # two iterations without 1 %: halve
    assert p.update(math.nan) == 0.5                                   # no labelled step: no news
    assert [p.update(0.3), p.update(0.3), p.update(0.3)] == [0.5, 0.5, 0.25]
    for _ in range(20):
        p.update(0.3)
    assert p.coef == 0.0 and p.update(0.01) == 0.0                     # below 1 % of lambda_0: off for good


def test_running_return_weights_episodes():
    r = schedules.RunningReturn(episodes=20)
    r.update(1.0, 10)
    assert r.value == pytest.approx(1.0)
    r.update(0.0, 10)  # keeps half of the old weight (10 * 0.5 = 5) against 10 new episodes
    assert r.value == pytest.approx(5 / 15)
    r.update(0.5, 0)  # no episode finished: unchanged
    assert r.value == pytest.approx(5 / 15)
    r.update(0.2, 40)  # a full window of new episodes replaces the past
    assert r.value == pytest.approx(0.2)


def test_map_input_marks_the_agent_its_facing_and_what_it_sees_now():
    env = make("RedBlueDoors-6x6")
    obs, _ = env.reset(seed=3)
    tracker = SituationTracker(env, oracle=False)
    tracker.reset(obs)
    inp = MapInput(env)
    x = observe(inp, [env], [obs], [tracker])
    assert x.shape == (2, inp.dim)
    grid = x[:, : inp.channels * inp.width * inp.height].reshape(2, inp.channels, inp.width, inp.height)
    for a in range(2):
        px, py = tracker.positions[a]
        me = grid[a, CELL]
        assert me[px, py] == 1 and me.sum() == 1
        facing = grid[a, CELL + 3: CELL + 7]
        assert facing[tracker.directions[a], px, py] == 1 and facing.sum() == 1
        in_view = grid[a, CELL + 1] > 0
        assert np.array_equal(in_view, tracker.memory.seen_at[a] == tracker.memory.clock)
        cells = grid[a, :CELL].sum(0)
        assert np.all(cells == 3)  # type, colour and state one-hot in every cell (unseen is a type)
    # the view input is the MAPPO one, whatever the tracker
    view = observe(ViewInput(env), [env], [obs], [tracker])
    assert view.shape == (2, ViewInput(env).dim)


def test_the_revisits_input_is_the_gru_input_plus_the_capped_count():
    env = make("RedBlueDoors-6x6")
    obs, _ = env.reset(seed=1)
    for _ in range(6):  # agent 0 turns on the spot: back at its start facing after 4 turns
        obs, *_ = env.step({"agent_0": 0, "agent_1": 2})
    inp, view = RevisitsInput(env), ViewInput(env)
    x = observe(inp, [env], [obs], [None])
    assert x.shape == (2, view.dim + REVISITS) and inp.dim == view.dim + REVISITS
    assert np.array_equal(x[:, :view.dim], observe(view, [env], [obs], [None]))
    counts = np.minimum(env.revisits(), REVISITS - 1)
    assert counts[0] == 1 and np.array_equal(x[:, view.dim:].argmax(1), counts) and np.all(x[:, view.dim:].sum(1) == 1)


def test_the_log_revisits_input_keeps_growing_where_the_one_hot_stops():
    env = make("SimpleDoorKey")
    obs, _ = env.reset(seed=1)
    capped, uncapped = RevisitsInput(env), LogRevisitsInput(env)
    seen = []
    for _turn in range(1, 33):  # turning left on the spot: back at the start facing every 4th turn
        obs, *_ = env.step({"agent_0": 0})
        x = observe(uncapped, [env], [obs], [None])
        assert x.shape == (1, capped.dim + 1) and np.array_equal(x[:, :-1], observe(capped, [env], [obs], [None]))
        seen.append(float(x[0, -1]))
        assert seen[-1] == pytest.approx(min(np.log2(1 + env.revisits()[0]) / LOG_VISITS, 1.0))
    laps = seen[3::4]  # at the start facing after 4, 8, ... turns: 1, 2, ... earlier visits
    assert np.all(np.diff(laps) > 0) and len(laps) == 8  # past the third lap, where the one-hot stays at 3+
    assert observe(capped, [env], [obs], [None])[0, -REVISITS:].argmax() == REVISITS - 1


def test_every_actor_trains_evaluates_and_resumes_exactly(tmp_path: Path):
    for actor in ("view", "gru", "gru-visits", "gru-visits-log", "map"):
        kw = {**TINY, "teacher": "oracle", "actor": actor, "distill_epochs": 2, "anneal_steps": 1000}
        full = train(TrainConfig(env="SimpleDoorKey", out=tmp_path / f"{actor}-full", total_steps=3 * 64, **kw))
        train(TrainConfig(env="SimpleDoorKey", out=tmp_path / f"{actor}-cut", total_steps=2 * 64, **kw))
        resumed = train(TrainConfig(env="-", out=tmp_path / f"{actor}-cut", total_steps=3 * 64), resume=True)
        drop = ("sps", "seconds")
        strip = [{k: v for k, v in r.items() if k not in drop} for r in full.metrics]
        again = [{k: v for k, v in r.items() if k not in drop} for r in resumed.metrics]
        assert _nan_equal(strip, again), actor
        assert not math.isnan(full.metrics[-1]["kl_after_distill"])
        greedy, sampled = evaluate_run(tmp_path / f"{actor}-full", episodes=2, seed=1, save=False)
        assert greedy.episodes == sampled.episodes == 2


def _nan_equal(a: list[dict], b: list[dict]) -> bool:
    norm = [[{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]
            for rows in (a, b)]
    return norm[0] == norm[1]


def test_a_replayed_chunk_gives_the_probabilities_actions_were_sampled_with(tmp_path: Path):
    """With lr 0 nothing moves, so the PPO ratio of every agent-step must be exactly 1: the GRU
    chunks replay the rollout's hidden states (an episode boundary inside a chunk included)."""
    trainer = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "g", actor="gru", lr=0.0, num_envs=4,
                                  rollout_steps=64, minibatches=4))
    for _ in range(3):
        row = trainer.iteration()
        assert abs(row["approx_kl"]) < 1e-6 and row["clip_fraction"] == 0.0
    assert row["episodes"] > 0  # episodes ended inside chunks


def test_the_distillation_pass_brings_the_student_closer_to_its_teacher(tmp_path: Path):
    """Actor-only KL passes over a batch's labelled steps leave the student much closer to the
    teacher there than it was during the RL epochs."""
    before = {}
    for passes in (0, 20):
        torch.manual_seed(0)
        trainer = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / str(passes), teacher="oracle",
                                      distill_epochs=passes, epochs=1, num_envs=4, rollout_steps=64))
        row = trainer.iteration()
        before[passes] = row
    assert math.isnan(before[0]["kl_after_distill"])
    assert before[20]["kl_after_distill"] < 0.5 * before[20]["kl_to_teacher"]


def test_the_adaptive_schedule_measures_the_teacher_first(tmp_path: Path):
    trainer = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "a", teacher="oracle", schedule="adaptive",
                                  **TINY))
    assert trainer.teacher_return > 0.5  # the chooser alone solves DoorKey
    row = trainer.iteration()
    assert row["teacher_coef"] == pytest.approx(1.0)  # the student has earned nothing yet
    trainer.student_return.update(trainer.teacher_return, 100)
    assert trainer._coef() == 0.0


def test_bad_student_settings(tmp_path: Path):
    for kw, message in (({"actor": "brain"}, "unknown --actor 'brain'"),
                        ({"schedule": "cosine"}, "unknown --schedule 'cosine'"),
                        ({"distill_epochs": -1}, "--distill-epochs must be >= 0"),
                        ({"target_kl": -0.1}, "--target-kl must be >= 0")):
        with pytest.raises(UserError, match=message):
            Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path, **kw))


def test_target_kl_stops_the_ppo_epochs_once_the_policy_has_moved_that_far(tmp_path: Path):
    rows = {}
    for target in (0.0, 1e-9, 10.0):
        torch.manual_seed(0)
        trainer = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / str(target), target_kl=target, epochs=4,
                                      minibatches=2, lr=1e-2, num_envs=4, rollout_steps=64))
        rows[target] = trainer.iteration()
    assert rows[0.0]["ppo_steps"] == 8       # off: every epoch, every minibatch
    assert rows[10.0]["ppo_steps"] == 8      # never that far
    assert rows[1e-9]["ppo_steps"] == 1      # any step moves it further: only the first is taken
    assert rows[1e-9]["approx_kl"] == 0.0    # (measured before that step, from the rollout policy itself)


def test_threads_are_recorded_and_kept_by_resume(tmp_path: Path):
    """Float sums, so a run's every figure, depend on torch's thread count: config.json records the
    count used, and a resumed run trains with it whatever the resuming process had."""
    before = torch.get_num_threads()

    def stop(row: dict, total: int) -> None:
        raise KeyboardInterrupt  # after the first iteration is saved

    try:
        with pytest.raises(KeyboardInterrupt):
            train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "cut", total_steps=2 * 64, threads=1, **TINY),
                  on_iteration=stop)
        assert json.loads((tmp_path / "cut" / "config.json").read_text())["threads"] == 1
        torch.set_num_threads(2)
        assert TrainConfig(env="SimpleDoorKey", out=tmp_path / "x").threads == 2  # unset: torch's, resolved
        train(TrainConfig(env="-", out=tmp_path / "cut", total_steps=2 * 64), resume=True)
        assert torch.get_num_threads() == 1
        with pytest.raises(UserError, match="--threads"):
            Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "y", threads=0))
    finally:
        torch.set_num_threads(before)


def test_anneal_lr_falls_linearly_to_zero_and_resumes_exactly(tmp_path: Path):
    kw = {**TINY, "anneal_lr": True, "lr": 1e-3}
    trainer = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "t", total_steps=4 * 64, **kw))
    lrs = []
    for _ in range(4):
        trainer.iteration()
        lrs.append(trainer.optim.param_groups[0]["lr"])
    assert lrs == pytest.approx([1e-3, 0.75e-3, 0.5e-3, 0.25e-3])  # set before each iteration's update

    def stop(row: dict, total: int) -> None:
        if row["iteration"] == 2:
            raise KeyboardInterrupt  # as Ctrl-C does, after the iteration is saved

    full = train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "full", total_steps=4 * 64, **kw))
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "cut", total_steps=4 * 64, **kw), on_iteration=stop)
    resumed = train(TrainConfig(env="-", out=tmp_path / "cut", total_steps=4 * 64), resume=True)
    drop = ("sps", "seconds")
    assert _nan_equal([{k: v for k, v in r.items() if k not in drop} for r in full.metrics],
                      [{k: v for k, v in r.items() if k not in drop} for r in resumed.metrics])
    plain = train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "plain", total_steps=4 * 64,
                              **{**kw, "anneal_lr": False}))
    assert plain.metrics[-1]["policy_loss"] != full.metrics[-1]["policy_loss"]  # the setting is used


def test_no_adv_norm_leaves_the_advantages_as_gae_gives_them(tmp_path: Path):
    # lr 0, one epoch: the ratio is 1, so the policy loss is minus the mean advantage
    kw = {**TINY, "lr": 0.0, "teacher_coef": 0.0}
    normed = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "n", adv_norm="batch", **kw)).iteration()
    raw = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "r", **kw)).iteration()  # the default: off
    assert normed["policy_loss"] == pytest.approx(0.0, abs=1e-6)  # zero-mean advantages
    assert abs(raw["policy_loss"]) > 1e-4
    scaled = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "s", adv_norm="return", **kw))
    row = scaled.iteration()  # the same rollout: its advantages over the running std of the return
    std = (scaled.value_norm.var + 1e-8) ** 0.5
    assert std != pytest.approx(1.0, abs=1e-3)
    assert row["return_std"] == std  # the scales are logged, the advantages' as GAE gave them
    assert normed["adv_std"] == raw["adv_std"] == row["adv_std"] > 0
    assert row["policy_loss"] * std == pytest.approx(raw["policy_loss"], rel=1e-5)


def test_adv_norm_reads_the_old_on_off_form(tmp_path: Path):
    assert TrainConfig(env="SimpleDoorKey", out=tmp_path, adv_norm=True).adv_norm == "batch"
    old = {**TrainConfig(env="SimpleDoorKey", out=tmp_path).to_json(), "adv_norm": False}  # a 2026-12-18 config.json
    assert TrainConfig.from_json(old).adv_norm == "off"
    with pytest.raises(UserError, match="--adv-norm"):
        check(TrainConfig(env="SimpleDoorKey", out=tmp_path, adv_norm="std"))


def test_no_value_clip_is_used_and_recorded(tmp_path: Path):
    kw = {**TINY, "epochs": 4, "lr": 3e-3}
    clipped = train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "c", total_steps=2 * 64, value_clip=True, **kw))
    free = train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "f", total_steps=2 * 64, **kw))  # the default
    # the first batch is the same; over its epochs the value moves past the clip, where the losses part
    assert clipped.metrics[0]["value_loss"] != free.metrics[0]["value_loss"]
    assert json.loads((tmp_path / "f" / "config.json").read_text())["value_clip"] is False


def test_build_actor_shapes():
    env = make("LockedHallway-2Rooms")
    env.reset(seed=0)
    for kind in ("view", "gru", "gru-visits", "gru-visits-log", "map"):
        inp, net = build_actor(kind, env, 32)
        recurrent = kind.startswith("gru")
        out = net.step(torch.zeros(5, inp.dim), net.initial(5))[0] if recurrent else net(torch.zeros(5, inp.dim))
        assert out.shape == (5, 7)


def test_the_fused_input_layer_computes_the_same_function_and_gradients():
    """--fused-input: LayerNorm + first Linear as one product, for every actor and the critic, on
    one-hot inputs and on any floats; the same parameters (names included) either way."""
    env = make("LockedHallway-2Rooms")
    env.reset(seed=0)
    torch.manual_seed(0)
    nets = {kind: build_actor(kind, env, 32, aux=True) for kind in ("view", "gru", "gru-visits", "map")}
    critic = Critic(CriticInput(env).dim, 32)
    for name, net, dim in [*((k, n, i.dim) for k, (i, n) in nets.items()), ("critic", critic, CriticInput(env).dim)]:
        keys = list(net.state_dict())
        for x in ((torch.rand(6, dim) < 0.15).float(), torch.randn(6, dim)):
            out = {}
            for on in (False, True):
                fuse(net, on)
                net.zero_grad()
                if name.startswith("gru"):
                    y = net.sequence_with_aux(x.reshape(2, 3, dim), net.initial(3), torch.zeros(2, 3))
                    y = torch.cat([y[0].reshape(6, -1), y[1].reshape(6, -1)], 1)
                elif name == "critic":
                    y = net(x)[:, None]
                else:
                    y = torch.cat(net.with_aux(x), 1)
                y.pow(2).sum().backward()
                out[on] = (y.detach(), [p.grad.clone() for p in net.parameters()])
            assert torch.allclose(out[True][0], out[False][0], rtol=1e-4, atol=1e-5), name
            for g_on, g_off in zip(out[True][1], out[False][1], strict=True):
                assert torch.allclose(g_on, g_off, rtol=1e-3, atol=1e-4), name
        assert list(net.state_dict()) == keys
    fuse(critic, True)
    assert critic.net.fused and critic.net[:-1].fused and not critic.net[2:].fused


def test_metrics_hold_the_new_columns(tmp_path: Path):
    train(TrainConfig(env="SimpleDoorKey", out=tmp_path / "r", total_steps=64, teacher="oracle", **TINY))
    table = pq.read_table(tmp_path / "r" / METRICS)
    assert {"kl_after_distill", "teacher_return", "seconds", "value_mean", "return_mean",
            "explained_variance", "adv_std", "return_std"} <= set(table.column_names)
    assert not math.isnan(table["return_mean"][0].as_py())


def test_the_defaults_are_the_measured_student(tmp_path: Path):
    cfg = TrainConfig(env="SimpleDoorKey", out=tmp_path / "d", total_steps=300_000)
    assert (cfg.actor, cfg.hidden, cfg.entropy_coef, cfg.distill_epochs) == ("auto", 128, 0.0, 10)
    assert (cfg.epochs, cfg.minibatches, cfg.advisor) == (5, 1, 0.0)
    assert (cfg.adv_norm, cfg.value_clip) == ("off", False)  # the critic settings of 2026-12-19
    assert cfg.fused_input  # 2026-12-20
    assert cfg.anneal_steps == 30_000 and cfg.to_json()["anneal_steps"] == 30_000  # a tenth, recorded resolved
    assert TrainConfig(env="SimpleDoorKey", out=tmp_path, total_steps=300_000, anneal_steps=5).anneal_steps == 5


def test_the_default_actor_is_gru_visits_alone_and_gru_with_others_recorded_resolved(tmp_path: Path):
    for env, want in (("SimpleDoorKey", "gru-visits"), ("RedBlueDoors-6x6", "gru")):
        run = tmp_path / env
        train(TrainConfig(env=env, out=run, total_steps=64, teacher="oracle", **TINY))
        assert json.loads((run / "config.json").read_text())["actor"] == want
        greedy, _ = evaluate_run(run, episodes=1, seed=1, save=False)  # built as it trained
        assert greedy.episodes == 1
    with pytest.raises(UserError, match="auto, view"):
        check(TrainConfig(env="SimpleDoorKey", out=tmp_path / "x", actor="lstm"))


def test_a_run_saved_before_the_student_settings_loads_as_what_it_was(tmp_path: Path):
    """config.json of a run trained before --actor, --distill-epochs, --adv-norm and --no-value-clip
    existed: view, no distillation pass, advantages per batch, the value clipped -- not today's
    defaults -- for eval, report and --resume alike."""
    run = tmp_path / "old"
    kw = {**TINY, "teacher": "oracle", "actor": "view", "hidden": 64, "entropy_coef": 0.01, "distill_epochs": 0,
          "anneal_steps": 1000, "adv_norm": "batch", "value_clip": True,
          "fused_input": False}
    train(TrainConfig(env="SimpleDoorKey", out=run, total_steps=64, **kw))
    saved = json.loads((run / "config.json").read_text())
    for key in ("actor", "distill_epochs", "chunk_length", "distill_minibatches", "schedule", "adv_norm",
                "value_clip", "fused_input"):
        del saved[key]
    (run / "config.json").write_text(json.dumps(saved))
    cfg = TrainConfig.from_json(saved)
    assert (cfg.actor, cfg.distill_epochs, cfg.adv_norm, cfg.value_clip) == ("view", 0, "batch", True)
    assert not cfg.fused_input
    resumed = train(TrainConfig(env="-", out=run, total_steps=128), resume=True)
    assert resumed.iterations == 2 and math.isnan(resumed.metrics[-1]["kl_after_distill"])
    assert json.loads((run / "config.json").read_text())["actor"] == "view"
    greedy, _ = evaluate_run(run, episodes=2, seed=1, save=False)
    assert greedy.episodes == 2


# -- ADVISOR (--advisor ALPHA) ---------------------------------------------------------------------

def test_advisor_weights_follow_how_well_the_auxiliary_head_imitates():
    from llm4marl.distill.losses import advisor_weights, kl_per_step, kl_to_teacher, ppo_policy_loss

    teacher = torch.tensor([[1.0, 0.0], [0.5, 0.5], [1.0, 0.0]])
    aux = torch.log(torch.tensor([[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]])).requires_grad_()
    mask = torch.tensor([1.0, 1.0, 0.0])
    w = advisor_weights(teacher, aux, mask, alpha=2.0)
    assert not w.requires_grad
    assert w[0].item() == pytest.approx(0.9 ** 2)          # exp(-2 KL), KL = -log 0.9
    assert w[1].item() == pytest.approx(1.0) and w[2].item() == 0.0  # perfect imitation; no label
    student = torch.log(torch.tensor([[0.6, 0.4], [0.2, 0.8], [0.3, 0.7]]))
    per_step = kl_per_step(teacher, student)
    weighted = kl_to_teacher(teacher, student, mask, w)
    assert weighted.item() == pytest.approx(float((per_step[:2] * w[:2]).sum() / 2))
    assert kl_to_teacher(teacher, student, mask, torch.ones(3)).item() == pytest.approx(
        kl_to_teacher(teacher, student, mask).item())
    new, old, adv = torch.tensor([0.1, -0.2, 0.3]), torch.zeros(3), torch.tensor([1.0, -1.0, 2.0])
    plain = ppo_policy_loss(new, old, adv, 0.2)[0]
    assert ppo_policy_loss(new, old, adv, 0.2, torch.ones(3))[0].item() == pytest.approx(plain.item())
    assert ppo_policy_loss(new, old, adv, 0.2, torch.zeros(3))[0].item() == 0.0


def test_the_auxiliary_head_shares_the_features_and_changes_no_logit():
    env = make("RedBlueDoors-6x6")
    env.reset(seed=0)
    for kind in ("view", "gru", "map"):
        torch.manual_seed(0)
        inp, net = build_actor(kind, env, 16, aux=True)
        x = torch.rand(3, 4, inp.dim)
        if kind == "gru":
            h, starts = torch.rand(4, 16), torch.zeros(3, 4)
            logits, aux = net.sequence_with_aux(x, h, starts)
            assert torch.equal(logits, net.sequence(x, h, starts))
        else:
            logits, aux = net.with_aux(x[0])
            assert torch.equal(logits, net(x[0]))
        assert aux.shape == logits.shape and not torch.equal(aux, logits)
        assert not hasattr(build_actor(kind, env, 16)[1], "aux")  # off: the network (and its seeds) as before


def test_advisor_trains_its_auxiliary_head_and_resumes_exactly(tmp_path: Path):
    kw = {**TINY, "teacher": "oracle", "advisor": 4.0, "distill_epochs": 2, "anneal_steps": 10**6}
    full = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "full", total_steps=4 * 64, **kw))
    weights = [r["advisor_weight"] for r in full.metrics]
    assert all(0.0 < w <= 1.0 for w in weights) and weights[-1] > weights[0]  # the auxiliary head learns
    train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "cut", total_steps=2 * 64, **kw))
    resumed = train(TrainConfig(env="-", out=tmp_path / "cut", total_steps=4 * 64), resume=True)
    drop = ("sps", "seconds")
    assert _nan_equal([{k: v for k, v in r.items() if k not in drop} for r in full.metrics],
                      [{k: v for k, v in r.items() if k not in drop} for r in resumed.metrics])
    greedy, _ = evaluate_run(tmp_path / "full", episodes=2, seed=1, save=False)  # the checkpoint loads
    assert greedy.episodes == 2
    off = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "off", total_steps=64, **{**kw, "advisor": 0.0}))
    assert math.isnan(off.metrics[0]["advisor_weight"])
    with pytest.raises(UserError, match="--advisor"):
        Trainer(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "bad", advisor=-1.0))


def test_jump_start_lets_the_teacher_act_and_keeps_its_steps_out_of_ppo_and_the_success(tmp_path: Path):
    kw = {**TINY, "teacher": "oracle", "anneal_steps": 10**6, "actor": "gru"}
    student = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "a", **kw))
    for _ in range(4):
        student.iteration()
    assert student.episodes_started == 2  # an untrained student ends no episode in 128 steps (time limit 150)
    jumped = Trainer(TrainConfig(env="SimpleDoorKey", out=tmp_path / "b", **{**kw, "jump_start": 1000}))
    rows = [jumped.iteration() for _ in range(4)]
    assert jumped.episodes_started > 6  # the chooser acting finishes episode after episode
    for r in rows:  # the teacher acted every step: nothing for PPO, no episode of the student's own
        assert r["teacher_acted"] == 1.0 and r["jump_start"] == 1000
        assert r["policy_loss"] == 0.0 and r["value_loss"] == 0.0
        assert r["episodes"] == 0 and math.isnan(r["success_rate"])
        assert r["kl_to_teacher"] > 0.0  # ... but the KL term learns from its steps


def test_jump_start_shrinks_to_zero_at_the_anneal_and_resumes_exactly(tmp_path: Path):
    kw = {**TINY, "teacher": "oracle", "jump_start": 10, "anneal_steps": 4 * 64}
    full = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "full", total_steps=6 * 64, **kw))
    assert [r["jump_start"] for r in full.metrics] == [10, 8, 5, 3, 0, 0]  # ceil(10 (1 - steps / 256))
    acted = [r["teacher_acted"] for r in full.metrics]
    assert acted[0] > acted[3] > 0.0 and acted[4] == 0.0
    train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "cut", total_steps=3 * 64, **kw))
    resumed = train(TrainConfig(env="-", out=tmp_path / "cut", total_steps=6 * 64), resume=True)
    drop = ("sps", "seconds")
    assert _nan_equal([{k: v for k, v in r.items() if k not in drop} for r in full.metrics],
                      [{k: v for k, v in r.items() if k not in drop} for r in resumed.metrics])
    with pytest.raises(UserError, match="--jump-start needs a teacher"):
        Trainer(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "bad", jump_start=5))
    with pytest.raises(UserError, match="--jump-start"):
        Trainer(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "bad", teacher="oracle", jump_start=-1))


def test_situation_schedule_anneals_each_situation_from_when_the_student_first_meets_it(tmp_path: Path):
    assert schedules.situation(100, 100, 2.0, 50) == 2.0             # met just now: full weight
    assert schedules.situation(125, 100, 2.0, 50) == pytest.approx(1.0)
    assert schedules.situation(150, 100, 2.0, 50) == 0.0 and schedules.situation(900, 100, 2.0, 50) == 0.0
    kw = {**TINY, "teacher": "oracle", "schedule": "situation", "anneal_steps": 10**6}
    trainer = Trainer(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "t", total_steps=10 * 256,
                                  **{**kw, "num_envs": 8}))
    first = trainer.iteration()
    assert trainer.first_met and set(trainer.first_met.values()) <= set(range(0, 256, 8))  # met in the first batch
    assert first["teacher_coef"] > 0.99 and first["kl_to_teacher"] > 0
    for key in trainer.first_met:  # every situation met so far was met long ago: only new ones are taught
        trainer.first_met[key] = -10**7
    known = set(trainer.first_met)
    second = trainer.iteration()
    new = set(trainer.first_met) - known
    assert all(trainer.first_met[k] in range(256, 512, 8) for k in new)
    assert 0.0 <= second["teacher_coef"] < 0.9  # the steps of situations met before weigh nothing
    assert new and second["kl_to_teacher"] > 0  # (the KL over the steps still taught)
    # the distillation step follows the batch's mean weight: a few new situations do not get lambda_0's
    assert trainer.distill_optim.param_groups[0]["lr"] < 0.5 * trainer.config.lr
    # resumed, the first meetings are kept, so the run goes on as if never stopped
    full = train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "full", **{**kw, "anneal_steps": 3 * 64},
                             total_steps=6 * 64))
    train(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "cut", **{**kw, "anneal_steps": 3 * 64},
                      total_steps=3 * 64))
    resumed = train(TrainConfig(env="-", out=tmp_path / "cut", total_steps=6 * 64), resume=True)
    drop = ("sps", "seconds")
    assert _nan_equal([{k: v for k, v in r.items() if k not in drop} for r in full.metrics],
                      [{k: v for k, v in r.items() if k not in drop} for r in resumed.metrics])
    coefs = [r["teacher_coef"] for r in full.metrics]
    assert coefs[0] > 0.85 and coefs == sorted(coefs, reverse=True)
    assert coefs[3] > 0.0  # at the anneal's end (linear's lambda 0) the situations met later are still taught
