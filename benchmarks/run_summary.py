"""Per-run figures of training run folders, one line each: steps to 90 % training success, the
iterations after ``--after`` env steps whose training success is below 0.5 ("dips": a run that
collapses and perhaps recovers), the final training success (episode-weighted, last 10 iterations) and
the training success at the end (the last 3 iterations counted once each: ``llm4marl report``'s column),
and the greedy / sampled eval success (when ``llm4marl eval RUN`` has written RUN/eval.json).

    python benchmarks/run_summary.py runs/lh2-*/ [--after 100000]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from llm4marl.datasets.files import read_parquet
from llm4marl.distill.metrics import smooth, steps_to
from llm4marl.distill.report import end_success
from llm4marl.distill.runs import EVAL_FILE, METRICS


def summary(run: Path, after: float) -> dict[str, float]:
    t = read_parquet(run / METRICS).to_pydict()  # whole, while a trainer rewrites it
    x = np.asarray(t["env_steps"], dtype=np.float64)
    s = np.asarray(t["success_rate"], dtype=np.float64)
    e = np.asarray(t["episodes"], dtype=np.float64)
    out = {"env_steps": float(x[-1]), "steps_to_90": steps_to(x, s, 0.9, episodes=e),
           "dips": float(np.sum((x > after) & (s < 0.5))), "final": float(smooth(s, 10, e, 20)[-1]),
           "end": end_success(s.tolist(), e.tolist()),
           "greedy": math.nan, "sampled": math.nan}
    if (run / EVAL_FILE).exists():
        for r in json.loads((run / EVAL_FILE).read_text())["results"]:
            out[r["mode"]] = r["success_rate"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--after", type=float, default=100_000, help="count dips after this many env steps")
    args = parser.parse_args()
    width = max(len(r.name) for r in args.runs)
    for run in sorted(args.runs):
        if not (run / METRICS).exists():
            continue
        f = summary(run, args.after)
        print(f"{run.name:<{width}}  steps {f['env_steps']:>9,.0f}  90% at {f['steps_to_90']:>9,.0f}  "
              f"dips {f['dips']:>3.0f}  final {f['final']:.2f}  end {f['end']:.2f}  "
              f"greedy {f['greedy']:.2f}  sampled {f['sampled']:.2f}")


if __name__ == "__main__":
    main()
