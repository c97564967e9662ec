"""The whole pipeline at tiny sizes: collect -> label (the real embedded model) -> train -> eval ->
report through the CLI, and the experiments driver."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from llm4marl.cli import app

ROOT = Path(__file__).resolve().parents[1]


def test_collect_label_train_eval_report(tmp_path: Path):
    cli = CliRunner()
    data, runs = tmp_path / "data", tmp_path / "runs"

    def ok(*args: str) -> str:
        r = cli.invoke(app, list(args))
        assert r.exit_code == 0, r.output
        return r.output

    ok("collect", "--env", "RedBlueDoors-6x6", "--episodes", "2", "--policy", "oracle", "--seed", "3",
       "--out", str(data))
    ok("label", str(data), "--rounds", "2")
    for name, extra in (("llm", ["--labels", str(data), "--no-refresh"]), ("mappo", ["--teacher-coef", "0"])):
        ok("train", "--env", "RedBlueDoors-6x6", "--out", str(runs / name), "--total-steps", "4096", *extra)
        ok("eval", str(runs / name), "--episodes", "3")
    ok("eval", "--teacher", str(data), "--out", str(runs / "teacher"), "--episodes", "2")
    out = ok("report", str(runs / "llm"), str(runs / "mappo"), str(runs / "teacher"), "--out", str(tmp_path / "rep"))
    assert "MAPPO+labels" in out and "MAPPO" in out and "teacher alone" in out
    groups = json.loads((tmp_path / "rep" / "report.json").read_text())
    llm = next(g for g in groups if g["label"] == "MAPPO+labels")
    assert llm["env_steps"] == 4096 and 0 < llm["label_hit_rate"] <= 1
    assert (tmp_path / "rep" / "curves-RedBlueDoors-6x6-v1.png").stat().st_size > 10_000


def test_a_quality_table_against_the_local_chooser(tmp_path: Path):
    exp = tmp_path / "local.toml"
    exp.write_text("""
name = "local"
title = "tiny local quality table"
envs = ["RedBlueDoors-6x6"]
seeds = [0]
eval_episodes = 2
[quality]
plot = true
chooser = "local"
[collect]
episodes = 2
policy = "skills"
[label]
enabled = false
[train]
total_steps = 256
num_envs = 2
rollout_steps = 64
epochs = 1
[[method]]
label = "MAPPO"
teacher_coef = 0.0
[[method]]
label = "MAPPO+oracle-local:0.5"
teacher = "oracle-local:0.5"
[[method]]
label = "MAPPO+oracle"
teacher = "oracle"
""")
    cmd = [sys.executable, str(ROOT / "experiments" / "run.py"), str(exp), "--jobs", "1",
           "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "results" / "quality-RedBlueDoors-6x6-v1.png").stat().st_size > 10_000
    groups = {g["label"]: g for g in json.loads((tmp_path / "results" / "report.json").read_text())}
    assert groups["MAPPO+oracle-local:0.5"]["teacher_top1"] == 1.0
    assert 0.5 < groups["MAPPO+oracle-local:0.5"]["teacher_p_chooser"] < 1
    assert "teacher_top1" not in groups["MAPPO+oracle"]  # the full-state chooser's control: not on this axis


def test_experiments_driver_runs_a_table_and_resumes(tmp_path: Path):
    exp = tmp_path / "tiny.toml"
    exp.write_text("""
