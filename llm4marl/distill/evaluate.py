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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from llm4marl.datasets.files import atomic_write_bytes
from llm4marl.distill.actors import ActorInput, build_actor
from llm4marl.distill.metrics import wilson_interval
from llm4marl.distill.networks import fuse
from llm4marl.distill.rollout import ActorPolicy, Played, play, teacher_policy
from llm4marl.distill.runs import EVAL_FILE, checkpoint_path, load_checkpoint, read_config
from llm4marl.envs import make, resolve
from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.errors import UserError
from llm4marl.pipeline.situation import SituationTracker

EVAL_SEED = 20_000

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
    failed_seeds: tuple[int, ...] = ()     # the episodes that did not succeed, to look at one again

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["success_ci95"] = list(self.success_ci95)
        d["failed_seeds"] = list(self.failed_seeds)
        return d


def _result(label: str, env: str, mode: str, episodes: int, seed: int, played: Played,
            extra: dict[str, float] | None = None) -> EvalResult:
    successes, ret, length, failed = played
    return EvalResult(label, env, mode, episodes, successes, successes / episodes, wilson_interval(successes, episodes),
                      ret, length, seed, extra, failed)


def load_actor(run: Path, checkpoint: str = "latest") -> tuple[dict[str, Any], ActorInput, torch.nn.Module]:
    """A training run's config, actor input and actor network (``checkpoint``: latest or best)."""
    path = checkpoint_path(run, checkpoint)
    config = read_config(run, path.name)
    state = load_checkpoint(path)
    inp, actor = build_actor(config.get("actor", "view"), make(config["env"], **config.get("env_kwargs", {})),
                             config["hidden"], aux=config.get("advisor", 0.0) > 0)
    actor.load_state_dict(state["actor"])
    fuse(actor, config.get("fused_input", False))  # as it trained (runs of before 2026-12-20: off)
    actor.eval()
    return config, inp, actor


def run_label(config: dict[str, Any]) -> str:
    """A run's group in reports: its ``label`` if set, else the algorithm and teacher."""
    from llm4marl.distill.config import TrainConfig

    return TrainConfig.from_json(config).group


def evaluate_run(run: Path, episodes: int = 100, seed: int = EVAL_SEED, checkpoint: str = "latest",
                 modes: tuple[str, ...] = ("greedy", "sampled"), save: bool = True) -> list[EvalResult]:
    """Evaluate a training run's policy, greedy and sampled; saved to ``RUN/eval.json``."""
    _check(episodes)
    config, inp, actor = load_actor(run, checkpoint)
    kwargs = config.get("env_kwargs", {})
    label = run_label(config)
    results = [_result(label, config["env"], mode, episodes, seed,
                       play(config["env"], ActorPolicy(actor, inp, mode == "greedy", seed), episodes, seed,
                            tracker=inp.needs_memory, **kwargs)) for mode in modes]
    if save:
        save_results(run / EVAL_FILE, results, {"run": str(run), "checkpoint": checkpoint})
    return results


def evaluate_teacher(env_id: str, data: Path | None = None, kind: str = "labels", episodes: int = 100,
                     seed: int = EVAL_SEED, teacher_id: str | None = None,
                     modes: tuple[str, ...] = ("greedy", "sampled"), avoid_failures: bool = False,
                     temperature: float | None = 1.0, **env_kwargs: Any) -> list[EvalResult]:
    """The teacher alone: every agent acts with pi_T (``kind`` as in ``train --teacher``); by default as
    labelled, else without the options ``data``'s exploratory episodes show to fail (``avoid_failures``)
    and at ``temperature`` (None: as ``train`` resolves it, ``distill.teacher.taught_as``)."""
    from llm4marl.datasets.store import Dataset
    from llm4marl.distill.teacher import TeacherPolicy, env_of_dataset, load_labels, parse_teacher, taught_as

    _check(episodes)
    source, _ = parse_teacher(kind)
    env_id = resolve(env_id).id
    table, text_version = None, 1
    if source == "labels":
        if data is None:
            raise UserError("--teacher labels needs the labelled dataset: --teacher DATA.")
        dataset = Dataset.open(data)
        env_kwargs = env_of_dataset(dataset, env_id, env_kwargs)
        table, text_version = load_labels(data, env_id, env_kwargs, teacher_id), dataset.text_version
    if avoid_failures and data is None:
        raise UserError("--avoid-failures learns which options fail from a dataset's exploratory episodes: "
                        "--teacher DATA.")
    filtered_by = Dataset.open(data) if avoid_failures and data is not None else None
    vetoes, temperature = taught_as(filtered_by, temperature)
    teacher = TeacherPolicy(kind, table, text_version, temperature, vetoes)
    label = "teacher alone" if source == "labels" else f"teacher alone ({kind})"
    results = []
    for mode in modes:
        counts = [0, 0]
        played = play(env_id, teacher_policy(teacher, mode == "greedy", seed, counts), episodes, seed, tracker=True,
                      oracle=teacher.chooser, text_version=text_version, **env_kwargs)
        extra = {"unlabelled_steps": counts[0] / counts[1] if counts[1] else math.nan,
                 "avoid_failures": float(avoid_failures), "teacher_temperature": temperature}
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
