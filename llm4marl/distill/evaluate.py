"""``eval``: play fixed seeds with a trained policy, the teacher alone, or the scripted chooser.

Every policy is a function from the live env (and its situation tracker, for the teacher and the
chooser) to the agents' actions; :func:`play` runs it on seeds ``seed, seed + 1, ...`` of fresh
envs and reports the success rate with its 95 % (Wilson) interval, the mean return (summed over
steps, mean over agents) and the mean episode length.

The default seeds (20,000 on) differ from the ones training evaluates on (10,000 on) to pick its
best checkpoint, so an evaluation is never of the episodes the checkpoint was chosen on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from llm4marl.datasets.store import atomic_write_bytes
from llm4marl.distill.metrics import wilson_interval
from llm4marl.distill.networks import Actor, Encoder
from llm4marl.distill.runs import EVAL_FILE, checkpoint_path, load_checkpoint, read_config
from llm4marl.envs import make, resolve
from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.errors import UserError
from llm4marl.pipeline.situation import SituationTracker

EVAL_SEED = 20_000

#: (env, its tracker or None, the last observations) -> {agent name: action} for the live agents
Policy = Callable[[GridParallelEnv, SituationTracker | None, dict], dict[str, int]]


@dataclass(frozen=True)
class EvalResult:
    label: str           # what was evaluated (a run's label, "teacher alone", "scripted oracle")
    env: str
    mode: str            # greedy | sampled
    episodes: int
    successes: int
    success_rate: float
    success_ci95: tuple[float, float]
    mean_return: float
    episode_length: float
    seed: int
    extra: dict[str, float] | None = None  # e.g. the teacher's share of steps without a label

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["success_ci95"] = list(self.success_ci95)
        return d


def play(env_id: str, policy: Policy, episodes: int, seed: int, tracker: bool = False, oracle: bool = False,
         **env_kwargs: Any) -> tuple[int, float, float]:
    """Run ``episodes`` episodes on seeds ``seed + i``: (successes, mean return, mean length)."""
    env = make(env_id, **env_kwargs)
    successes, returns, lengths = 0, [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        follow = SituationTracker(env, oracle=oracle) if tracker else None
        if follow is not None:
            follow.reset(obs)
        total, steps = 0.0, 0
        while env.agents:
            obs, rewards, *_ = env.step(policy(env, follow, obs))
            total += float(np.mean(list(rewards.values())))
            steps += 1
            if follow is not None and env.agents:
                follow.update(obs)
        successes += bool(env.world.success)
        returns.append(total)
        lengths.append(steps)
    env.close()
    return successes, float(np.mean(returns)), float(np.mean(lengths))


def actor_policy(actor: Actor, encoder: Encoder, greedy: bool, seed: int) -> Policy:
    generator = torch.Generator().manual_seed(seed)

    def act(env: GridParallelEnv, _: SituationTracker | None, obs: dict) -> dict[str, int]:
        names = env.agents
        agents = np.array([env.agent_index[n] for n in names])
        x = encoder.actor(np.stack([obs[n]["image"] for n in names]), np.array([obs[n]["direction"] for n in names]),
                          agents)
        with torch.no_grad():
            logits = actor(torch.from_numpy(x))
        if greedy:
            acts = logits.argmax(-1)
        else:
            acts = torch.multinomial(torch.softmax(logits, -1), 1, generator=generator).squeeze(1)
        return dict(zip(names, acts.tolist(), strict=True))

    return act


def _result(label: str, env: str, mode: str, episodes: int, seed: int, played: tuple[int, float, float],
            extra: dict[str, float] | None = None) -> EvalResult:
    successes, ret, length = played
    return EvalResult(label, env, mode, episodes, successes, successes / episodes, wilson_interval(successes, episodes),
                      ret, length, seed, extra)


def load_actor(run: Path, checkpoint: str = "latest") -> tuple[dict[str, Any], Actor, Encoder]:
    """A training run's config, actor and encoder (``checkpoint``: latest or best)."""
    path = checkpoint_path(run, checkpoint)
    config = read_config(run, path.name)
    state = load_checkpoint(path)
    encoder = Encoder(make(config["env"], **config.get("env_kwargs", {})))
    actor = Actor(encoder.actor_dim, config["hidden"])
    actor.load_state_dict(state["actor"])
    actor.eval()
    return config, actor, encoder


