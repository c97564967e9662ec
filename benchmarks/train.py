"""Benchmark: trainer throughput with and without the teacher, per student setting, and a first
sample-efficiency look.

    python benchmarks/train.py speed --labels DATA            # env-steps/s: no teacher, labels, uniform, oracle
    python benchmarks/train.py students --env RedBlueDoors-6x6 # env-steps/s of each actor and setting
    python benchmarks/train.py curves --labels DATA --steps 300000 --seeds 0 1 2 --out runs/bench

``speed`` runs a few iterations of each teacher on RedBlueDoors-6x6 with 2 agents in one process,
alternating, and prints env-steps/s and the overhead against no teacher (goal: >= 2,500 env-steps/s
without it, overhead <= 15 % with warm labels, i.e. ``refresh`` off). ``curves`` trains each
teacher for ``--steps`` env steps per seed and prints success rate against env steps and the steps
to 90 % success (median over seeds; success smoothed over 5 iterations), the final success (last
10 iterations) and the mean success over training (an area-under-the-curve).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from llm4marl.distill import metrics as M
from llm4marl.distill.train import METRICS, TrainConfig, Trainer, train

#: MAPPO's student (actor and critic), the defaults before the student measurements chose others (docs/results.md,
#: "The student"); ``speed`` and ``curves`` keep them, so their figures stay comparable with earlier ones.
MAPPO = {"actor": "view", "hidden": 64, "entropy_coef": 0.01, "distill_epochs": 0, "minibatches": 1,
         "adv_norm": "batch", "value_clip": True, "fused_input": False}
TEACHERS = {"none": {"teacher": None, "teacher_coef": 0.0}, "labels": {"teacher": "labels"},
            "uniform": {"teacher": "uniform"}, "oracle": {"teacher": "oracle"}}


def speed(args: argparse.Namespace) -> None:
    tmp = Path(tempfile.mkdtemp())
    trainers = {}
    for name, kw in TEACHERS.items():
        if name == "labels" and args.labels is None:
            continue
        cfg = TrainConfig(env="RedBlueDoors-6x6", out=tmp / name, labels=args.labels if name == "labels" else None,
                          refresh=False, anneal_steps=10**9, total_steps=10**9, **MAPPO, **kw)
        trainers[name] = Trainer(cfg)
    rates: dict[str, list[float]] = {n: [] for n in trainers}
    for _ in range(args.iterations):  # alternate, so machine noise hits every teacher alike
        for name, trainer in trainers.items():
            rates[name].append(trainer.iteration()["sps"])
    base = float(np.median(rates["none"][1:]))
    print(f"RedBlueDoors-6x6, 2 agents, 16 envs x 128 steps, {args.iterations} iterations each (first dropped)")
    for name, values in rates.items():
        r = float(np.median(values[1:]))
        extra = "" if name == "none" else f"   overhead {100 * (base / r - 1):+.0f} %"
        print(f"  teacher {name:<8} {r:>7,.0f} env-steps/s{extra}")


#: Student settings (TrainConfig overrides of MAPPO's), each with the chooser as teacher and lambda held > 0;
#: "default" is TrainConfig's defaults, "default, lambda 0" the same after its anneal (no teacher queried).
STUDENTS = {
    "view 5x1": MAPPO,
    "view 15x4": {**MAPPO, "epochs": 15, "minibatches": 4},
    "gru 5x1": {**MAPPO, "actor": "gru"},
    "gru 5x1 d10 h128": {**MAPPO, "actor": "gru", "distill_epochs": 10, "hidden": 128},
    "gru 15x4 h128": {**MAPPO, "actor": "gru", "epochs": 15, "minibatches": 4, "hidden": 128},
    "gru 5x4 d10 h128": {**MAPPO, "actor": "gru", "minibatches": 4, "distill_epochs": 10, "hidden": 128},
    "map 5x1": {**MAPPO, "actor": "map"},
    "default": {},
    "default, lambda 0": {"teacher_coef": 0.0},
    "default unfused": {"fused_input": False},  # the defaults before 2026-12-20 (the input layer in two steps)
    "default unfused, lambda 0": {"fused_input": False, "teacher_coef": 0.0},
    "default gru-visits": {"actor": "gru-visits"},  # --actor auto's pick with one agent (SimpleDoorKey, LavaDoorKey)
    "default gru-visits, lambda 0": {"actor": "gru-visits", "teacher_coef": 0.0},
    "default 5x4": {"minibatches": 4},  # four minibatches (docs/results.md, "The student")
    "default 5x4, lambda 0": {"minibatches": 4, "teacher_coef": 0.0},
}


def students(args: argparse.Namespace) -> None:
    """Every student setting, iterations alternated in one process (2 torch threads): env-steps/s."""
    import torch

    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp())
    trainers = {name: Trainer(TrainConfig(env=args.env, out=tmp / str(i), teacher="oracle", anneal_steps=10**9,
                                          total_steps=10**9, **kw))
                for i, (name, kw) in enumerate(STUDENTS.items()) if name in args.settings}
    rates: dict[str, list[float]] = {n: [] for n in trainers}
    for _ in range(args.iterations):
        for name, trainer in trainers.items():
            rates[name].append(trainer.iteration()["sps"])
    base = float(np.median(rates["view 5x1"][1:])) if "view 5x1" in rates else math.nan
    print(f"{args.env}, 16 envs x 128 steps, teacher: the chooser, {args.threads} torch threads, "
          f"{args.iterations} iterations each alternated (first dropped)")
    med = {name: float(np.median(values[1:])) for name, values in rates.items()}
    width = max(map(len, med))
    for name, r in med.items():
        ratio = "" if math.isnan(base) else f"   {r / base:.2f}x view 5x1"
        print(f"  {name:<{width}} {r:>7,.0f} env-steps/s{ratio}")
    for name in ("default", "default unfused", "default gru-visits"):
        if name in med and f"{name}, lambda 0" in med:  # lambda > 0 for the first tenth of a default run
            run = 1.0 / (0.1 / med[name] + 0.9 / med[f"{name}, lambda 0"])
            print(f"  a {name} run, lambda > 0 for its first 10 %: {run:,.0f} env-steps/s on average")
    if "default" in med and "default unfused" in med:
        print(f"  fused input layer: {med['default'] / med['default unfused']:.2f}x unfused while lambda > 0"
              + (f", {med['default, lambda 0'] / med['default unfused, lambda 0']:.2f}x after"
                 if "default, lambda 0" in med and "default unfused, lambda 0" in med else ""))


def steps_to(rows: list[dict], level: float) -> float:
    return M.steps_to([r["env_steps"] for r in rows], [r["success_rate"] for r in rows], level,
                      episodes=[r["episodes"] for r in rows])


def curves(args: argparse.Namespace) -> None:
    results = {}
    for name in args.teachers:
        kw = TEACHERS[name]
        for seed in args.seeds:
            out = args.out / f"{name}-s{seed}"
            if not (out / METRICS).exists():
                cfg = TrainConfig(env="RedBlueDoors-6x6", out=out, labels=args.labels if name == "labels" else None,
                                  total_steps=args.steps, anneal_steps=args.anneal, seed=seed, refresh=args.refresh,
                                  eval_every=10**6, **MAPPO, **kw)
                train(cfg)
            rows = pq.read_table(out / METRICS).to_pylist()
            results.setdefault(name, []).append(rows)
    summary = {}
    print(f"RedBlueDoors-6x6, {args.steps:,} env steps per run, seeds {args.seeds}, anneal {args.anneal:,}")
    print(f"{'teacher':<10}{'steps to 50%':>14}{'steps to 90%':>14}{'final success':>15}{'mean success':>14}"
          "   per seed (90%)")
    for name, runs in results.items():
        s50 = [steps_to(r, 0.5) for r in runs]
        s90 = [steps_to(r, 0.9) for r in runs]
        final = [float(np.nanmean([x["success_rate"] for x in r[-10:]])) for r in runs]
        mean = [float(np.nanmean([x["success_rate"] for x in r])) for r in runs]
        med = M.median_steps
        summary[name] = {"steps_to_50": s50, "steps_to_90": s90, "final_success": final, "mean_success": mean}
        print(f"{name:<10}{med(s50):>14,.0f}{med(s90):>14,.0f}{np.mean(final):>15.2f}{np.mean(mean):>14.2f}   "
              + ", ".join("never" if math.isnan(x) else f"{x:,.0f}" for x in s90))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--labels", type=Path, default=None)
    s.add_argument("--iterations", type=int, default=4)
    st = sub.add_parser("students")
    st.add_argument("--env", default="RedBlueDoors-6x6")
    st.add_argument("--iterations", type=int, default=4)
    st.add_argument("--threads", type=int, default=2)
    st.add_argument("--settings", nargs="+", default=list(STUDENTS))
    c = sub.add_parser("curves")
    c.add_argument("--labels", type=Path, default=None)
    c.add_argument("--steps", type=int, default=300_000)
    c.add_argument("--anneal", type=int, default=150_000)
    c.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    c.add_argument("--teachers", nargs="+", default=["none", "labels", "uniform", "oracle"])
    c.add_argument("--refresh", action="store_true", help="label new situations during training (slower)")
    c.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = parser.parse_args()
    {"speed": speed, "students": students, "curves": curves}[args.what](args)


if __name__ == "__main__":
    main()
