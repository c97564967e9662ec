"""Benchmark: what text, memory, options, the chooser and Parquet cost on top of the env.

In one process and one run, measures agent-steps/s of

- raw: random actions through the same PettingZoo adapter, nothing else;
- collect: ``llm4marl.pipeline.collect`` with the same random policy, writing Parquet;

and prints their ratio (goal >= 0.5) and the bytes on disk per agent-step; collect with text
version 2 (who is nearest to what, recomputed every step) beside it; then collect with the skills and
oracle policies (they plan with BFS every step, so they are slower).

    python benchmarks/collect.py [--env RedBlueDoors-6x6] [--steps 100000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from llm4marl.envs import make
from llm4marl.pipeline.collect import CollectConfig, collect


def raw_rate(env_id: str, agent_steps: int, seed: int = 0) -> float:
    env = make(env_id)
    rng = np.random.default_rng(seed)
    done, episode = 0, 0
    start = time.perf_counter()
    while done < agent_steps:
        env.reset(seed=episode)
        episode += 1
        while env.agents:
            live = env.agents
            draws = rng.integers(0, 7, size=len(live)).tolist()
            env.step(dict(zip(live, draws, strict=True)))
            done += len(live)
    return done / (time.perf_counter() - start)


def collect_rate(env_id: str, agent_steps: int, policy: str, out: Path, text: int = 1) -> tuple[float, float]:
    """(agent-steps/s, bytes on disk per agent-step) of a collect run of about ``agent_steps``."""
    # episodes needed: estimate from a short pilot run
    pilot = collect(CollectConfig(env=env_id, out=out / "pilot", episodes=5, policy=policy, seed=99, text=text))
    per_episode = pilot.agent_steps / 5
    episodes = max(5, int(agent_steps / per_episode))
    result = collect(CollectConfig(env=env_id, out=out / policy, episodes=episodes, policy=policy, seed=0, text=text))
    size = sum(p.stat().st_size for p in (out / policy / "observations").glob("*.parquet"))
    return result.agent_steps / result.seconds, size / result.agent_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="RedBlueDoors-6x6")
    parser.add_argument("--steps", type=int, default=100_000, help="agent-steps per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="alternating raw/collect pairs")
    args = parser.parse_args()

    make(args.env).reset(seed=0)  # compile the numba kernels before timing anything
    with tempfile.TemporaryDirectory() as tmp:
        collect(CollectConfig(env=args.env, out=Path(tmp) / "warm", episodes=2, policy="oracle"))
        raws, cols, sizes, v2s = [], [], [], []
        for r in range(args.repeats):  # alternate, so that machine noise hits both alike
            raws.append(raw_rate(args.env, args.steps, seed=r))
            rate, size = collect_rate(args.env, args.steps, "random", Path(tmp) / f"r{r}")
            cols.append(rate)
            sizes.append(size)
            v2s.append(collect_rate(args.env, args.steps, "random", Path(tmp) / f"v2-r{r}", text=2)[0])
        ratio = [c / w for c, w in zip(cols, raws, strict=True)]
        print(f"env {args.env}, {args.steps:,} agent-steps per measurement, {args.repeats} pairs")
        print(f"raw random stepping      {np.median(raws):>10,.0f} agent-steps/s")
        print(f"collect --policy random  {np.median(cols):>10,.0f} agent-steps/s")
        pairs = ", ".join(f"{x:.2f}" for x in ratio)
        print(f"ratio collect/raw        {np.median(ratio):>10.2f}   (pairs: {pairs}; goal >= 0.5)")
        print(f"bytes on disk            {np.median(sizes):>10.1f}   per agent-step")
        v2 = ", ".join(f"{x / c:.2f}" for x, c in zip(v2s, cols, strict=True))
        print(f"collect --text 2         {np.median(v2s):>10,.0f} agent-steps/s   (pairs against text 1: {v2})")
        for policy in ("skills", "oracle"):
            rate, size = collect_rate(args.env, args.steps // 4, policy, Path(tmp) / "extra")
            print(f"collect --policy {policy:<7} {rate:>10,.0f} agent-steps/s, {size:.1f} bytes/agent-step")


if __name__ == "__main__":
    main()