def run_label(config: dict[str, Any]) -> str:
    """A run's group in reports: its ``label`` if set, else the algorithm and teacher."""
    from llm4marl.distill.train import TrainConfig

    return TrainConfig.from_json(config).group


def evaluate_run(run: Path, episodes: int = 100, seed: int = EVAL_SEED, checkpoint: str = "latest",
                 modes: tuple[str, ...] = ("greedy", "sampled"), save: bool = True) -> list[EvalResult]:
    """Evaluate a training run's policy, greedy and sampled; saved to ``RUN/eval.json``."""
    _check(episodes)
    config, actor, encoder = load_actor(run, checkpoint)
    kwargs = config.get("env_kwargs", {})
    label = run_label(config)
    results = [_result(label, config["env"], mode, episodes, seed,
                       play(config["env"], actor_policy(actor, encoder, mode == "greedy", seed), episodes, seed,
                            **kwargs)) for mode in modes]
    if save:
        save_results(run / EVAL_FILE, results, {"run": str(run), "checkpoint": checkpoint})
    return results


def teacher_policy(teacher: Any, greedy: bool, seed: int, unlabelled: list[int]) -> Policy:
    """Act with pi_T: sample each agent's action from it (or, greedy, run its most likely option's
    skill). Where the teacher has no distribution (a situation its store never labelled), the agent
    falls back to uniform over its admissible options; ``unlabelled`` counts [such steps, all steps]."""
    from llm4marl.distill.teacher import N_ACTIONS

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


def evaluate_teacher(env_id: str, data: Path | None = None, kind: str = "labels", episodes: int = 100,
                     seed: int = EVAL_SEED, teacher_id: str | None = None,
                     modes: tuple[str, ...] = ("greedy", "sampled"), **env_kwargs: Any) -> list[EvalResult]:
    """The teacher alone: every agent acts with pi_T (``kind`` as in ``train --teacher``)."""
    from llm4marl.datasets.store import Dataset
    from llm4marl.distill.teacher import TeacherPolicy, env_of_dataset, load_labels, parse_teacher

    _check(episodes)
    source, _ = parse_teacher(kind)
    env_id = resolve(env_id).id
    table = None
    if source == "labels":
        if data is None:
            raise UserError("--teacher labels needs the labelled dataset: --teacher DATA.")
        env_kwargs = env_of_dataset(Dataset.open(data), env_id, env_kwargs)
        table = load_labels(data, env_id, env_kwargs, teacher_id)
    teacher = TeacherPolicy(kind, table)
    label = "teacher alone" if source == "labels" else f"teacher alone ({kind})"
    results = []
    for mode in modes:
        counts = [0, 0]
        played = play(env_id, teacher_policy(teacher, mode == "greedy", seed, counts), episodes, seed, tracker=True,
                      oracle=source == "oracle", **env_kwargs)
        extra = {"unlabelled_steps": counts[0] / counts[1] if counts[1] else math.nan}
        results.append(_result(label, env_id, mode, episodes, seed, played, extra))
    return results


def evaluate_oracle(env_id: str, episodes: int = 100, seed: int = EVAL_SEED, **env_kwargs: Any) -> list[EvalResult]:
    """The scripted chooser of stage one, every agent running its option's skill (deterministic)."""
    _check(episodes)
    env_id = resolve(env_id).id

    def act(env: GridParallelEnv, tracker: SituationTracker | None, obs: dict) -> dict[str, int]:
        assert tracker is not None
        return {n: tracker.skill_action(env.agent_index[n], tracker.oracle[env.agent_index[n]]) for n in env.agents}

    played = play(env_id, act, episodes, seed, tracker=True, oracle=True, **env_kwargs)
    return [_result("scripted oracle", env_id, "greedy", episodes, seed, played)]


def save_results(path: Path, results: list[EvalResult], meta: dict[str, Any]) -> None:
    blob = {**meta, "results": [r.to_json() for r in results]}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(blob, indent=2) + "\n").encode())


def _check(episodes: int) -> None:
    if episodes < 1:
        raise UserError("--episodes must be at least 1.")
