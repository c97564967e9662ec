"""Benchmark, offline: do prompt templates agree with the chooser more as an ensemble than alone?

Reads the round-1 distributions that ``benchmarks/teacher_quality.py --out`` keeps per (context,
agent) pair and combines every two or more styles measured on the same pairs: the mean of their
probabilities and their geometric mean (the mean log-probability, renormalised). No model is asked
again; the chooser's options are found by collecting the same exploratory data again (``--seed``,
``--episodes``: those of the runs read), which is checked by scoring each style alone against the
figure its file holds.

    python benchmarks/teacher_ensemble.py docs/results/teacher-quality/templates-seed3000.json \
        docs/results/teacher-quality/channel-seed3000.json --seed 3000

An ensemble of k templates costs k labellings: the table prints that beside its agreement.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import tempfile
from pathlib import Path

from llm4marl.datasets.store import Dataset
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.quality import Key, agreement, oracle_targets

ENVS = ("RedBlueDoors-6x6", "LockedHallway-2Rooms", "BlockedUnlockPickup", "SimpleDoorKey", "LavaDoorKey")
MULTI = ("RedBlueDoors-6x6", "LockedHallway-2Rooms")  # the multi-agent bar

Dist = dict[Key, tuple[tuple[str, ...], list[float]]]


def combine(dists: list[Dist], how: str) -> Dist:
    """The pairs every one of ``dists`` has, their distributions averaged (``mean``) or their
    log-probabilities averaged and renormalised (``geo``)."""
    keys = set.intersection(*(set(d) for d in dists))
    out = {}
    for key in sorted(keys):
        options = dists[0][key][0]
        if any(d[key][0] != options for d in dists):
            raise SystemExit(f"{key}: the files list other options for the same pair: not the same data")
        columns = list(zip(*(d[key][1] for d in dists), strict=True))
        if how == "mean":
            probs = [sum(c) / len(c) for c in columns]
        else:
            logs = [sum(math.log(max(p, 1e-12)) for p in c) / len(c) for c in columns]
            top = max(logs)
            probs = [math.exp(v - top) for v in logs]
        total = sum(probs)
        out[key] = (options, [p / total for p in probs])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=Path, help="teacher_quality.py --out JSONs of the same pairs")
    parser.add_argument("--seed", type=int, required=True, help="the collect seed of the runs read")
    parser.add_argument("--episodes", type=int, default=30, help="teacher_quality.py's --episodes of those runs")
    parser.add_argument("--largest", type=int, default=4, help="the most styles in one ensemble")
    args = parser.parse_args()

    styles: dict[str, Dist] = {}
    stored: dict[str, float] = {}
    for path in args.files:
        if not path.is_file():
            raise SystemExit(f"{path}: no such file (a benchmarks/teacher_quality.py --out JSON)")
        for label, row in json.loads(path.read_text())["styles"].items():
            if "pairs (round 1)" not in row:
                print(f"{path.name}: {label!r} kept no distributions (measured before they were kept): left out")
                continue
            styles[label] = {(c, a): (tuple(o), list(p)) for c, a, o, p in row["pairs (round 1)"]}
            stored[label] = row["round 1"]["top1"]
    if len(styles) < 2:
        raise SystemExit("fewer than two styles with distributions: nothing to combine")

    targets, env_of = {}, {}
    tmp = Path(tempfile.mkdtemp())
    for env in ENVS:
        collect(CollectConfig(env=env, out=tmp / env, episodes=args.episodes, policy="skills", seed=args.seed))
        found = oracle_targets(Dataset.open(tmp / env))
        targets.update(found)
        env_of.update(dict.fromkeys(found, env))

    def row(name: str, k: int, dist: Dist) -> str:
        if not set(dist) <= set(targets):
            raise SystemExit(f"{name}: pairs not in the data of --seed {args.seed} --episodes {args.episodes}")
        whole = agreement(dist, targets)
        multi = agreement(dist, targets, [key for key in dist if env_of[key] in MULTI])
        return f"| {name} | {k} | {whole.top1:.3f} | {whole.mean_p:.3f} | {multi.top1:.3f} | {multi.mean_p:.3f} |"

    print("| teacher | labellings | top-1 | mean P | top-1, RedBlueDoors + LockedHallway-2Rooms | mean P, same |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, dist in styles.items():
        print(row(name, 1, dist))
        if abs(agreement(dist, targets).top1 - stored[name]) > 1e-9:
            raise SystemExit(f"{name}: top-1 {agreement(dist, targets).top1:.3f} here against {stored[name]:.3f} "
                             f"in its file: --seed / --episodes are not those of the run")
    names = list(styles)
    for k in range(2, min(args.largest, len(names)) + 1):
        for combo in itertools.combinations(names, k):
            for how in ("mean", "geo"):
                print(row(f"{how} of " + " + ".join(combo), k, combine([styles[n] for n in combo], how)))


if __name__ == "__main__":
    sys.exit(main())
