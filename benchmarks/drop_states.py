"""Benchmark: what a trained student does where the local chooser would drop what it holds (on
LockedHallway: an agent holding the key of a door it knows is open), playing its eval episodes.

    python benchmarks/drop_states.py RUN [--episodes 10] [--mode greedy|sampled]

For every agent-step of ``--episodes`` eval episodes (seeds 20000, 20001, ... as ``llm4marl eval``) at
which the local chooser's option is a ``drop``, the primitive action that option's skill takes there
(drop when facing a free cell, else a turn or a step towards one) and the student's probability of it.
Prints how many such agent-steps there were, the mean and median of that probability and how often the
student's most likely action is the skill's. Nothing is written to the run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from llm4marl.distill.evaluate import EVAL_SEED, load_actor
from llm4marl.envs import make
from llm4marl.pipeline.situation import SituationTracker


def drop_states(run: Path, episodes: int, greedy: bool, seed: int = EVAL_SEED) -> dict:
    config, inp, actor = load_actor(run)
    env = make(config["env"], **config.get("env_kwargs", {}))
    generator = torch.Generator().manual_seed(seed)
    recurrent = getattr(actor, "recurrent", False)
    probs_of_skill, agree = [], 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        hidden = actor.initial(env.world.num_agents) if recurrent else None
        tracker = SituationTracker(env, oracle="local")
        tracker.reset(obs)
        while env.agents:
            x = torch.from_numpy(inp.encode([inp.raw(env, obs, tracker)]))
            with torch.no_grad():
                logits, hidden = actor.step(x, hidden) if recurrent else (actor(x), None)
            probs = torch.softmax(logits, -1)
            acts = {}
            for name in env.agents:
                a = env.agent_index[name]
                p = probs[a]
                acts[name] = int(p.argmax()) if greedy else int(torch.multinomial(p, 1, generator=generator))
                if tracker.oracle[a].startswith("drop"):
                    want = tracker.skill_action(a, tracker.oracle[a])
                    probs_of_skill.append(float(p[want]))
                    agree += int(p.argmax()) == want
            obs, *_ = env.step(acts)
            if env.agents:
                tracker.update(obs)
    p = np.asarray(probs_of_skill)
    n = len(p)
    return {"agent_steps": n, "mean_p": float(p.mean()) if n else float("nan"),
            "median_p": float(np.median(p)) if n else float("nan"), "argmax_is_skill": agree / n if n else float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--mode", choices=("greedy", "sampled"), default="greedy")
    args = parser.parse_args()
    r = drop_states(args.run, args.episodes, args.mode == "greedy")
    print(f"{args.run}: {r['agent_steps']} agent-steps where the local chooser drops; the student's P of the drop "
          f"skill's action: mean {r['mean_p']:.3f}, median {r['median_p']:.3f}; its most likely action is the "
          f"skill's in {r['argmax_is_skill']:.3f}")


if __name__ == "__main__":
    main()
