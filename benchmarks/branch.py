"""Diagnosis: is a run's late collapse a property of where it stands, or bad luck?

Replays a run's config.json to iteration K (deterministic on one thread: the same numbers as the
run), keeps that state, then continues it N iterations per branch: each branch with its own
sampling seed and, optionally, changed settings (TrainConfig fields as JSON; ``lr`` is also set in
both optimisers, whose saved state would otherwise restore the old one). Prints the mean training
success of each branch's last 5 iterations, how many of its iterations fell below 0.5 success, and
its policy entropy over the last 5.

    python benchmarks/branch.py runs/x/LockedHallway-2Rooms/mappo-llm-mad-2-rounds-lh-examples-s1 \
        --at 45 --iterations 40 --seeds 1 2 3 4 --change '{}' '{"entropy_coef": 0.01}' '{"clip": 0.1}'
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from llm4marl.distill.config import TrainConfig
from llm4marl.distill.runs import CONFIG, LATEST, STATE
from llm4marl.distill.train import Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder (its config.json is replayed)")
    parser.add_argument("--at", type=int, required=True, help="iteration to branch from")
    parser.add_argument("--iterations", type=int, default=40, help="iterations per branch")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4], help="a branch per sampling seed")
    parser.add_argument("--change", nargs="+", default=["{}"], help="settings per group of branches, JSON")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = TrainConfig.from_json(json.loads((args.run / CONFIG).read_text()))
    work = Path(tempfile.mkdtemp())
    snap = work / f"at-{args.at}"
    trainer = Trainer(replace(config, out=snap))
    for _ in range(args.at):
        trainer.iteration()
    snap.mkdir(parents=True, exist_ok=True)
    trainer.save(snap / LATEST)
    trainer.save_envs(snap / STATE)
    print(f"{args.run.name}: branched at iteration {args.at} ({trainer.env_steps:,} env steps), "
          f"{args.iterations} iterations per branch")
    for change in args.change:
        settings = json.loads(change)
        finals, dips, entropy = [], [], []
        for seed in args.seeds:
            branch = Trainer(replace(config, out=work / f"b{len(finals)}", **settings))
            branch.load(snap)
            if "lr" in settings:
                for optim in (branch.optim, branch.distill_optim):
                    for group in optim.param_groups:
                        group["lr"] = settings["lr"]
            torch.manual_seed(seed)
            rows = [branch.iteration() for _ in range(args.iterations)]
            finals.append(float(np.nanmean([r["success_rate"] for r in rows[-5:]])))
            dips.append(sum(r["success_rate"] < 0.5 for r in rows))  # NaN (no episode ended) counts as no dip
            entropy.append(float(np.mean([r["entropy"] for r in rows[-5:]])))
        print(f"  {change:<28} success, last 5 iterations, per seed: "
              + ", ".join(f"{f:.2f}" for f in finals) + f"   (ends at {branch.env_steps:,} env steps)")
        print(f"  {'':<28} iterations below 0.5: {', '.join(map(str, dips))};  entropy, last 5: "
              + ", ".join(f"{e:.2f}" for e in entropy))


if __name__ == "__main__":
    main()
