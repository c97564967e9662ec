"""Playing a policy on fixed seeds: the one rollout loop that ``eval`` and training's periodic
evaluation share.

A policy is a function from the live env (and the :class:`SituationTracker` that follows it, for the
teacher, the chooser and actors with memory) to the agents' actions; :func:`play` runs it on seeds
``seed, seed + 1, ...`` of a fresh env.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch

from llm4marl.distill.actors import ActorInput
from llm4marl.distill.teacher import N_ACTIONS
from llm4marl.envs import make
from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.pipeline.situation import SituationTracker

#: (env, its tracker or None, the last observations) -> {agent name: action} for the live agents
Policy = Callable[[GridParallelEnv, SituationTracker | None, dict], dict[str, int]]


class Played(NamedTuple):
    """What :func:`play` saw: successes, the mean return and length, the seeds of the failed episodes."""

    successes: int
    mean_return: float
    mean_length: float
    failed: tuple[int, ...]


def play(env_id: str, policy: Policy, episodes: int, seed: int, tracker: bool = False,
         oracle: bool | str | None = False,
         text_version: int = 1, **env_kwargs: Any) -> Played:
    """Run ``episodes`` episodes on seeds ``seed + i``."""
    env = make(env_id, **env_kwargs)
    returns, lengths, failed = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        if hasattr(policy, "reset"):
            policy.reset(env)
        follow = SituationTracker(env, oracle=oracle, text_version=text_version) if tracker else None
        if follow is not None:
            follow.reset(obs)
        total, steps = 0.0, 0
        while env.agents:
            obs, rewards, *_ = env.step(policy(env, follow, obs))
            total += float(np.mean(list(rewards.values())))
            steps += 1
            if follow is not None and env.agents:
                follow.update(obs)
        if not env.world.success:
            failed.append(seed + i)
        returns.append(total)
        lengths.append(steps)
    env.close()
    return Played(episodes - len(failed), float(np.mean(returns)), float(np.mean(lengths)), tuple(failed))


class ActorPolicy:
    """A trained actor acting (greedy: its most likely action; else sampled, seeded). A recurrent
    actor's hidden state is carried from step to step and zeroed when :func:`play` starts an episode."""

    def __init__(self, actor: torch.nn.Module, inp: ActorInput, greedy: bool, seed: int) -> None:
        self.actor, self.inp, self.greedy = actor, inp, greedy
        self.generator = torch.Generator().manual_seed(seed)
        self.recurrent = getattr(actor, "recurrent", False)
        self.hidden: torch.Tensor | None = None

    def reset(self, env: GridParallelEnv) -> None:
        if self.recurrent:
            self.hidden = self.actor.initial(env.world.num_agents)

    def __call__(self, env: GridParallelEnv, tracker: SituationTracker | None, obs: dict) -> dict[str, int]:
        names = env.agents
        x = torch.from_numpy(self.inp.encode([self.inp.raw(env, obs, tracker)]))
        with torch.no_grad():
            if self.recurrent:
                if self.hidden is None:
                    self.reset(env)
                logits, self.hidden = self.actor.step(x, self.hidden)
            else:
                logits = self.actor(x)
        logits = logits[[env.agent_index[n] for n in names]]
        if self.greedy:
            acts = logits.argmax(-1)
        else:
            acts = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.generator).squeeze(1)
        return dict(zip(names, acts.tolist(), strict=True))


def teacher_policy(teacher: Any, greedy: bool, seed: int, unlabelled: list[int]) -> Policy:
    """Act with pi_T: sample each agent's action from it (or, greedy, run its most likely option's
    skill). Where the teacher has no distribution (a situation its store never labelled), the agent
    falls back to uniform over its admissible options; ``unlabelled`` counts [such steps, all steps]."""
    rng = np.random.default_rng(seed)

    def act(env: GridParallelEnv, tracker: SituationTracker | None, obs: dict) -> dict[str, int]:
        assert tracker is not None
        out = {}
        for name in env.agents:
            a = env.agent_index[name]
            found = teacher.option_probs(tracker, a)
            unlabelled[1] += 1
            if found is None:
                unlabelled[0] += 1
                options = tracker.options[a]
                found = (options, [1.0 / len(options)] * len(options))
            options, probs = found
            if greedy:
                out[name] = tracker.skill_action(a, options[int(np.argmax(probs))])
                continue
            dist = np.zeros(N_ACTIONS)
            for action, p in zip(tracker.skill_actions(a, list(options)), probs, strict=True):
                dist[action] += p
            out[name] = int(rng.choice(N_ACTIONS, p=dist / dist.sum()))
        return out

    return act
