"""Benchmark: where does a trained policy get stuck? For each eval episode it fails, each agent's last
situation, what the scripted chooser would do there, and whether the agent was looping.

    python benchmarks/stuck.py RUN [--episodes 40] [--mode greedy|sampled] [--json stuck.json]

Plays ``--episodes`` of the eval episodes (seeds 20000, 20001, ... as ``llm4marl eval``) with the run's
latest checkpoint. For every failed episode and agent it records the agent's text at the end, the
chooser's option there (the local chooser, that decides on what the agent remembers, where the env
family has one; else the full-state one) and how many distinct (cell, facing) the agent stood on over
its last 100 steps: at most ``--loop`` of them is a loop, more is wandering. It prints the endings
grouped by the chooser's verb (drop, pick, open, go, explore), whether the agent holds something, and
loop or wandering — the question being which decision the student does not make. Nothing is written to
the run.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

from llm4marl.distill.evaluate import EVAL_SEED, load_actor
from llm4marl.distill.rollout import ActorPolicy
from llm4marl.envs import make, resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.oracle import local_chooser_for
from llm4marl.pipeline.situation import SituationTracker


def endings(run: Path, episodes: int, greedy: bool, loop: int = 12, seed: int = EVAL_SEED) -> dict:
    """The failed episodes' agent endings: one dict per (episode, agent)."""
    config, inp, actor = load_actor(run)
    env_id, kwargs = config["env"], config.get("env_kwargs", {})
    try:
        local_chooser_for(resolve(env_id).family)
        oracle = "local"
    except UserError:
        oracle = "full"
    env = make(env_id, **kwargs)
    policy = ActorPolicy(actor, inp, greedy, seed)
    rows, failed = [], 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        policy.reset(env)
        tracker = SituationTracker(env, oracle=oracle)
        tracker.reset(obs)
        poses: list[list[tuple]] = [[] for _ in range(env.world.num_agents)]
        while env.agents:
            obs, *_ = env.step(policy(env, tracker, obs))
            states = env.world.agent_states
            for a, trail in enumerate(poses):
                trail.append((*(int(v) for v in states.pos[a]), int(states.dir[a]) % 4))
            if env.agents:
                tracker.update(obs)
        if env.world.success:
            continue
        failed += 1
        for a, trail in enumerate(poses):
            distinct = len(set(trail[-100:]))
            rows.append({"seed": seed + i, "agent": a, "text": tracker.texts[a], "chooser": tracker.oracle[a],
                         "holds": tracker.carrying[a] is not None, "distinct_poses_last_100": distinct,
                         "loops": distinct <= loop, "length": len(trail)})
    env.close()
    return {"run": str(run), "env": env_id, "mode": "greedy" if greedy else "sampled", "episodes": episodes,
            "failed": failed, "chooser": oracle, "endings": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a training run directory")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--mode", choices=("greedy", "sampled"), default="greedy")
    parser.add_argument("--loop", type=int, default=12, help="at most this many distinct poses in 100 steps: a loop")
    parser.add_argument("--json", type=Path, default=None, help="write every ending as JSON")
    args = parser.parse_args()
    if not (args.run / "config.json").is_file():
        raise SystemExit(f"{args.run} is not a training run (no config.json): give a directory `llm4marl train` wrote.")
    found = endings(args.run, args.episodes, args.mode == "greedy", args.loop)
    groups = Counter((e["chooser"].split()[0] if e["chooser"] else "-", "holds" if e["holds"] else "empty-handed",
                      "loop" if e["loops"] else "wanders") for e in found["endings"])
    print(f"{found['env']}, {found['mode']}: {found['failed']} of {args.episodes} episodes failed; "
          f"their {len(found['endings'])} agent endings by the {found['chooser']} chooser's verb there:")
    for (verb, holds, how), n in groups.most_common():
        print(f"  {n:>4}  chooser: {verb:<8} agent {holds:<13} {how}")
    if args.json:
        args.json.write_text(json.dumps(found, indent=2))


if __name__ == "__main__":
    main()
