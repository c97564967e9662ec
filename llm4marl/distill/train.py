"""Stage three, ``train``: MAPPO with a KL term toward the teacher, annealed to zero.

    L = L_RL + lambda_t * mean over labelled agent-steps of KL(pi_T || pi_theta),
    lambda_t = teacher_coef * max(0, 1 - env_steps / anneal_steps)

One actor shared by the agents (local view + direction + agent id), a centralised critic on the
env's ``state()`` (+ agent id), GAE, clipped surrogate and clipped value loss, value normalisation,
entropy bonus, gradient clipping, ``num_envs`` envs stepped in turn. ``teacher_coef = 0`` (or no
teacher) is plain MAPPO, and on a single-agent env plain PPO: the baselines are this same code.

Episodes that hit ``max_steps`` are treated as ended (no bootstrap through a time limit), as in
CleanRL. Each iteration: collect ``rollout_steps`` steps of every env, then ``epochs`` passes of
``minibatches`` minibatches.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from llm4marl.datasets.store import Dataset, atomic_write_bytes, atomic_write_parquet
from llm4marl.distill.losses import (
    RunningNorm,
    clipped_value_loss,
    gae,
    kl_to_teacher,
    ppo_policy_loss,
    teacher_coef,
)
from llm4marl.distill.networks import N_ACTIONS, Actor, Critic, Encoder
from llm4marl.distill.runs import BEST, CONFIG, LATEST, METRICS, STATE, load_checkpoint, save_checkpoint
from llm4marl.distill.teacher import TeacherPolicy, env_of_dataset, load_labels, parse_teacher
from llm4marl.envs import make, resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.collect import episode_seed
from llm4marl.pipeline.situation import SituationTracker
from llm4marl.pipeline.teacher import AGGREGATES


@dataclass(frozen=True)
class TrainConfig:
    """Every default with its source: [M] the MAPPO reference (marlbenchmark/on-policy, NOTES.md),
    [P] our CPU pilot (NOTES.md), [L] LLM4Teach, [O] our choice."""

    env: str
    out: Path
    labels: Path | None = None        # a labelled dataset of the same env (stage two)
    teacher: str | None = None        # labels | uniform | oracle | oracle:P; default: labels with --labels
    teacher_coef: float = 1.0         # lambda_0 [O]: KL and policy loss are both O(1) means
    anneal_steps: int = 200_000       # env steps over which lambda decays to 0 [O]
    total_steps: int = 500_000        # env steps [O]
    num_envs: int = 16                # [P]
    rollout_steps: int = 128          # per env per iteration [P]
    epochs: int = 5                   # [O] (MAPPO uses 15 for hard tasks; 5 keeps CPU iterations short)
    minibatches: int = 1              # [M]
    lr: float = 5e-4                  # [M]
    adam_eps: float = 1e-5            # [M]
    gamma: float = 0.99               # [M]
    gae_lambda: float = 0.95          # [M]
    clip: float = 0.2                 # [M], value clipped too
    entropy_coef: float = 0.01        # [M]
    value_coef: float = 1.0           # [M]
    max_grad_norm: float = 10.0       # [M]
    huber_delta: float = 10.0         # [M]
    hidden: int = 64                  # [M]
    seed: int = 0
    eval_every: int = 10              # iterations between greedy evaluations [O]
    eval_episodes: int = 20           # fixed seeds [O]
    teacher_id: str | None = None     # which teacher of the labelled dataset (when it holds several)
    aggregate: str | None = None      # its debate rounds: last | mean | first (= no debate); None: the label run's
    refresh: bool = True              # label situations the store lacks, with the store's own teacher
    refresh_contexts: int = 16        # new situations labelled per iteration at most (most visited first) [O]
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    label: str | None = None          # the group this run belongs to in reports (default: algorithm + teacher)

    @property
    def group(self) -> str:
        """``label`` or, by default, e.g. "MAPPO", "MAPPO+labels", "PPO+uniform" (PPO: one agent)."""
        if self.label:
            return self.label
        agents = self.env_kwargs.get("agents", resolve(self.env).defaults.get("agents", 1))
        algo = "PPO" if agents == 1 else "MAPPO"
        kind = self.teacher_kind
        return algo if kind is None or self.teacher_coef == 0 else f"{algo}+{kind}"

    @property
    def teacher_kind(self) -> str | None:
        if self.teacher is not None:
            return self.teacher
        return "labels" if self.labels is not None else None

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"], d["labels"] = str(self.out), None if self.labels is None else str(self.labels)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        d["out"] = Path(d["out"])
        d["labels"] = None if d.get("labels") is None else Path(d["labels"])
        return cls(**d)


log = logging.getLogger(__name__)


class TrainingDiverged(UserError):
    pass


def _check(config: TrainConfig) -> None:
    for name in ("total_steps", "num_envs", "rollout_steps", "epochs", "minibatches"):
        if getattr(config, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1.")
    if config.teacher_coef < 0:
        raise UserError("--teacher-coef must be >= 0.")
    if config.teacher is not None:
        parse_teacher(config.teacher)
    if config.aggregate is not None and config.aggregate not in AGGREGATES:
        raise UserError(f"unknown aggregate {config.aggregate!r}; choose {', '.join(AGGREGATES)}.")


def with_dataset_env(config: TrainConfig) -> TrainConfig:
    """``config`` with the env kwargs of its labelled dataset filled in (and checked)."""
    if config.labels is None or config.teacher_kind != "labels":
        return config
    kwargs = env_of_dataset(Dataset.open(config.labels), config.env, config.env_kwargs)
    return replace(config, env_kwargs=kwargs)


class Trainer:
    """Holds everything that evolves; :meth:`iteration` is one collect-then-update step."""

    def __init__(self, config: TrainConfig) -> None:
        _check(config)
        config = with_dataset_env(config)
        self.config = config
        spec = resolve(config.env)
        self.env_id = spec.id
        kind = config.teacher_kind
        table = (load_labels(config.labels, spec.id, config.env_kwargs, config.teacher_id, config.aggregate)
                 if kind == "labels" and config.labels is not None else None)
        self.teacher = TeacherPolicy(kind, table) if kind is not None and config.teacher_coef > 0 else None
        self._refresher: _Refresher | None = None
        if self.teacher is not None and kind == "labels" and config.refresh and config.labels is not None:
            self._refresher = _Refresher(Dataset.open(config.labels), config.teacher_id, config.refresh_contexts,
                                         config.aggregate)
        torch.manual_seed(config.seed)
        self.envs = [make(spec.id, **config.env_kwargs) for _ in range(config.num_envs)]
        self.n_agents = len(self.envs[0].possible_agents)
        self.encoder = Encoder(self.envs[0])
        self.actor = Actor(self.encoder.actor_dim, config.hidden)
        self.critic = Critic(self.encoder.critic_dim, config.hidden)
        self.optim = torch.optim.Adam([*self.actor.parameters(), *self.critic.parameters()], lr=config.lr,
                                      eps=config.adam_eps)
        self.value_norm = RunningNorm()
        self.trackers = [SituationTracker(env, oracle=self.teacher is not None and self.teacher.source == "oracle")
                         for env in self.envs]
        self.episodes_started = 0
        self.env_steps = 0
        self.iteration_done = 0
        self.obs: list[dict] = []
        self.ep_return = np.zeros(config.num_envs)
        self.ep_length = np.zeros(config.num_envs, dtype=np.int64)
        self.finished: list[tuple[float, int, bool]] = []
        #: per env: the current episode's reset seed and actions so far (resuming replays them)
        self.history: list[tuple[int, list[dict[str, int]]]] = [(0, [])] * config.num_envs
        for e in range(config.num_envs):
            self._reset(e)

    # -- envs ---------------------------------------------------------------------------------------
    def _reset(self, e: int) -> None:
        seed = episode_seed(self.config.seed, self.episodes_started)
        self.episodes_started += 1
        self.history[e] = (seed, [])
        obs, _ = self.envs[e].reset(seed=seed)
        if e < len(self.obs):
            self.obs[e] = obs
        else:
            self.obs.append(obs)
        if self.teacher is not None:
            self.trackers[e].reset(obs)
        self.ep_return[e], self.ep_length[e] = 0.0, 0

    def _inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.n_agents
        images, dirs, states = [], [], []
        alive = np.zeros((len(self.envs), n), dtype=np.float32)
        for e, env in enumerate(self.envs):
            state = env.state()
            for a, name in enumerate(env.possible_agents):
                ob = self.obs[e].get(name)
                if ob is None:
                    images.append(np.zeros((env.view_size, env.view_size, 3), np.uint8))
                    dirs.append(0)
                else:
                    images.append(ob["image"])
                    dirs.append(ob["direction"])
                    alive[e, a] = 1.0
                states.append(state)
        agents = np.tile(np.arange(n), len(self.envs))
        actor_in = self.encoder.actor(np.stack(images), np.asarray(dirs), agents)
        critic_in = self.encoder.critic(np.stack(states), agents)
        return actor_in, critic_in, alive.reshape(-1)

    # -- one iteration ------------------------------------------------------------------------------
    def iteration(self) -> dict[str, float]:
        cfg = self.config
        started = time.perf_counter()
        T, B = cfg.rollout_steps, cfg.num_envs * self.n_agents
        coef = teacher_coef(self.env_steps, cfg.teacher_coef, cfg.anneal_steps) if self.teacher else 0.0
        buf_actor = np.zeros((T, B, self.encoder.actor_dim), np.float32)
        buf_critic = np.zeros((T, B, self.encoder.critic_dim), np.float32)
        buf = {k: np.zeros((T, B), np.float32) for k in ("act", "logp", "val", "rew", "done", "alive", "has_t")}
        buf_teacher = np.zeros((T, B, N_ACTIONS), np.float32)
        hits = asked = 0
        for t in range(T):
            actor_in, critic_in, alive = self._inputs()
            with torch.no_grad():
                logits = self.actor(torch.from_numpy(actor_in))
                dist = torch.distributions.Categorical(logits=logits)
                actions = dist.sample()
                logp = dist.log_prob(actions)
                values = self.value_norm.denormalise(self.critic(torch.from_numpy(critic_in)))
            buf_actor[t], buf_critic[t] = actor_in, critic_in
            buf["act"][t], buf["logp"][t], buf["val"][t], buf["alive"][t] = actions.numpy(), logp.numpy(), \
                values.numpy(), alive
            acts = actions.numpy()
            for e, env in enumerate(self.envs):
                live = list(env.agents)
                if coef > 0 and self.teacher is not None:
                    tracker = self.trackers[e]
                    for name in live:
                        a = env.agent_index[name]
                        asked += 1
                        probs = self.teacher.distribution(tracker, a)
                        if probs is not None:
                            hits += 1
                            buf_teacher[t, e * self.n_agents + a] = probs
                            buf["has_t"][t, e * self.n_agents + a] = 1.0
                        elif self._refresher is not None:
                            self._refresher.missed(tracker)
                step_actions = {name: int(acts[e * self.n_agents + env.agent_index[name]]) for name in live}
                self.history[e][1].append(step_actions)
                obs, rewards, _, _, infos = env.step(step_actions)
                self.obs[e] = obs
                reward = sum(rewards.values()) / len(rewards) if rewards else 0.0
                for name in live:
                    buf["rew"][t, e * self.n_agents + env.agent_index[name]] = rewards[name]
                self.ep_return[e] += reward
                self.ep_length[e] += 1
                if not env.agents:
                    buf["done"][t, e * self.n_agents:(e + 1) * self.n_agents] = 1.0
                    success = bool(next(iter(infos.values()))["success"]) if infos else False
                    self.finished.append((float(self.ep_return[e]), int(self.ep_length[e]), success))
                    self._reset(e)
                elif self.teacher is not None and coef > 0:
                    self.trackers[e].update(obs)
            self.env_steps += cfg.num_envs
        _, last_critic, _ = self._inputs()
        with torch.no_grad():
            last_value = self.value_norm.denormalise(self.critic(torch.from_numpy(last_critic)))
        tensors = {k: torch.from_numpy(v) for k, v in buf.items()}
        adv, returns = gae(tensors["rew"], tensors["val"], tensors["done"], last_value, cfg.gamma, cfg.gae_lambda)
        self.value_norm.update(returns[tensors["alive"] > 0])
        new_labels = self._refresher.refresh(self.teacher.table) if self._refresher is not None and coef > 0 else 0
        stats = self._update(torch.from_numpy(buf_actor), torch.from_numpy(buf_critic), tensors, adv, returns,
                             torch.from_numpy(buf_teacher), coef)
        self.iteration_done += 1
        episodes, self.finished = self.finished, []
        seconds = time.perf_counter() - started
        return {
            "iteration": self.iteration_done, "env_steps": self.env_steps, "episodes": len(episodes),
            "success_rate": float(np.mean([s for *_, s in episodes])) if episodes else math.nan,
            "mean_return": float(np.mean([r for r, *_ in episodes])) if episodes else math.nan,
            "episode_length": float(np.mean([n for _, n, _ in episodes])) if episodes else math.nan,
            "teacher_coef": coef, "label_hit_rate": hits / asked if asked else math.nan,
            "new_labels": new_labels, "sps": T * cfg.num_envs / seconds, **stats,
        }

    def _update(self, actor_in: torch.Tensor, critic_in: torch.Tensor, buf: dict[str, torch.Tensor],
                adv: torch.Tensor, returns: torch.Tensor, teacher: torch.Tensor, coef: float) -> dict[str, float]:
        cfg = self.config
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731 - [T, B, ...] -> [T*B, ...]
        actor_in, critic_in, teacher = flat(actor_in), flat(critic_in), flat(teacher)
        act, old_logp, old_val = flat(buf["act"]).long(), flat(buf["logp"]), flat(buf["val"])
        alive, has_t = flat(buf["alive"]), flat(buf["has_t"])
        adv, returns = flat(adv), flat(returns)
        keep = alive > 0
        actor_in, critic_in, teacher, act, old_logp, old_val, adv, returns, has_t = (
            x[keep] for x in (actor_in, critic_in, teacher, act, old_logp, old_val, adv, returns, has_t))
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        old_val_n, returns_n = self.value_norm.normalise(old_val), self.value_norm.normalise(returns)
        n = len(act)
        sums: dict[str, float] = {k: 0.0 for k in ("policy_loss", "value_loss", "entropy", "approx_kl",
                                                  "clip_fraction", "kl_to_teacher")}
        count = 0
        for _ in range(cfg.epochs):
            order = torch.randperm(n)
            for idx in order.chunk(cfg.minibatches):
                logits = self.actor(actor_in[idx])
                logp_all = torch.log_softmax(logits, -1)
                new_logp = logp_all.gather(1, act[idx, None]).squeeze(1)
                policy_loss, approx_kl, clip_frac = ppo_policy_loss(new_logp, old_logp[idx], adv[idx], cfg.clip)
                entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
                values = self.critic(critic_in[idx])
                value_loss = clipped_value_loss(values, old_val_n[idx], returns_n[idx], cfg.clip, cfg.huber_delta)
                kl = kl_to_teacher(teacher[idx], logp_all, has_t[idx])
                loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy + coef * kl
                if not torch.isfinite(loss):
                    raise TrainingDiverged(
                        f"the loss became {loss.item()} at iteration {self.iteration_done + 1}; training stopped. "
                        f"The last good checkpoint is {cfg.out / LATEST}; lower --lr or --teacher-coef.")
                self.optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_([*self.actor.parameters(), *self.critic.parameters()],
                                               cfg.max_grad_norm)
                self.optim.step()
                for k, v in (("policy_loss", policy_loss), ("value_loss", value_loss), ("entropy", entropy),
                             ("approx_kl", approx_kl), ("clip_fraction", clip_frac), ("kl_to_teacher", kl)):
                    sums[k] += float(v.detach())
                count += 1
        out = {k: v / count for k, v in sums.items()}
        if not has_t.any():
            out["kl_to_teacher"] = math.nan
        return out

    # -- evaluation ---------------------------------------------------------------------------------
    def evaluate(self, episodes: int, greedy: bool = True, seed_base: int = 10_000) -> dict[str, float]:
        """Fixed seeds, fresh envs; the training state is untouched."""
        from llm4marl.distill.evaluate import actor_policy, play

        successes, ret, length = play(self.env_id, actor_policy(self.actor, self.encoder, greedy, seed_base),
                                      episodes, seed_base, **self.config.env_kwargs)
        return {"eval_success_rate": successes / episodes, "eval_mean_return": ret, "eval_episode_length": length}

    # -- checkpoints --------------------------------------------------------------------------------
    def save(self, path: Path) -> None:
        state = {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(), "optim": self.optim.state_dict(),
            "value_norm": self.value_norm.state_dict(), "torch_rng": torch.get_rng_state(),
            "iteration": self.iteration_done, "env_steps": self.env_steps, "config": self.config.to_json(),
        }
        save_checkpoint(path, state)

    def save_envs(self, path: Path) -> None:
        """What resuming needs besides the networks: each env's episode so far (its reset seed and
        actions: the envs are deterministic, so replaying them restores the exact state)."""
        blob = {"episodes_started": self.episodes_started, "history": self.history,
                "ep_return": self.ep_return.tolist(), "ep_length": self.ep_length.tolist()}
        atomic_write_bytes(path, json.dumps(blob).encode())

    def load(self, run: Path) -> None:
        state = load_checkpoint(run / LATEST)
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optim.load_state_dict(state["optim"])
        self.value_norm.load_state_dict(state["value_norm"])
        torch.set_rng_state(state["torch_rng"])
        self.iteration_done, self.env_steps = state["iteration"], state["env_steps"]
        extra = json.loads((run / STATE).read_text())
        for e, (seed, actions) in enumerate(extra["history"]):
            env = self.envs[e]
            obs, _ = env.reset(seed=seed)
            if self.teacher is not None:
                self.trackers[e].reset(obs)
            for step_actions in actions:
                obs, *_ = env.step(step_actions)
                if self.teacher is not None:
                    self.trackers[e].update(obs)
            self.obs[e] = obs
            self.history[e] = (seed, [dict(a) for a in actions])
        self.episodes_started = extra["episodes_started"]
        self.ep_return = np.asarray(extra["ep_return"], dtype=np.float64)
        self.ep_length = np.asarray(extra["ep_length"], dtype=np.int64)


class _Refresher:
    """Labels, between iterations, the situations training met that the store lacks: by the very
    teacher the store was made with, appended to the store as new parts (the next run starts with
    them). Until then those steps have no KL term."""

    def __init__(self, store: Dataset, teacher_id: str | None, per_iteration: int, how: str | None = None) -> None:
        from llm4marl.pipeline.label import resolve_teacher_id

        self.store = store
        self.teacher_id = resolve_teacher_id(store, teacher_id)
        self.per_iteration = per_iteration
        self.how = how or store.manifest["teachers"][self.teacher_id].get("aggregate", "last")
        self.pending: dict[str, tuple[int, list[str], list[tuple[str, ...]]]] = {}
        self._teacher = None  # the LLM, loaded at the first refresh
        self.read: set[str] = set()  # label parts brought into the table (all again at the first refresh)

    def missed(self, tracker: SituationTracker) -> None:
        seen, texts, options = self.pending.get(tracker.context_id, (0, list(tracker.texts), list(tracker.options)))
        self.pending[tracker.context_id] = (seen + 1, texts, options)

    def refresh(self, table: dict) -> int:
        """Label the most missed situations, then bring into ``table`` every label part of the
        teacher not read yet: this run's, and those other writers of the store added meanwhile."""
        from llm4marl.pipeline.label import (
            label_contexts,
            read_distributions,
            remember_stored,
            teacher_from_manifest,
            teacher_parts,
        )

        if not self.pending or self.per_iteration <= 0:
            return 0
        ranked = sorted(self.pending.items(), key=lambda kv: (-kv[1][0], kv[0]))[: self.per_iteration]
        self.pending = {}
        if self._teacher is None:
            self._teacher = teacher_from_manifest(self.store, self.teacher_id)
            remember_stored(self.store, self._teacher)
        run = label_contexts(self.store, self._teacher, [(cid, texts, opts) for cid, (_, texts, opts) in ranked])
        new = [p for p in teacher_parts(self.store, self.teacher_id) if p.name not in self.read]
        self.read.update(p.name for p in new)
        table.update(read_distributions(new, self.how))
        return len(run.results)


