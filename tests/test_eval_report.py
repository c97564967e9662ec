"""`eval` on tiny trained runs, the teacher alone and the chooser; `report` from two tiny runs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from llm4marl.cli import app
from llm4marl.distill.evaluate import EVAL_FILE, evaluate_oracle, evaluate_run, evaluate_teacher
from llm4marl.distill.report import Run, cell, group_figures, load_run, markdown, max_return, report, run_figures
from llm4marl.distill.train import TrainConfig, train
from llm4marl.errors import UserError

TINY = {"num_envs": 2, "rollout_steps": 32, "epochs": 1, "eval_every": 1, "eval_episodes": 2,
        # MAPPO's student: with these seeds its runs finish episodes within 3 iterations (the report needs some)
        "actor": "view", "hidden": 64, "entropy_coef": 0.01, "distill_epochs": 0}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two seeds of plain MAPPO and one of the oracle teacher, 3 iterations each."""
    root = tmp_path_factory.mktemp("runs")
    out = []
    for name, kw in (("mappo-s0", {"seed": 0}), ("mappo-s1", {"seed": 1}),
                     ("oracle-s0", {"seed": 0, "teacher": "oracle", "label": "MAPPO+oracle"})):
        train(TrainConfig(env="RedBlueDoors-6x6", out=root / name, total_steps=3 * 64, **TINY, **kw))
        out.append(root / name)
    return out


def test_eval_a_trained_run(runs):
    results = evaluate_run(runs[0], episodes=4, seed=5)
    assert [r.mode for r in results] == ["greedy", "sampled"]
    for r in results:
        assert r.episodes == 4 and 0 <= r.successes <= 4 and r.success_rate == r.successes / 4
        lo, hi = r.success_ci95
        assert 0 <= lo <= r.success_rate <= hi <= 1
        assert 0 < r.episode_length <= 720
        assert len(r.failed_seeds) == 4 - r.successes and set(r.failed_seeds) <= {5, 6, 7, 8}
    saved = json.loads((runs[0] / EVAL_FILE).read_text())
    assert [r["mode"] for r in saved["results"]] == ["greedy", "sampled"]
    assert [r["failed_seeds"] for r in saved["results"]] == [list(r.failed_seeds) for r in results]
    # the same seeds give the same numbers
    assert evaluate_run(runs[0], episodes=4, seed=5, save=False) == results


def test_a_failed_greedy_episode_fails_again_played_alone(runs):
    """The seeds eval records are the episodes to look at: greedy, each one replays as it went."""
    (greedy,) = evaluate_run(runs[0], episodes=6, seed=0, modes=("greedy",), save=False)
    assert greedy.failed_seeds, "a 3-iteration student should fail some of 6 episodes"
    for s in greedy.failed_seeds[:2]:
        (alone,) = evaluate_run(runs[0], episodes=1, seed=s, modes=("greedy",), save=False)
        assert alone.successes == 0 and alone.failed_seeds == (s,)
    won = sorted({0, 1, 2, 3, 4, 5} - set(greedy.failed_seeds))
    if won:
        (alone,) = evaluate_run(runs[0], episodes=1, seed=won[0], modes=("greedy",), save=False)
        assert alone.successes == 1 and alone.failed_seeds == ()


def test_the_scripted_chooser_alone_always_succeeds():
    (r,) = evaluate_oracle("RedBlueDoors-6x6", episodes=5)
    assert r.success_rate == 1.0 and r.mean_return > 0.9 and r.label == "scripted oracle"


def test_teacher_alone_with_real_labels_and_the_controls(labelled):
    greedy, sampled = evaluate_teacher("RedBlueDoors-6x6", labelled, "labels", episodes=2)
    assert greedy.label == "teacher alone" and 0 <= greedy.extra["unlabelled_steps"] <= 1
    assert sampled.mode == "sampled" and sampled.episodes == 2
    (oracle,) = evaluate_teacher("RedBlueDoors-6x6", None, "oracle", episodes=3, modes=("greedy",))
    assert oracle.success_rate == 1.0  # the chooser's option with P = 1, run greedily, is the chooser
    with pytest.raises(UserError, match="needs the labelled dataset"):
        evaluate_teacher("RedBlueDoors-6x6", None, "labels", episodes=1)
    assert greedy.extra["avoid_failures"] == 0 and greedy.extra["teacher_temperature"] == 1.0  # as labelled
    (filtered,) = evaluate_teacher("RedBlueDoors-6x6", labelled, "labels", episodes=1, modes=("greedy",),
                                   avoid_failures=True, temperature=None)
    # the chooser's episodes fail nowhere: nothing taken out, so train's default temperature there is 1
    assert filtered.extra["avoid_failures"] == 1 and filtered.extra["teacher_temperature"] == 1.0
    with pytest.raises(UserError, match="--teacher DATA"):
        evaluate_teacher("RedBlueDoors-6x6", None, "uniform", episodes=1, avoid_failures=True)


