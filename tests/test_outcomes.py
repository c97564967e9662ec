"""Which options the exploratory episodes show to fail (pipeline.outcomes) and the teacher without
them (train --avoid-failures)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import duckdb
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from llm4marl.cli import app
from llm4marl.datasets.store import Dataset
from llm4marl.distill.config import check
from llm4marl.distill.teacher import AUTO_TEMPERATURE, TeacherPolicy, avoid, load_labels, sharpen, teach_only
from llm4marl.distill.train import TrainConfig, Trainer, train, with_teacher_settings
from llm4marl.envs import make
from llm4marl.errors import UserError
from llm4marl.pipeline.label import distinct_contexts
from llm4marl.pipeline.outcomes import failing_options
from llm4marl.pipeline.situation import SituationTracker


def _texts(ds: Dataset) -> dict[tuple[str, int], str]:
    return dict(((c, a), t) for c, a, t in duckdb.sql(
        f"select context_id, agent, any_value(text) from read_parquet({ds.sql_glob('observations')}) "
        "group by all").fetchall())


def test_on_redbluedoors_only_opening_the_blue_door_too_early_fails(small_dataset: Path):
    """The one way to fail RedBlueDoors is to open the blue door before the red one: it is the only
    option found, only where the agent has not seen the red door open, and the agent standing by
    when the other opened it is not blamed (its options would be found too)."""
    ds = Dataset.open(small_dataset)
    failed = duckdb.sql(f"""select count(distinct episode) from read_parquet({ds.sql_glob('observations')})
                            where terminated and reward <= 0""").fetchall()[0][0]
    assert failed >= 2  # the fixture's skills episodes fail often enough to learn from
    found = failing_options(ds)
    texts = _texts(ds)
    assert found and {o for v in found.values() for o in v} == {"open blue door"}
    assert all("open red door" not in texts[key] for key in found)
    assert failing_options(ds, min_share=1.0).keys() <= found.keys()  # stricter: a subset


def test_avoid_takes_options_out_and_keeps_a_distribution_with_nothing_else():
    assert avoid(("a", "b", "c"), [0.5, 0.3, 0.2], frozenset({"a"})) == pytest.approx([0.0, 0.6, 0.4])
    assert avoid(("a", "b"), [1.0, 0.0], frozenset({"a"})) == [1.0, 0.0]
    assert avoid(("a", "b"), [0.5, 0.5], frozenset()) == [0.5, 0.5]


def test_teachers_leave_out_the_vetoed_options():
    env = make("RedBlueDoors-6x6")
    tracker = SituationTracker(env, oracle="full")
    tracker.reset(env.reset(seed=0)[0])
    key = (tracker.context_id, 0)
    options = tracker.options[0]
    veto = {key: frozenset({options[-1]})}
    for kind in ("uniform", "oracle:0.5"):
        _, plain = TeacherPolicy(kind).option_probs(tracker, 0)
        _, kept = TeacherPolicy(kind, vetoes=veto).option_probs(tracker, 0)
        assert plain[-1] > 0 and kept[-1] == 0 and sum(kept) == pytest.approx(1.0)
    table = {key: (options, [1.0 / len(options)] * len(options))}
    _, kept = TeacherPolicy("labels", table, vetoes=veto, temperature=0.5).option_probs(tracker, 0)
    assert kept[-1] == 0 and kept[0] == pytest.approx(1.0 / (len(options) - 1))
    dist = TeacherPolicy("uniform", vetoes=veto).distribution(tracker, 0)
    assert dist is not None and dist.sum() == pytest.approx(1.0)


def test_sharpen_where_keeps_the_temperature_to_the_envs_or_situations_where_something_failed():
    env = make("RedBlueDoors-6x6")
    tracker = SituationTracker(env, oracle="full")
    tracker.reset(env.reset(seed=0)[0])
    here, elsewhere = (tracker.context_id, 0), ("another situation", 0)
    options = tracker.options[0]
    probs = [0.4] + [0.6 / (len(options) - 1)] * (len(options) - 1)
    table = {here: (options, probs)}
    sharp = sharpen(probs, 0.25)
    vetoed_sharp = sharpen(avoid(options, probs, frozenset({options[-1]})), 0.25)

    def taught(where: str, vetoes: dict) -> list[float]:
        return list(TeacherPolicy("labels", table, temperature=0.25, vetoes=vetoes,
                                  sharpen_where=where).option_probs(tracker, 0)[1])

    veto_here, veto_elsewhere = {here: frozenset({options[-1]})}, {elsewhere: frozenset({options[-1]})}
    assert taught("everywhere", {}) == pytest.approx(sharp)
    assert taught("failing-envs", {}) == pytest.approx(probs)           # nothing failed in this env: as labelled
    assert taught("failing-envs", veto_elsewhere) == pytest.approx(sharp)
    assert taught("failing-situations", veto_elsewhere) == pytest.approx(probs)
    assert taught("failing-situations", veto_here) == pytest.approx(vetoed_sharp)
    with pytest.raises(UserError, match="--sharpen-where"):
        TeacherPolicy("uniform", sharpen_where="somewhere")
    with pytest.raises(UserError, match="add --avoid-failures"):
        check(TrainConfig(env="RedBlueDoors-6x6", out=Path("x"), teacher="uniform", sharpen_where="failing-envs"))


def test_train_avoids_failures_with_a_control_teacher_and_refuses_without_data(small_dataset: Path, tmp_path: Path):
    cfg = TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "u", teacher="uniform", labels=small_dataset,
                      avoid_failures=True, total_steps=256, num_envs=2, rollout_steps=64, epochs=1)
    trainer = Trainer(cfg)
    assert trainer.teacher is not None and trainer.teacher.vetoes == failing_options(Dataset.open(small_dataset))
    assert trainer.iteration()["env_steps"] == 128
    r = CliRunner().invoke(app, ["train", "--env", "RedBlueDoors-6x6", "--teacher", "uniform", "--avoid-failures",
                                 "--out", str(tmp_path / "x"), "--total-steps", "256"])
    assert r.exit_code != 0 and "--avoid-failures" in r.output and "--labels DATA" in r.output
    assert not (tmp_path / "x").exists()


def test_by_default_the_llm_is_filtered_and_sharpened_only_where_the_data_shows_failures(
        small_dataset: Path, labelled: Path, tmp_path: Path):
    """Defaults: --avoid-failures on for the LLM's labels, off for the controls; the temperature 0.25 in an
    env whose exploratory episodes show options that fail (small_dataset: skills episodes, some open the blue
    door first), 1 where none do (labelled: the chooser's episodes), and as given when given."""
    def resolved(**kw: object) -> TrainConfig:
        return with_teacher_settings(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "r", **kw))[0]

    failing = resolved(labels=small_dataset)
    assert failing.avoid_failures and failing.teacher_temperature == AUTO_TEMPERATURE == 0.25
    clean = resolved(labels=labelled)
    assert clean.avoid_failures and clean.teacher_temperature == 1.0
    control = resolved(labels=small_dataset, teacher="uniform")
    assert not control.avoid_failures and control.teacher_temperature == 1.0
    assert not resolved(labels=small_dataset, teacher_coef=0.0).avoid_failures  # plain MAPPO
    assert resolved(labels=small_dataset, teacher_temperature=0.5).teacher_temperature == 0.5
    assert not resolved(labels=small_dataset, avoid_failures=False).avoid_failures
    assert resolved(labels=small_dataset, avoid_failures=False).teacher_temperature == 1.0
    trainer = Trainer(TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "t", labels=labelled, total_steps=256,
                                  num_envs=2, rollout_steps=64, epochs=1, refresh=False))
    assert trainer.config.avoid_failures and trainer.config.teacher_temperature == 1.0  # what config.json records
    assert trainer.teacher is not None and trainer.teacher.temperature == 1.0 and trainer.teacher.vetoes == {}
    row = trainer.iteration()  # each Trainer seeds torch's global generator: one after the other
    raw = Trainer(replace(trainer.config, out=tmp_path / "raw", avoid_failures=False)).iteration()
    assert row.keys() == raw.keys() and row["label_hit_rate"] > 0  # where nothing fails, the default is the
    differ = [k for k in row if k not in ("sps", "seconds")
              and not (row[k] == raw[k] or (row[k] != row[k] and raw[k] != raw[k]))]
    assert differ == [], {k: (row[k], raw[k]) for k in differ}  # labels as they are
    old = TrainConfig.from_json({"env": "RedBlueDoors-6x6", "out": "x", "labels": str(labelled)})
    assert not old.avoid_failures and old.teacher_temperature == 1.0  # a run of before 2026-12-21 loads as it ran


