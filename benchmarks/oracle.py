"""Benchmark: the scripted chooser + skills on every env id (the ceiling any teacher can reach).

    python benchmarks/oracle.py [--seeds 100] [--chooser local]

Prints success rate, mean episode length and return per env id and agent count: of the full-state
chooser (``--chooser full``, the default) or of the local one (``local``: each agent decides on its
own memory; ``--teacher oracle-local``), skipping the env families that have none.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from llm4marl.envs import env_ids, resolve
from llm4marl.pipeline.oracle import LOCAL_FAMILIES
from llm4marl.pipeline.rollout import oracle_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--agents", type=int, nargs="*", default=None,
                        help="agent counts to try (default: each env's own)")
    parser.add_argument("--chooser", choices=("full", "local"), default="full")
    args = parser.parse_args()
    print(f"{'env':<26}{'agents':>7}{'success':>9}{'mean len':>10}{'return':>8}{'s':>7}")
    for env_id in env_ids():
        if args.chooser == "local" and resolve(env_id).family not in LOCAL_FAMILIES:
            continue
        for agents in args.agents or [resolve(env_id).defaults.get("agents", 1)]:
            start = time.perf_counter()
            runs = [oracle_episode(env_id, seed, args.chooser, agents=agents) for seed in range(args.seeds)]
            print(f"{env_id:<26}{agents:>7}{np.mean([r.success for r in runs]):>9.2f}"
                  f"{np.mean([r.steps for r in runs]):>10.1f}{np.mean([r.reward for r in runs]):>8.3f}"
                  f"{time.perf_counter() - start:>7.1f}")


if __name__ == "__main__":
    main()