def test_report_renders_a_table_and_a_png(runs, tmp_path: Path):
    evaluate_run(runs[2], episodes=2)
    rep = report(runs, tmp_path / "rep", "tiny")
    labels = {g["label"]: g for g in rep.groups}
    assert set(labels) == {"MAPPO", "MAPPO+oracle"}
    assert labels["MAPPO"]["seeds"] == 2 and labels["MAPPO+oracle"]["seeds"] == 1
    g = labels["MAPPO"]
    assert 0 <= g["normalised_aulc"] <= 1 and math.isfinite(g["aulc"])
    assert g["env_steps"] == 3 * 64
    assert "eval_success_greedy" in labels["MAPPO+oracle"]
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| MAPPO |" in md and "| MAPPO+oracle |" in md and "normalised AULC" in md
    assert json.loads((tmp_path / "rep" / "report.json").read_text())[0]["env"] == "RedBlueDoors-6x6-v1"
    (png,) = rep.pngs
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_report_reads_eval_only_directories(tmp_path: Path):
    from llm4marl.distill.evaluate import save_results

    save_results(tmp_path / "oracle" / EVAL_FILE, evaluate_oracle("RedBlueDoors-6x6", episodes=2), {})
    run = load_run(tmp_path / "oracle")
    assert run.label == "scripted oracle" and run.metrics == []
    rep = report([tmp_path / "oracle"], tmp_path / "rep")
    assert rep.groups[0]["eval_success_greedy"] == 1.0 and rep.pngs == []
    with pytest.raises(UserError, match="neither a training run"):
        report([tmp_path], tmp_path / "rep2")


def test_a_collapse_in_the_last_iterations_shows_at_the_end(tmp_path: Path):
    # RedBlueDoors' chooser-taught seed 1 of 2026-12-20 as it ended: ~170 episodes an iteration at ~1.0,
    # then 2, 3, 0, 1 episodes. By episodes the last 10 iterations read 0.99; counted once each, the
    # last 3 read 0.
    episodes = [170, 169, 171, 172, 162, 165, 170, 2, 3, 0, 1]
    success = [1.0, 1.0, 1.0, 0.988, 1.0, 0.994, 0.953, 1.0, 0.0, math.nan, 0.0]
    rows = [{"env_steps": 2048.0 * (i + 1), "mean_return": s if n else math.nan, "success_rate": s,
             "episodes": float(n), "sps": 1000.0, "teacher_coef": 0.0, "label_hit_rate": math.nan}
            for i, (s, n) in enumerate(zip(success, episodes, strict=True))]
    collapsed = Run(tmp_path / "a", "RedBlueDoors-6x6-v1", "MAPPO+oracle", {}, rows)
    healthy = Run(tmp_path / "b", "RedBlueDoors-6x6-v1", "MAPPO+oracle", {},
                  [dict(r, success_rate=1.0, episodes=170.0) for r in rows])
    f = run_figures(collapsed)
    assert f["final_success"] > 0.98 and f["end_success"] == 0.0
    assert run_figures(healthy)["end_success"] == 1.0
    g = group_figures([collapsed, healthy])
    assert g["end_success"] == 0.5 and cell(g, "end_success") == "0.50 [0.00, 1.00]"
    assert "training success at the end" in markdown([g])


def test_max_return():
    assert max_return("RedBlueDoors-6x6") == 1.0
    assert max_return("LockedHallway-4Rooms") == 4.0
    assert max_return("SimpleDoorKey") == 1.0


def test_cli_eval_and_report(runs, tmp_path: Path):
    cli = CliRunner()
    r = cli.invoke(app, ["eval", str(runs[1]), "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert "greedy" in r.output and "95 % interval" in r.output
    saved = json.loads((runs[1] / EVAL_FILE).read_text())
    failed = [r["failed_seeds"] for r in saved["results"]]
    assert ("failed on the episodes of seed" in r.output) == any(failed)  # the seeds to look at, printed
    r = cli.invoke(app, ["eval", str(runs[1]), "--episodes", "1", "--seed", "3", "--out", str(tmp_path / "one")])
    assert r.exit_code == 0, r.output
    assert json.loads((runs[1] / EVAL_FILE).read_text()) == saved  # --out: the run's own eval.json stays
    one = json.loads((tmp_path / "one" / EVAL_FILE).read_text())
    assert [x["episodes"] for x in one["results"]] == [1, 1] and one["run"] == str(runs[1])
    r = cli.invoke(app, ["eval", "--env", "RedBlueDoors-6x6", "--oracle", "--episodes", "2", "--out",
                         str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "o" / EVAL_FILE).is_file()
    r = cli.invoke(app, ["report", *map(str, runs[:2]), str(tmp_path / "o"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert "scripted oracle" in r.output and (tmp_path / "rep" / "report.md").is_file()
    # bad input: a clear one-line error, exit 2
    r = cli.invoke(app, ["eval", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "not a training run" in r.output
    r = cli.invoke(app, ["eval", "--oracle", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--oracle needs --env" in r.output
    r = cli.invoke(app, ["eval", str(runs[0]), "--episodes", "0"])
    assert r.exit_code == 2 and "at least 1" in r.output