name = "tiny"
title = "tiny table"
envs = ["RedBlueDoors-6x6"]
seeds = [0, 1]
eval_episodes = 2
[quality]
plot = true
[collect]
episodes = 2
policy = "oracle"
[label]
enabled = false
[train]
total_steps = 256
num_envs = 2
rollout_steps = 64
epochs = 1
[[method]]
label = "MAPPO"
teacher_coef = 0.0
[[method]]
label = "MAPPO+oracle:0.5"
teacher = "oracle:0.5"
[[alone]]
label = "scripted oracle alone"
oracle = true
""")
    cmd = [sys.executable, str(ROOT / "experiments" / "run.py"), str(exp), "--jobs", "2",
           "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results")]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "| MAPPO+oracle:0.5 | 2 |" in first.stdout and "| scripted oracle alone | 1 |" in first.stdout
    results = tmp_path / "results"
    assert {p.name for p in results.iterdir()} >= {"report.md", "report.json", "timing.json",
                                                   "curves-RedBlueDoors-6x6-v1.png", "quality-RedBlueDoors-6x6-v1.png"}
    groups = {g["label"]: g for g in json.loads((results / "report.json").read_text())}
    assert groups["MAPPO+oracle:0.5"]["teacher_top1"] == 1.0
    assert 0 < groups["MAPPO+oracle:0.5"]["teacher_p_chooser"] < 1
    # a rerun trains nothing again
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "trained 0s" in second.stdout and "trained 1s" not in second.stdout
    # the same run folders asked for with other settings: refused before anything runs, each named
    exp.write_text(exp.read_text().replace("epochs = 1", "epochs = 2"))
    trained = tmp_path / "runs" / "RedBlueDoors-6x6"
    before = {p: p.stat().st_mtime_ns for p in trained.rglob("*") if p.is_file()}
    assert len(before) > 8
    third = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert third.returncode != 0 and "Traceback" not in third.stderr
    assert third.stderr.count("was trained with other settings") == 4 and "epochs: 1 there, 2 here" in third.stderr
    one = subprocess.run([*cmd, "--seeds", "1"], capture_output=True, text=True, timeout=600)  # a partial table
    assert one.returncode != 0 and one.stderr.count("was trained with other settings") == 2
    assert one.stderr.count("-s1 was trained") == 2
    bad = subprocess.run([*cmd, "--seeds", "7"], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "seed(s) 7 not in" in bad.stderr
    assert {p: p.stat().st_mtime_ns for p in trained.rglob("*") if p.is_file()} == before


def test_the_quality_axis_reads_labels_as_the_student_does(labelled: Path):
    """A method's teacher_temperature (its own, else [train]'s) sharpens the labels its agreement is
    measured on: top-1 stays, mean P is that of the sharpened distributions."""

    from llm4marl.datasets.store import Dataset
    from llm4marl.distill.teacher import sharpen
    from llm4marl.pipeline.label import teacher_distributions
    from llm4marl.pipeline.quality import step_agreement

    spec = importlib.util.spec_from_file_location("experiments_run", ROOT / "experiments" / "run.py")
    run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run)
    ds = Dataset.open(labelled)
    teacher_id = next(iter(ds.manifest["counts"]["labels_per_teacher"]))
    labels = teacher_distributions(ds, teacher_id)
    exp = {"method": [{"label": "as labelled", "teacher": "labels"},
                      {"label": "T = 0.25", "teacher": "labels", "teacher_temperature": 0.25}]}
    got = run.agreements(exp, "RedBlueDoors-6x6", labelled, teacher_id)
    got |= run.agreements({**exp, "method": [{"label": "[train]'s T", "teacher": "labels"}],
                           "train": {"teacher_temperature": 0.5}}, "RedBlueDoors-6x6", labelled, teacher_id)
    for name, t in (("as labelled", 1.0), ("T = 0.25", 0.25), ("[train]'s T", 0.5)):
        want = step_agreement({k: (o, sharpen(p, t)) for k, (o, p) in labels.items()}, ds)
        assert got[name]["teacher_p_chooser"] == want.mean_p and got[name]["teacher_top1"] == want.top1
    assert got["T = 0.25"]["teacher_top1"] == got["as labelled"]["teacher_top1"]
    assert got["T = 0.25"]["teacher_p_chooser"] != got["as labelled"]["teacher_p_chooser"]


def test_the_summary_takes_plain_at_its_best_and_says_what_is_missing(tmp_path: Path):
    spec = importlib.util.spec_from_file_location("experiments_summary", ROOT / "experiments" / "summary.py")
    summary = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summary)

    def group(label: str, per_seed: list, aulc: float) -> dict:
        reached = sorted(s for s in per_seed if s is not None)
        median = reached[len(per_seed) // 2] if len(reached) * 2 > len(per_seed) else None
        return {"env": "RedBlueDoors-6x6-v1", "label": label, "steps_to_90_per_seed": per_seed, "steps_to_90": median,
                "normalised_aulc": aulc, "env_steps": 301056.0, "eval_success_greedy": 0.9,
                "eval_success_sampled": 1.0}

    groups = [group("MAPPO", [283e3, None, None], 0.4),  # its defaults: 1 seed of 3
              group("MAPPO (15x4 epochs)", [100e3, 120e3, 80e3], 0.8),  # its best
              group("MAPPO+LLM (1 round)", [30e3, 50e3, 40e3], 0.9),
              group("MAPPO+uniform-options", [None, None, 200e3], 0.7),
              {"env": "RedBlueDoors-6x6-v1", "label": "teacher alone"}]  # evaluated alone: not a row
    (tmp_path / "marl-defaults").mkdir()
    (tmp_path / "marl-defaults" / "report.json").write_text(json.dumps(groups))
    cmd = [sys.executable, str(ROOT / "experiments" / "summary.py"), "--results", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    row = next(line for line in out.splitlines() if line.startswith("| RedBlueDoors-6x6-v1 (300k, 3)"))
    assert "100.0k (MAPPO (15x4 epochs))" in row and "40.0k = **0.40**" in row
    assert "never (1/3)" in row  # uniform: most seeds never got there, so no median and no ratio
    assert "table1-defaults: not run yet" in out
    assert (tmp_path / "summary" / "summary.png").stat().st_size > 0
    # more seeds to 90 % beats sooner on fewer seeds
    assert summary.best_plain({g["label"]: g for g in groups[:2]}, ("MAPPO", "MAPPO (15x4 epochs)"))["label"] == (
        "MAPPO (15x4 epochs)")


def test_the_summary_takes_a_row_run_on_the_new_default_where_the_table_was_run_on_an_old_one(tmp_path: Path):
    env = "LockedHallway-2Rooms-v1"

    def group(label: str, steps: float, aulc: float) -> dict:
        return {"env": env, "label": label, "steps_to_90_per_seed": [steps] * 3, "steps_to_90": steps,
                "normalised_aulc": aulc, "env_steps": 301056.0, "eval_success_greedy": 1.0,
                "eval_success_sampled": 1.0}

    (tmp_path / "marl-defaults").mkdir()
    (tmp_path / "marl-defaults" / "report.json").write_text(json.dumps(
        [group("MAPPO (15x4 epochs)", 90e3, 0.7), group("MAPPO+LLM (1 round)", 60e3, 0.81),
         group("MAPPO+LLM+MAD (2 rounds)", 50e3, 0.82)]))
    cmd = [sys.executable, str(ROOT / "experiments" / "summary.py"), "--results", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert "60.0k = **0.67**" in out and "no 'MAPPO+LLM (1 round, LockedHallway examples)' row" in out

    (tmp_path / "marl-defaults-lh2-lh-examples").mkdir()
    (tmp_path / "marl-defaults-lh2-lh-examples" / "report.json").write_text(json.dumps(
        [group("MAPPO+LLM (1 round, LockedHallway examples)", 45e3, 0.87)]))
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    row = next(line for line in out.splitlines() if line.startswith(f"| {env} (300k, 3)"))
    assert "45.0k = **0.50**" in row and "60.0k" not in row  # round 1 from the table run on the new default
    assert "50.0k = **0.56**" in row  # debate not rerun there yet: the table's own row stands, and says so
    assert f"marl-defaults-lh2-lh-examples/report.md) ({env}: LLM, round 1)" in out
    assert "no 'MAPPO+LLM+MAD (2 rounds, LockedHallway examples)' row" in out