def test_teach_only_keeps_a_control_to_the_situations_the_labels_cover_or_the_most_visited(
        labelled: Path, tmp_path: Path):
    """--teach-only labelled: the chooser teaches exactly where the LLM has a label (its coverage, its own
    choices), so a run's label hit rate is the LLM's; visited:N keeps it to the dataset's N most visited
    situations (all of them labelled here: the same as labelled when N covers them, less when not)."""
    env = make("RedBlueDoors-6x6")
    tracker = SituationTracker(env, oracle="local")
    tracker.reset(env.reset(seed=0)[0])
    here = frozenset({(tracker.context_id, 0)})
    only = TeacherPolicy("oracle-local", where=here)
    assert only.distribution(tracker, 0) is not None and only.option_probs(tracker, 0) is not None
    assert only.distribution(tracker, 1) is None and only.option_probs(tracker, 1) is None
    assert TeacherPolicy("oracle-local").distribution(tracker, 1) is not None
    assert TeacherPolicy("oracle-local", where=frozenset()).distribution(tracker, 0) is None  # no cache across
    n = len(distinct_contexts(Dataset.open(labelled)))
    assert teach_only(labelled, f"visited:{n}", None) == teach_only(labelled, "labelled", load_labels(
        labelled, "RedBlueDoors-6x6-v1", {}))  # the fixture's labels cover every situation
    assert len(teach_only(labelled, "visited:1", None)) == 2  # one situation, both agents

    def run(name: str, **kw: object) -> dict:
        cfg = TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / name, labels=labelled, total_steps=256,
                          num_envs=2, rollout_steps=64, epochs=1, refresh=False, **kw)
        return Trainer(cfg).iteration()

    llm = run("llm")
    chooser = run("chooser", teacher="oracle-local")
    covered = run("covered", teacher="oracle-local", teach_only="labelled")
    top = run("top", teacher="oracle-local", teach_only="visited:1")
    assert chooser["label_hit_rate"] == 1.0
    assert 0 < covered["label_hit_rate"] < 1.0
    assert covered["label_hit_rate"] == llm["label_hit_rate"]  # one seed: the same first batch of situations
    assert top["label_hit_rate"] < covered["label_hit_rate"]
    for bad, why in ((dict(teacher="oracle-local", teach_only="labelled"), "--teach-only keeps"),
                     (dict(labels=labelled, teach_only="labelled"), "--teach-only keeps"),
                     (dict(labels=labelled, teacher="uniform", teach_only="visited:0"), "unknown --teach-only"),
                     (dict(labels=labelled, teacher="uniform", teach_only="most"), "unknown --teach-only"),
                     (dict(labels=labelled, refresh_contexts=-1), "--refresh-contexts must be >= 0")):
        with pytest.raises(UserError, match=why):
            check(TrainConfig(env="RedBlueDoors-6x6", out=Path("x"), **bad))
    legacy = TrainConfig(env="RedBlueDoors-6x6", out=tmp_path / "l", labels=labelled, teacher="oracle-local",
                         teach_only="labelled").to_json()
    del legacy["teach_only"]
    assert TrainConfig.from_json({**legacy, "only_labelled": True}).teach_only == "labelled"


