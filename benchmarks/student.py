"""How much of its teacher does the student take in? Settings side by side, same seeds, same budget.

    python benchmarks/student.py --env SimpleDoorKey --steps 60000 --seeds 0 \
        --setting "view 5x1" "epochs=5 minibatches=1" --setting "view 15x4" "epochs=15 minibatches=4"

Each ``--setting NAME "k=v k=v ..."`` is a set of ``TrainConfig`` overrides (values are JSON:
``actor=\"map\"`` or ``actor=map``) of MAPPO's settings (the view actor, hidden 64, entropy bonus
0.01, no distillation pass, advantages per batch, the value clipped: the defaults before these
measurements chose others), so a setting names all it changes; ``--base`` holds overrides shared
by all (default: the scripted chooser as teacher, lambda constant, so the KL is measured against a
perfect teacher).
Runs go to ``--out`` (resumed if there), ``--jobs`` at a time, one torch thread each. Printed per
setting (median over seeds): the KL to the teacher at the start / a third in / the end, training
success over the first and last 20 % of the budget, env steps to 50 % and 90 % training success,
the training return (episode-weighted) over the whole run and its last 20 %, greedy and sampled
eval success on 50 fixed seeds, env-steps/s and wall-clock. ``--json`` writes
it all.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

MAPPO = {"actor": "view", "hidden": 64, "entropy_coef": 0.01, "distill_epochs": 0, "minibatches": 1,
         "adv_norm": "batch", "value_clip": True,
         "fused_input": False}  # as docs/results/student ran (before 2026-12-20); "fused_input=true" for today's
BASE = {**MAPPO, "teacher": "oracle", "anneal_steps": 10**9, "eval_every": 10**6, "eval_episodes": 10}


def parse_overrides(text: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in shlex.split(text):
        key, _, raw = item.partition("=")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import pyarrow.parquet as pq
    import torch

    torch.set_num_threads(1)
    from llm4marl.distill import metrics as M
    from llm4marl.distill.evaluate import evaluate_run
    from llm4marl.distill.train import METRICS, TrainConfig, train

    out = Path(job["out"])
    cfg = TrainConfig(env=job["env"], out=out, total_steps=job["steps"], seed=job["seed"], **job["overrides"])
    if not (out / METRICS).is_file() or pq.read_table(out / METRICS).num_rows * cfg.num_envs * cfg.rollout_steps \
            < cfg.total_steps:
        train(cfg, resume=(out / "checkpoint-latest.pt").is_file())
    rows = pq.read_table(out / METRICS).to_pylist()
    x = [r["env_steps"] for r in rows]
    succ = [r["success_rate"] for r in rows]
    ret = [r["mean_return"] for r in rows]
    eps = [r["episodes"] for r in rows]
    kl = [r["kl_to_teacher"] for r in rows]
    n = len(rows)
    fifth = max(1, n // 5)

    def weighted(sl: slice, values: list[float] = succ) -> float:
        w = np.array(eps[sl], float)
        s = np.nan_to_num(np.array(values[sl], float))
        return float((w * s).sum() / w.sum()) if w.sum() else math.nan

    evals = {r.mode: r.success_rate for r in evaluate_run(out, episodes=50, seed=20_000, save=False)}
    return {
        "name": job["name"], "seed": job["seed"],
        "kl_start": kl[0], "kl_third": kl[n // 3], "kl_end": float(np.nanmean(kl[-fifth:])),
        "success_early": weighted(slice(0, fifth)), "success_late": weighted(slice(n - fifth, n)),
        "return_mean": weighted(slice(0, n), ret), "return_late": weighted(slice(n - fifth, n), ret),
        "steps_to_50": M.steps_to(x, succ, 0.5, episodes=eps), "steps_to_90": M.steps_to(x, succ, 0.9, episodes=eps),
        "eval_greedy": evals["greedy"], "eval_sampled": evals["sampled"],
        "sps": float(np.median([r["sps"] for r in rows])), "seconds": float(sum(r["seconds"] for r in rows)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", required=True)
    ap.add_argument("--steps", type=int, default=60_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--setting", nargs=2, action="append", metavar=("NAME", "OVERRIDES"), required=True)
    ap.add_argument("--base", default="", help="overrides shared by every setting (on top of the perfect teacher)")
    ap.add_argument("--out", type=Path, default=Path("runs/student"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    base = {**BASE, **parse_overrides(args.base)}
    jobs = [{"name": name, "env": args.env, "steps": args.steps, "seed": seed,
             "overrides": {**base, **parse_overrides(text)},
             "out": str(args.out / args.env / f"{name.replace(' ', '_')}-s{seed}")}
            for name, text in args.setting for seed in args.seeds]
    from llm4marl.distill import metrics as M

    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(run_one, jobs))
    cols = ("kl_start", "kl_third", "kl_end", "success_early", "success_late", "return_mean", "return_late",
            "steps_to_50", "steps_to_90",
            "eval_greedy", "eval_sampled", "sps", "seconds")
    print(f"{args.env}, {args.steps:,} env steps, seeds {args.seeds}, base {base}")
    print(f"{'setting':<22}" + "".join(f"{c:>14}" for c in cols))
    summary = {}
    for name, _ in args.setting:
        mine = [r for r in results if r["name"] == name]
        med = {c: M.median_steps([r[c] for r in mine]) if c.startswith("steps_to") else
               float(np.nanmedian([r[c] for r in mine])) if any(not math.isnan(r[c]) for r in mine) else math.nan
               for c in cols}  # steps to a level: a seed that never got there counts as infinitely many
        summary[name] = {"median": med, "runs": mine}
        print(f"{name:<22}" + "".join(f"{med[c]:>14,.3f}" if med[c] < 100 else f"{med[c]:>14,.0f}" for c in cols))
    if args.json:
        args.json.write_text(json.dumps({"env": args.env, "steps": args.steps, "seeds": args.seeds, "base": base,
                                         "settings": summary}, indent=2) + "\n")


if __name__ == "__main__":
    main()