METRIC_COLUMNS = ("iteration", "env_steps", "episodes", "success_rate", "mean_return", "episode_length",
                  "kl_to_teacher", "teacher_coef", "label_hit_rate", "new_labels", "sps", "policy_loss",
                  "value_loss", "entropy", "approx_kl", "clip_fraction", "eval_success_rate", "eval_mean_return",
                  "eval_episode_length")


def _write_metrics(path: Path, rows: list[dict[str, float]]) -> None:
    table = pa.table({c: pa.array([float(r.get(c, math.nan)) for r in rows], pa.float64()) for c in METRIC_COLUMNS})
    atomic_write_parquet(path, table)


@dataclass
class TrainResult:
    out: Path
    iterations: int
    env_steps: int
    metrics: list[dict[str, float]]
    seconds: float


def train(config: TrainConfig, resume: bool = False,
          on_iteration: Callable[[dict[str, float], int], None] | None = None) -> TrainResult:
    """Run stage three into ``config.out``; with ``resume``, continue the run saved there."""
    started = time.perf_counter()
    out = Path(config.out)
    if resume:
        if not (out / CONFIG).is_file() or not (out / LATEST).is_file():
            raise UserError(f"nothing to resume in {out}: it has no {CONFIG} and {LATEST}.")
        saved = TrainConfig.from_json(json.loads((out / CONFIG).read_text()))
        config = replace(saved, total_steps=max(saved.total_steps, config.total_steps), out=out)
    elif (out / LATEST).exists():
        raise UserError(f"{out} already holds a training run: resume it with --resume {out}, or use another --out.")
    trainer = Trainer(config)  # checks everything before anything is written
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {out} ({e.strerror}).") from None
    rows: list[dict[str, float]] = []
    if resume:
        trainer.load(out)
        rows = pq.read_table(out / METRICS).to_pylist() if (out / METRICS).exists() else []
        rows = rows[: trainer.iteration_done]
    config = trainer.config  # with the labelled dataset's env kwargs
    atomic_write_bytes(out / CONFIG, (json.dumps(config.to_json(), indent=2) + "\n").encode())
    per_iteration = config.num_envs * config.rollout_steps
    total_iterations = math.ceil(config.total_steps / per_iteration)
    best = max((r.get("eval_success_rate", -1.0) for r in rows), default=-1.0)
    best = -1.0 if math.isnan(best) else best
    unlabelled_streak = 0
    while trainer.iteration_done < total_iterations:
        row = trainer.iteration()
        unlabelled_streak = unlabelled_streak + 1 if row["label_hit_rate"] == 0 else 0
        if unlabelled_streak == 1:
            log.warning(
                "iteration %d: no agent-step had a label (label hit rate 0), so the KL term did nothing: the labels "
                "in %s cover none of the situations met here%s.", trainer.iteration_done, config.labels,
                "; missed ones are labelled between iterations" if trainer._refresher is not None else
                " (check that they are of this env, or train with --refresh)")
        if trainer.iteration_done % config.eval_every == 0 or trainer.iteration_done == total_iterations:
            row.update(trainer.evaluate(config.eval_episodes))
        rows.append(row)
        _write_metrics(out / METRICS, rows)
        trainer.save(out / LATEST)
        trainer.save_envs(out / STATE)
        score = row.get("eval_success_rate", math.nan)
        if not math.isnan(score) and score > best:
            best = score
            trainer.save(out / BEST)
        if on_iteration is not None:
            on_iteration(row, total_iterations)
    return TrainResult(out, trainer.iteration_done, trainer.env_steps, rows, time.perf_counter() - started)