def test_a_refresh_grows_a_kept_controls_reach_as_it_would_label(labelled: Path, tmp_path: Path):
    """--teach-only with --refresh: between iterations the situations a refresh would label (the most missed,
    refresh_contexts of them) join the control's, every agent of each; the first batch is the kept one's, later
    ones are taught more often; and the reach is checkpointed, so a resumed run equals an uninterrupted one."""
    base = dict(env="RedBlueDoors-6x6", labels=labelled, teacher="oracle-local", teach_only="visited:1", num_envs=2,
                rollout_steps=64, epochs=1, eval_every=10, eval_episodes=1, refresh_contexts=3, anneal_steps=10_000)
    kept = train(TrainConfig(out=tmp_path / "kept", total_steps=3 * 128, refresh=False, **base)).metrics
    grown = train(TrainConfig(out=tmp_path / "grown", total_steps=3 * 128, refresh=True, **base)).metrics
    assert [r["new_labels"] for r in kept] == [0, 0, 0]
    reached = [r["new_labels"] for r in grown]  # situations reached (nothing is written to the store): at most 3,
    assert reached[0] == 3 and all(0 < n <= 3 for n in reached)  # fewer when fewer were missed
    assert grown[0]["label_hit_rate"] == kept[0]["label_hit_rate"]
    assert grown[1]["label_hit_rate"] > kept[1]["label_hit_rate"]
    assert grown[2]["label_hit_rate"] > kept[2]["label_hit_rate"]
    train(TrainConfig(out=tmp_path / "half", total_steps=2 * 128, refresh=True, **base))
    train(TrainConfig(env="-", out=tmp_path / "half", total_steps=3 * 128), resume=True)
    same = ("label_hit_rate", "kl_to_teacher", "policy_loss", "new_labels", "entropy")
    assert [[pq.read_table(tmp_path / run / "metrics.parquet")[k].to_pylist() for k in same]
            for run in ("half", "grown")] == [[[float(r[k]) for r in grown] for k in same]] * 2
