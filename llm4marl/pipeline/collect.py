"""Stage one, ``collect``: roll out a behaviour policy and store every agent-step as Parquet.

A run is named ``{policy}-s{seed}``; its episode ``e`` resets the env with a seed derived from
``(seed, e)`` and draws the policy's randomness from ``(seed, e)`` too, so every episode is
reproducible on its own. Parts hold whole episodes; a rerun of the same command skips the episodes
already stored (resume after an interruption), a larger ``episodes`` extends the run, another seed
or policy appends a new run to the same dataset.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from llm4marl.datasets.format import OBSERVATION_PART, OBSERVATION_SCHEMA, OBSERVATIONS, RUN_NAME_RE
from llm4marl.datasets.store import Dataset, now_iso
from llm4marl.envs import make, resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.options import VOCABULARY, VOCABULARY_VERSION
from llm4marl.pipeline.policies import POLICIES, make_behaviour
from llm4marl.pipeline.situation import SituationTracker
from llm4marl.pipeline.text import TEXT_VERSIONS, object_name


@dataclass(frozen=True)
class CollectConfig:
    """Settings of one ``collect`` run (each default is ours, chosen for exploratory data)."""

    env: str                      # env id or bare name (resolved to the newest version)
    out: Path                     # dataset directory: created, or appended to
    episodes: int = 20            # episodes in this run (a rerun tops the run up to this many)
    policy: str = "skills"        # random | skills | mixed | oracle (see pipeline.policies)
    seed: int = 0                 # run seed: episode seeds and policy draws derive from it
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # override the env's defaults
    option_steps: int = 20        # skills/mixed: steps an option may run before another is drawn
    primitive_prob: float = 0.3   # mixed: chance per step of a random primitive action
    part_rows: int = 50_000       # agent-steps buffered before a part is written
    text: int = 1                 # text version of c(s) (pipeline.text): 2 adds who is nearest to what

    @property
    def run(self) -> str:
        return f"{self.policy}-s{self.seed}"


@dataclass
class CollectResult:
    out: Path
    run: str
    episodes_written: int
    episodes_skipped: int
    agent_steps: int
    seconds: float
    manifest: dict[str, Any]

    @property
    def agent_steps_per_second(self) -> float:
        return self.agent_steps / self.seconds if self.seconds > 0 else 0.0


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of a run seeded ``seed`` (stable everywhere)."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class _Buffer:
    """Columns of the observation rows not yet written."""

    VARYING = ("step", "agent", "obs", "direction", "carrying", "text", "context_id", "options",
               "oracle_option", "option", "action", "reward", "terminated", "truncated")

    def __init__(self) -> None:
        self.cols: dict[str, list] = {name: [] for name in self.VARYING}
        self.episodes: list[tuple[int, int, int]] = []  # (episode, seed, rows)

    @property
    def rows(self) -> int:
        return len(self.cols["step"])

    def table(self, run: str, env_id: str) -> pa.Table:
        episode = np.concatenate([np.full(n, e, np.int32) for e, _, n in self.episodes])
        seeds = np.concatenate([np.full(n, s, np.int64) for _, s, n in self.episodes])
        n = len(episode)
        data = {
            "run": pa.array([run] * n, pa.string()),
            "episode": episode, "env_id": pa.array([env_id] * n, pa.string()), "seed": seeds,
            **self.cols,
        }
        return pa.Table.from_pydict(
            {f.name: data[f.name] for f in OBSERVATION_SCHEMA}, schema=OBSERVATION_SCHEMA)


def _check(config: CollectConfig) -> None:
    if config.policy not in POLICIES:
        raise UserError(f"unknown --policy {config.policy!r}; choose one of {', '.join(POLICIES)}.")
    if config.episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {config.episodes}.")
    if not 0.0 <= config.primitive_prob <= 1.0:
        raise UserError(f"primitive_prob must lie in [0, 1], got {config.primitive_prob}.")
    if config.text not in TEXT_VERSIONS:
        raise UserError(f"--text must be one of {', '.join(map(str, TEXT_VERSIONS))}, got {config.text}.")
    if config.option_steps < 1:
        raise UserError(f"option_steps must be at least 1, got {config.option_steps}.")
    if not RUN_NAME_RE.match(config.run):
        raise UserError(f"run name {config.run!r} is not allowed; use a non-negative integer seed.")


def collect(
    config: CollectConfig,
    on_episode: Callable[[int, int, int], None] | None = None,
) -> CollectResult:
    """Run stage one. ``on_episode(done, total, agent_steps)`` is called after each episode."""
    _check(config)
    spec = resolve(config.env)
    env_kwargs = spec.kwargs(**config.env_kwargs)
    dataset = Dataset.create(config.out, {"id": spec.id, "kwargs": env_kwargs}, list(VOCABULARY), config.text)
    run = config.run
    run_config = {k: v for k, v in asdict(config).items() if k not in ("out", "env", "env_kwargs", "episodes")}
    run_config.pop("part_rows")
    run_config.pop("text")  # a dataset-wide setting, in the manifest
    previous = dataset.manifest["runs"].get(run)
    if previous is not None and previous["config"] != run_config:
        raise UserError(
            f"{config.out} already has a run {run} made with {previous['config']}; this one asks for "
            f"{run_config}. Use another --seed to append a new run."
        )
    dataset.manifest["runs"][run] = {
        "config": run_config,
        "episodes": max(config.episodes, previous["episodes"] if previous else 0),
        "created_at": previous["created_at"] if previous else now_iso(),
        "vocabulary_version": VOCABULARY_VERSION,
    }
    dataset.save()
    done = dataset.episodes_done(run)
    todo = [e for e in range(config.episodes) if e not in done]

    env = make(spec.id, **config.env_kwargs)
    tracker = SituationTracker(env, text_version=config.text)
    behaviour = make_behaviour(config.policy, config.option_steps, config.primitive_prob)
    names = env.possible_agents
    held_names: dict[Any, str | None] = {None: None}
    buf = _Buffer()
    first_in_buffer = None
    agent_steps = 0
    started = time.perf_counter()

    def flush() -> None:
        nonlocal buf, first_in_buffer
        if buf.episodes:
            first, last = buf.episodes[0][0], buf.episodes[-1][0]
            name = OBSERVATION_PART.format(run=run, first=first, last=last)
            dataset.write_part(OBSERVATIONS, name, buf.table(run, spec.id))
        buf, first_in_buffer = _Buffer(), None

    cols = buf.cols
    for count, episode in enumerate(todo, start=1):
        if first_in_buffer is not None and episode != first_in_buffer + len(buf.episodes):
            flush()  # parts cover contiguous episode ranges
            cols = buf.cols
        if first_in_buffer is None:
            first_in_buffer = episode
        seed = episode_seed(config.seed, episode)
        obs, _ = env.reset(seed=seed)
        tracker.reset(obs)
        behaviour.reset(np.random.default_rng([config.seed, episode, 1]), tracker)
        rows_before = buf.rows
        step = 0
        while env.agents:
            live_names = env.agents
            live = [env.agent_index[n] for n in live_names]
            actions = behaviour.act(live)
            next_obs, rewards, terms, truncs, _ = env.step({names[a]: actions[a] for a in live})
            for a, name in zip(live, live_names, strict=True):
                held = tracker.carrying[a]
                if held not in held_names:
                    held_names[held] = object_name(*held)
                cols["step"].append(step)
                cols["agent"].append(a)
                cols["obs"].append(obs[name]["image"].tobytes())
                cols["direction"].append(obs[name]["direction"])
                cols["carrying"].append(held_names[held])
                cols["text"].append(tracker.texts[a])
                cols["context_id"].append(tracker.context_id)
                cols["options"].append(tracker.options[a])
                cols["oracle_option"].append(tracker.oracle[a])
                cols["option"].append(behaviour.current[a])
                cols["action"].append(actions[a])
                cols["reward"].append(rewards[name])
                cols["terminated"].append(terms[name])
                cols["truncated"].append(truncs[name])
            tracker.update(next_obs)
            behaviour.observe(actions)
            obs = next_obs
            step += 1
        rows = buf.rows - rows_before
        buf.episodes.append((episode, seed, rows))
        agent_steps += rows
        if buf.rows >= config.part_rows:
            flush()
            cols = buf.cols
        if on_episode is not None:
            on_episode(count, len(todo), agent_steps)
    flush()
    env.close()
    return CollectResult(config.out, run, len(todo), len(done & set(range(config.episodes))),
                         agent_steps, time.perf_counter() - started, dataset.manifest)
