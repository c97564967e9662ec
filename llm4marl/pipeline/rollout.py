"""Rolling out the scripted chooser with the skills: the ceiling any teacher can reach."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from llm4marl.envs import make
from llm4marl.pipeline.situation import SituationTracker


@dataclass(frozen=True)
class Episode:
    success: bool
    steps: int
    reward: float  # summed over steps, mean over agents
    choices_admissible: bool  # every option the chooser gave was admissible for its agent


def oracle_episode(env_id: str, seed: int, chooser: str = "full", **env_kwargs: Any) -> Episode:
    """One episode of every agent running the scripted chooser's option through its skill
    (``chooser``: "full", the full-state one, or "local", the one that reads each agent's memory)."""
    env = make(env_id, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    tracker = SituationTracker(env, oracle=chooser)
    tracker.reset(obs)
    steps, total, admissible = 0, 0.0, True
    names = env.possible_agents
    while env.agents:
        admissible &= all(tracker.oracle[a] in tracker.options[a] for a in range(tracker.n))
        live = [env.agent_index[n] for n in env.agents]
        obs, rewards, *_ = env.step({names[a]: tracker.skill_action(a, tracker.oracle[a]) for a in live})
        total += sum(rewards.values()) / len(names)
        tracker.update(obs)
        steps += 1
    success = bool(env.world.success)
    env.close()
    return Episode(success, steps, total, admissible)
