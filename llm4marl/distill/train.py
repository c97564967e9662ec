"""Stage three, ``train``: MAPPO with a KL term toward the teacher.

    L = L_RL + lambda_t * mean over labelled agent-steps of KL(pi_T || pi_theta)

lambda_t follows ``--schedule`` (distill/schedules.py: linear to 0 at ``anneal_steps`` by default).
One actor shared by the agents (``--actor``: the local view, or the agent's remembered map; see
distill/actors.py), a centralised critic on the env's ``state()`` (+ agent id), GAE, clipped
surrogate and clipped value loss, value normalisation, entropy bonus, gradient clipping,
``num_envs`` envs stepped in turn. ``teacher_coef = 0`` (or no teacher) is plain MAPPO, and on a
single-agent env plain PPO: the baselines are this same code.

Each iteration, read top to bottom in :meth:`Trainer.iteration`: collect ``rollout_steps`` steps of
every env (the teacher's pi_T recorded beside each agent-step), compute advantages, then
``epochs`` passes of ``minibatches`` minibatches of the full loss and, with ``distill_epochs``,
that many actor-only passes of KL alone over the labelled agent-steps (its own optimiser, its step
size scaled by lambda_t / lambda_0). With ``jump_start`` (Jump-Start RL, Uchendu et al. 2023) the
teacher acts for the first h steps of every episode, h shrinking to 0: those agent-steps count as
env steps and train the KL term, not the PPO losses (they are not the student's actions), and an
episode the teacher took part in is left out of the training success and return. Episodes that
hit ``max_steps`` are treated as ended (no bootstrap through a time limit), as in CleanRL.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from llm4marl.datasets.files import atomic_write_bytes, atomic_write_parquet
from llm4marl.datasets.store import Dataset
from llm4marl.distill import schedules
from llm4marl.distill.actors import build_actor, default_actor, observe
from llm4marl.distill.config import TrainConfig, check
from llm4marl.distill.losses import (
    RunningNorm,
    advisor_weights,
    clipped_value_loss,
    gae,
    kl_to_teacher,
    ppo_policy_loss,
)
from llm4marl.distill.networks import N_ACTIONS, Critic, CriticInput, fuse
from llm4marl.distill.rollout import ActorPolicy, play, teacher_policy
from llm4marl.distill.runs import (
    BEST,
    CONFIG,
    LATEST,
    METRICS,
    STATE,
    load_checkpoint,
    read_metrics,
    save_checkpoint,
    training_lock,
)
from llm4marl.distill.teacher import TeacherPolicy, env_of_dataset, load_labels, taught_as, teach_only
from llm4marl.envs import make, resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.collect import episode_seed
from llm4marl.pipeline.situation import SituationTracker

__all__ = ["TrainConfig", "Trainer", "TrainingDiverged", "train"]
log = logging.getLogger(__name__)
TRAIN_EVAL_SEED = 10_000  # training's periodic greedy evaluation (eval uses 20,000 on: never the same episodes)


class TrainingDiverged(UserError):
    pass


def with_dataset_env(config: TrainConfig) -> TrainConfig:
    """``config`` with the env kwargs of its labelled dataset filled in (and checked)."""
    if config.labels is None or (config.teacher_kind != "labels" and not config.avoid_failures
                                 and config.teach_only is None):
        return config
    kwargs = env_of_dataset(Dataset.open(config.labels), config.env, config.env_kwargs)
    return replace(config, env_kwargs=kwargs)


def with_teacher_settings(config: TrainConfig) -> tuple[TrainConfig, dict[tuple[str, int], frozenset[str]] | None]:
    """``config`` with ``teacher_temperature`` resolved (None: AUTO_TEMPERATURE where ``avoid_failures``
    takes an option out of the env's data, else 1), and the vetoes the teacher leaves out (None: no filter)."""
    taught = config.avoid_failures and config.teacher_kind is not None and config.teacher_coef > 0
    # the dataset's env and kwargs are this run's (with_dataset_env)
    vetoes, temperature = taught_as(Dataset.open(config.labels) if taught else None, config.teacher_temperature)
    return replace(config, teacher_temperature=temperature), vetoes


class Trainer:
    """Holds everything that evolves; :meth:`iteration` is one collect-then-update step."""

    def __init__(self, config: TrainConfig) -> None:
        check(config)
        config = with_dataset_env(config)
        self.config = config
        spec = resolve(config.env)
        self.env_id = spec.id
        kind = config.teacher_kind
        table, text_version = None, 1
        if (kind == "labels" or config.teach_only == "labelled") and config.labels is not None:
            table = load_labels(config.labels, spec.id, config.env_kwargs, config.teacher_id, config.aggregate)
            text_version = Dataset.open(config.labels).text_version
        config, vetoes = with_teacher_settings(config)
        if vetoes is not None:
            text_version = Dataset.open(config.labels).text_version
        self.config = config
        where = None
        if config.teach_only is not None and config.labels is not None:
            where, table = teach_only(config.labels, config.teach_only, table), None
            text_version = Dataset.open(config.labels).text_version
        self.teacher = (TeacherPolicy(kind, table, text_version,
                                      config.teacher_temperature, vetoes, config.sharpen_where, where)
                        if kind is not None and config.teacher_coef > 0 else None)
        self._refresher: _Refresher | _Reach | None = None
        if self.teacher is not None and kind == "labels" and config.refresh and config.labels is not None:
            self._refresher = _Refresher(Dataset.open(config.labels), config.teacher_id, config.refresh_contexts,
                                         config.aggregate)
        elif self.teacher is not None and self.teacher.where is not None and config.refresh:
            self._refresher = _Reach(self.teacher.where, config.refresh_contexts)
        torch.set_num_threads(config.threads)  # the bits of every result depend on it (config.py)
        torch.manual_seed(config.seed)
        self.envs = [make(spec.id, **config.env_kwargs) for _ in range(config.num_envs)]
        self.n_agents = len(self.envs[0].possible_agents)
        if config.actor == "auto":  # resolved here, where the env (and the dataset's agent count) is known
            config = self.config = replace(config, actor=default_actor(self.n_agents))
        self.actor_input, self.actor = build_actor(config.actor, self.envs[0], config.hidden, aux=config.advisor > 0)
        self.critic_input = CriticInput(self.envs[0])
        self.critic = Critic(self.critic_input.dim, config.hidden)
        fuse(self.actor, config.fused_input)
        fuse(self.critic, config.fused_input)
        self.optim = torch.optim.Adam([*self.actor.parameters(), *self.critic.parameters()], lr=config.lr,
                                      eps=config.adam_eps)
        self.distill_optim = torch.optim.Adam(self.actor.parameters(), lr=config.lr, eps=config.adam_eps)
        self.recurrent = getattr(self.actor, "recurrent", False)
        if self.recurrent and config.rollout_steps % config.chunk_length:
            raise UserError(f"--rollout-steps ({config.rollout_steps}) must be a multiple of chunk_length "
                            f"({config.chunk_length}) for the recurrent actor.")
        #: the recurrent actor's hidden state of every agent of every env, zeroed at each episode's start
        self.hidden = self.actor.initial(config.num_envs * self.n_agents) if self.recurrent else None
        self.value_norm = RunningNorm()
        self.student_return = schedules.RunningReturn()
        self.plateau = schedules.Plateau(config.teacher_coef)
        self.teacher_return = math.nan  # the teacher acting alone (adaptive schedule), measured at the start
        #: the env step at which the student first met each situation, (context id, agent) (situation schedule)
        self.first_met: dict[tuple[str, int], int] = {}
        chooser = None if self.teacher is None else self.teacher.chooser
        self.trackers = [SituationTracker(env, oracle=chooser, text_version=text_version) for env in self.envs]
        self.episodes_started = 0
        self.env_steps = 0
        self.iteration_done = 0
        self.obs: list[dict] = []
        self.ep_return = np.zeros(config.num_envs)
        self.ep_length = np.zeros(config.num_envs, dtype=np.int64)
        self.jumped = np.zeros(config.num_envs, dtype=bool)  # the teacher acted in the episode (jump start)
        self.finished: list[tuple[float, int, bool, bool]] = []
        #: per env: the current episode's reset seed and actions so far (resuming replays them)
        self.history: list[tuple[int, list[dict[str, int]]]] = [(0, [])] * config.num_envs
        for e in range(config.num_envs):
            self._reset(e)
        if self.teacher is not None and config.schedule == "adaptive":
            self.teacher_return = self._teacher_alone_return()

    # -- envs ---------------------------------------------------------------------------------------
    @property
    def _tracking(self) -> bool:
        """Whether the trackers must follow every step: the actor reads the agents' memory, or the
        teacher may be asked (any step of an adaptive schedule, while lambda > 0 otherwise)."""
        if self.actor_input.needs_memory:
            return True
        if self.teacher is None:
            return False
        return self.config.schedule == "adaptive" or self._coef() > 0 or self._jump_horizon() > 0

    def _reset(self, e: int) -> None:
        seed = episode_seed(self.config.seed, self.episodes_started)
        self.episodes_started += 1
        self.history[e] = (seed, [])
        obs, _ = self.envs[e].reset(seed=seed)
        if e < len(self.obs):
            self.obs[e] = obs
        else:
            self.obs.append(obs)
        if self.teacher is not None or self.actor_input.needs_memory:
            self.trackers[e].reset(obs)
        if self.hidden is not None:
            self.hidden[e * self.n_agents:(e + 1) * self.n_agents] = 0.0
        self.ep_return[e], self.ep_length[e], self.jumped[e] = 0.0, 0, False

    def _inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actor input, critic input and alive mask of every agent of every env: [envs x agents, ...]."""
        n = self.n_agents
        alive = np.zeros((len(self.envs), n), dtype=np.float32)
        for e, env in enumerate(self.envs):
            for name in self.obs[e]:
                alive[e, env.agent_index[name]] = 1.0
        actor_in = observe(self.actor_input, self.envs, self.obs, self.trackers)
        states = np.repeat(np.stack([env.state() for env in self.envs]), n, axis=0)
        critic_in = self.critic_input.encode(states, np.tile(np.arange(n), len(self.envs)))
        return actor_in, critic_in, alive.reshape(-1)

    # -- lambda_t -----------------------------------------------------------------------------------
    def _coef(self) -> float:
        cfg = self.config
        if self.teacher is None:
            return 0.0
        if cfg.schedule == "llm4teach":
            return schedules.llm4teach(self.iteration_done, cfg.teacher_coef)
        if cfg.schedule in ("adaptive", "plateau") and self.env_steps >= cfg.anneal_steps:
            return 0.0
        if cfg.schedule == "adaptive":
            return schedules.adaptive(self.student_return.value, self.teacher_return, cfg.teacher_coef)
        if cfg.schedule == "plateau":
            return self.plateau.coef
        if cfg.schedule == "situation":  # lambda_0, each labelled step weighed by its situation's anneal
            return cfg.teacher_coef
        return schedules.linear(self.env_steps, cfg.teacher_coef, cfg.anneal_steps)

    def _jump_horizon(self) -> int:
        """Jump-Start RL's h: the teacher acts for the first h steps of an episode, h falling
        linearly from ``jump_start`` to 0 at ``anneal_steps``."""
        cfg = self.config
        if self.teacher is None or cfg.jump_start == 0 or self.env_steps >= cfg.anneal_steps:
            return 0
        return math.ceil(cfg.jump_start * (1.0 - self.env_steps / cfg.anneal_steps))

    def _teacher_alone_return(self) -> float:
        """The teacher's mean return acting alone (sampled pi_T) on training's evaluation seeds."""
        assert self.teacher is not None
        counts = [0, 0]
        return play(self.env_id, teacher_policy(self.teacher, False, TRAIN_EVAL_SEED, counts),
                    self.config.eval_episodes, TRAIN_EVAL_SEED, tracker=True,
                    oracle=self.teacher.chooser, text_version=self.teacher.text_version,
                    **self.config.env_kwargs).mean_return

    # -- one iteration ------------------------------------------------------------------------------
    def iteration(self) -> dict[str, float]:
        cfg = self.config
        started = time.perf_counter()
        T, B = cfg.rollout_steps, cfg.num_envs * self.n_agents
        coef, horizon = self._coef(), self._jump_horizon()
        if cfg.anneal_lr:  # CleanRL's: linear to 0 at total_steps (a function of env_steps: resume stays exact)
            for group in self.optim.param_groups:
                group["lr"] = cfg.lr * max(0.0, 1.0 - self.env_steps / cfg.total_steps)
        tracking = self._tracking
        buf_actor = np.zeros((T, B, self.actor_input.dim), np.float32)
        buf_critic = np.zeros((T, B, self.critic_input.dim), np.float32)
        buf = {k: np.zeros((T, B), np.float32) for k in ("act", "logp", "val", "rew", "done", "alive", "has_t")}
        buf["w_t"] = np.ones((T, B), np.float32)  # each labelled step's weight (situation schedule; else 1)
        by_situation = cfg.schedule == "situation"
        weight_sum, weighed = 0.0, 0
        buf["own"] = np.ones((T, B), np.float32)  # 0 where the teacher acted (jump start)
        buf_teacher = np.zeros((T, B, N_ACTIONS), np.float32)
        buf_hidden = torch.zeros(T, B, self.hidden.shape[1]) if self.hidden is not None else None
        hits = asked = 0
        for t in range(T):
            actor_in, critic_in, alive = self._inputs()
            with torch.no_grad():
                if self.hidden is not None:
                    buf_hidden[t] = self.hidden
                    logits, self.hidden = self.actor.step(torch.from_numpy(actor_in), self.hidden)
                else:
                    logits = self.actor(torch.from_numpy(actor_in))
                dist = torch.distributions.Categorical(logits=logits, validate_args=False)
                actions = dist.sample()
                logp = dist.log_prob(actions)
                values = self.value_norm.denormalise(self.critic(torch.from_numpy(critic_in)))
            buf_actor[t], buf_critic[t] = actor_in, critic_in
            buf["act"][t], buf["logp"][t], buf["val"][t], buf["alive"][t] = actions.numpy(), logp.numpy(), \
                values.numpy(), alive
            acts = actions.numpy()
            for e, env in enumerate(self.envs):
                live = list(env.agents)
                lead = self.ep_length[e] < horizon  # the teacher acts (where it has a label)
                if (coef > 0 or lead) and self.teacher is not None:
                    tracker = self.trackers[e]
                    for name in live:
                        i = e * self.n_agents + env.agent_index[name]
                        if by_situation:  # only a situation still taught is asked (and counts in the hit rate)
                            met = self.first_met.setdefault((tracker.context_id, env.agent_index[name]),
                                                            self.env_steps)
                            w = schedules.situation(self.env_steps, met, 1.0, cfg.anneal_steps)
                            weight_sum, weighed = weight_sum + w, weighed + 1
                            buf["w_t"][t, i] = w
                            if w <= 0 and not lead:  # let go: a label counts (weight 0) in the KL's mean
                                buf["has_t"][t, i] = float(self.teacher.has_label(tracker, env.agent_index[name]))
                                continue
                        asked += 1
                        probs = self.teacher.distribution(tracker, env.agent_index[name])
                        if probs is not None:
                            hits += 1
                            buf_teacher[t, i] = probs
                            buf["has_t"][t, i] = 1.0
                            if lead:
                                acts[i] = int(torch.multinomial(torch.from_numpy(probs), 1))
                                buf["act"][t, i], buf["own"][t, i] = acts[i], 0.0
                                self.jumped[e] = True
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
                    self.finished.append((float(self.ep_return[e]), int(self.ep_length[e]), success,
                                          bool(self.jumped[e])))
                    self._reset(e)
                elif tracking:
                    self.trackers[e].update(obs)
            self.env_steps += cfg.num_envs
        _, last_critic, _ = self._inputs()
        with torch.no_grad():
            last_value = self.value_norm.denormalise(self.critic(torch.from_numpy(last_critic)))
        tensors = {k: torch.from_numpy(v) for k, v in buf.items()}
        adv, returns = gae(tensors["rew"], tensors["val"], tensors["done"], last_value, cfg.gamma, cfg.gae_lambda)
        mine = (tensors["alive"] > 0) & (tensors["own"] > 0)
        self.value_norm.update(returns[mine])
        critic = _critic_fit(tensors["val"][mine], returns[mine])
        refreshing = coef > 0 and not (by_situation and self.env_steps > cfg.anneal_steps)  # as many as linear
        new_labels = self._refresher.refresh(self.teacher.table) if self._refresher is not None and refreshing else 0
        stats = self._update(torch.from_numpy(buf_actor), torch.from_numpy(buf_critic), tensors, adv, returns,
                             torch.from_numpy(buf_teacher), coef, buf_hidden)
        self.iteration_done += 1
        teacher_acted = float(1.0 - buf["own"][buf["alive"] > 0].mean()) if horizon > 0 else 0.0
        episodes, self.finished = [ep[:3] for ep in self.finished if not ep[3]], []  # the student's own
        mean_return = float(np.mean([r for r, *_ in episodes])) if episodes else math.nan
        if episodes:
            self.student_return.update(mean_return, len(episodes))
        if coef > 0:
            self.plateau.update(stats["kl_to_teacher"])
        seconds = time.perf_counter() - started
        return {
            "iteration": self.iteration_done, "env_steps": self.env_steps, "episodes": len(episodes),
            "success_rate": float(np.mean([s for *_, s in episodes])) if episodes else math.nan,
            "mean_return": mean_return,
            "episode_length": float(np.mean([n for _, n, _ in episodes])) if episodes else math.nan,
            "teacher_coef": coef * weight_sum / max(weighed, 1) if by_situation else coef,  # situation: the mean
            "jump_start": horizon, "teacher_acted": teacher_acted,
            "label_hit_rate": hits / asked if asked else math.nan,
            "new_labels": new_labels, "sps": T * cfg.num_envs / seconds, "seconds": seconds,
            "teacher_return": self.teacher_return, **critic, **stats,
        }

    def _update(self, actor_in: torch.Tensor, critic_in: torch.Tensor, buf: dict[str, torch.Tensor],
                adv: torch.Tensor, returns: torch.Tensor, teacher: torch.Tensor, coef: float,
                hidden: torch.Tensor | None = None) -> dict[str, float]:
        cfg = self.config
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731 - [T, B, ...] -> [T*B, ...]
        keep = flat(buf["alive"]) > 0
        batch = (_Chunks(self.actor, actor_in, hidden, buf["done"], keep, cfg.chunk_length) if hidden is not None
                 else _Rows(self.actor, flat(actor_in)[keep]))
        critic_in, teacher = flat(critic_in), flat(teacher)
        act, old_logp, old_val = flat(buf["act"]).long(), flat(buf["logp"]), flat(buf["val"])
        has_t, adv, returns, own = flat(buf["has_t"]), flat(adv), flat(returns), flat(buf["own"])
        w_t = flat(buf["w_t"])
        critic_in, teacher, act, old_logp, old_val, adv, returns, has_t, own, w_t = (
            x[keep] for x in (critic_in, teacher, act, old_logp, old_val, adv, returns, has_t, own, w_t))
        # situation schedule: the labelled steps still taught (the others weigh 0 and have no pi_T here)
        taught = has_t * (w_t > 0) if cfg.schedule == "situation" else has_t
        jumped = bool((own == 0).any())  # the teacher acted some steps: the PPO losses skip them
        mine = adv[own > 0] if jumped else adv
        scales = {"adv_std": float(mine.std()) if len(mine) > 1 else math.nan,  # before any scaling
                  "return_std": (self.value_norm.var + 1e-8) ** 0.5}
        if cfg.adv_norm == "batch" and len(mine) > 1:  # (the teacher may have acted every step of the batch)
            adv = (adv - mine.mean()) / (mine.std() + 1e-8)
        elif cfg.adv_norm == "return":  # in units of the return's running std: no batch scaled up on its own
            adv = adv / (self.value_norm.var + 1e-8) ** 0.5
        old_val_n, returns_n = self.value_norm.normalise(old_val), self.value_norm.normalise(returns)
        sums: dict[str, float] = {k: 0.0 for k in ("policy_loss", "value_loss", "entropy", "approx_kl",
                                                  "clip_fraction", "kl_to_teacher", "advisor_weight")}
        count, stopped = 0, False
        params = [*self.actor.parameters(), *self.critic.parameters()]
        advisor = cfg.advisor > 0 and coef > 0
        by_situation = cfg.schedule == "situation"
        for _ in range(cfg.epochs):
            if stopped:
                break
            for minibatch in batch.minibatches(cfg.minibatches):
                if advisor:
                    idx, logp_all, aux_logp = batch.log_probs_with_aux(minibatch)
                    w = advisor_weights(teacher[idx], aux_logp, taught[idx], cfg.advisor)
                else:
                    idx, logp_all = batch.log_probs(minibatch)
                new_logp = logp_all.gather(1, act[idx, None]).squeeze(1)
                weights = 1.0 - w if advisor else None
                if jumped:  # a mean over the student's own steps
                    mine = own[idx]
                    mine = mine * (len(mine) / mine.sum().clamp_min(1.0))
                    weights = mine if weights is None else weights * mine
                policy_loss, approx_kl, clip_frac = ppo_policy_loss(new_logp, old_logp[idx], adv[idx], cfg.clip,
                                                                    weights)
                if cfg.target_kl > 0 and count > 0 and float(approx_kl) > cfg.target_kl:
                    stopped = True  # this batch moved the policy far enough (--target-kl)
                    break
                entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
                values = self.critic(critic_in.index_select(0, idx))  # = critic_in[idx], 3x faster
                if jumped:
                    values, value_idx = values[own[idx] > 0], idx[own[idx] > 0]
                else:
                    value_idx = idx
                value_clip = cfg.clip if cfg.value_clip else None
                value_loss = (clipped_value_loss(values, old_val_n[value_idx], returns_n[value_idx], value_clip,
                                                 cfg.huber_delta) if len(value_idx) else values.sum() * 0.0)
                kl = kl_to_teacher(teacher[idx], logp_all, taught[idx])
                # situation: sum of w KL over every labelled step, taught or not (linear's lambda_t mean KL)
                imitation = kl_to_teacher(teacher[idx], logp_all, has_t[idx], w_t[idx]) if by_situation else kl
                if advisor:  # the main head imitates where the auxiliary one can; the auxiliary always
                    mine_w = w * w_t[idx] if by_situation else w
                    imitation = (kl_to_teacher(teacher[idx], logp_all, has_t[idx], mine_w)
                                 + kl_to_teacher(teacher[idx], aux_logp, taught[idx]))
                    sums["advisor_weight"] += float(w.sum() / taught[idx].sum().clamp_min(1.0))
                loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy + coef * imitation
                self._step(self.optim, loss, params)
                for k, v in (("policy_loss", policy_loss), ("value_loss", value_loss), ("entropy", entropy),
                             ("approx_kl", approx_kl), ("clip_fraction", clip_frac), ("kl_to_teacher", kl)):
                    sums[k] += float(v.detach())
                count += 1
        out = {k: v / count for k, v in sums.items()}
        out["ppo_steps"] = float(count)
        out.update(scales)
        if not taught.any():
            out["kl_to_teacher"] = math.nan
        if not (advisor and taught.any()):
            out["advisor_weight"] = math.nan
        out["kl_after_distill"] = math.nan
        if cfg.distill_epochs > 0 and coef > 0 and taught.any():
            weights = w_t * has_t if by_situation else None
            out["kl_after_distill"] = self._distill(batch, teacher, taught, coef, weights, int(has_t.sum()))
        return out

    def _distill(self, batch: _Rows | _Chunks, teacher: torch.Tensor, has_t: torch.Tensor, coef: float,
                 weights: torch.Tensor | None = None, labelled_steps: int = 0) -> float:
        """Actor-only passes of KL(pi_T || pi_theta) over the labelled agent-steps; the step size
        follows lambda_t / lambda_0. With ``weights`` (the situation schedule's, 0 on the labelled steps
        let go: ``has_t`` then marks the others), the step size also follows the weights' mean over
        every labelled step (``labelled_steps`` of them) and each pass is the weighted mean of the
        KL -- so equal weights w give linear's lambda_0 w. Returns the (unweighted) KL over
        ``has_t``'s steps after the last pass."""
        cfg = self.config
        scale = min(1.0, coef / cfg.teacher_coef)
        if weights is not None:
            scale *= float(weights.sum()) / max(labelled_steps, 1)
        for group in self.distill_optim.param_groups:
            group["lr"] = cfg.lr * scale
        params = list(self.actor.parameters())
        labelled = torch.nonzero(has_t > 0).squeeze(1)
        for _ in range(cfg.distill_epochs):
            for minibatch in batch.minibatches(cfg.distill_minibatches, labelled):
                if cfg.advisor > 0:
                    idx, logp_all, aux_logp = batch.log_probs_with_aux(minibatch)
                    mask = has_t[idx] if weights is None else weights[idx]  # weights: a weighted mean
                    w = advisor_weights(teacher[idx], aux_logp, has_t[idx], cfg.advisor)
                    loss = (kl_to_teacher(teacher[idx], logp_all, mask, w)
                            + kl_to_teacher(teacher[idx], aux_logp, mask))
                else:
                    idx, logp_all = batch.log_probs(minibatch)
                    loss = kl_to_teacher(teacher[idx], logp_all, has_t[idx] if weights is None else weights[idx])
                self._step(self.distill_optim, loss, params)
        with torch.no_grad():
            kl, n = 0.0, 0
            for minibatch in batch.minibatches(1, labelled):
                idx, logp_all = batch.log_probs(minibatch)
                kl += float(kl_to_teacher(teacher[idx], logp_all, has_t[idx])) * float(has_t[idx].sum())
                n += int(has_t[idx].sum())
            return kl / n

    def _step(self, optim: torch.optim.Optimizer, loss: torch.Tensor, params: list[torch.nn.Parameter]) -> None:
        if not torch.isfinite(loss):
            raise TrainingDiverged(
                f"the loss became {loss.item()} at iteration {self.iteration_done + 1}; training stopped. "
                f"The last good checkpoint is {self.config.out / LATEST}; lower --lr or --teacher-coef.")
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, self.config.max_grad_norm)
        optim.step()

    # -- evaluation ---------------------------------------------------------------------------------
    def evaluate(self, episodes: int, greedy: bool = True, seed_base: int = TRAIN_EVAL_SEED) -> dict[str, float]:
        """Fixed seeds, fresh envs; the training state is untouched."""
        successes, ret, length, _ = play(self.env_id, ActorPolicy(self.actor, self.actor_input, greedy, seed_base),
                                         episodes, seed_base, tracker=self.actor_input.needs_memory,
                                         **self.config.env_kwargs)
        return {"eval_success_rate": successes / episodes, "eval_mean_return": ret, "eval_episode_length": length}

    # -- checkpoints --------------------------------------------------------------------------------
    def save(self, path: Path) -> None:
        state = {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(), "optim": self.optim.state_dict(),
            "distill_optim": self.distill_optim.state_dict(), "value_norm": self.value_norm.state_dict(),
            "student_return": self.student_return.state_dict(), "teacher_return": self.teacher_return,
            "plateau": self.plateau.state_dict(),
            "first_met": [[c, a, t] for (c, a), t in self.first_met.items()],
            "torch_rng": torch.get_rng_state(), "iteration": self.iteration_done, "env_steps": self.env_steps,
            "actor_hidden": self.hidden,
            "config": self.config.to_json(),
        }
        if isinstance(self._refresher, _Reach):
            state["reached"] = [list(pair) for pair in self._refresher.reached]
        save_checkpoint(path, state)

    def save_envs(self, path: Path) -> None:
        """What resuming needs besides the networks: each env's episode so far (its reset seed and
        actions: the envs are deterministic, so replaying them restores the exact state)."""
        blob = {"episodes_started": self.episodes_started, "history": self.history,
                "ep_return": self.ep_return.tolist(), "ep_length": self.ep_length.tolist(),
                "jumped": self.jumped.tolist()}
        atomic_write_bytes(path, json.dumps(blob).encode())

    def load(self, run: Path) -> None:
        state = load_checkpoint(run / LATEST)
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optim.load_state_dict(state["optim"])
        if "distill_optim" in state:  # checkpoints of earlier versions have none (nor a distillation pass)
            self.distill_optim.load_state_dict(state["distill_optim"])
            self.student_return.load_state_dict(state["student_return"])
            self.teacher_return = state["teacher_return"]
            self.plateau.load_state_dict(state["plateau"])
        self.first_met = {(c, int(a)): int(t) for c, a, t in state.get("first_met", [])}
        self.value_norm.load_state_dict(state["value_norm"])
        if self.hidden is not None:
            self.hidden = state["actor_hidden"]
        torch.set_rng_state(state["torch_rng"])
        self.iteration_done, self.env_steps = state["iteration"], state["env_steps"]
        if isinstance(self._refresher, _Reach):
            self._refresher.restore(state.get("reached", []))
        extra = json.loads((run / STATE).read_text())
        follow = self.teacher is not None or self.actor_input.needs_memory
        for e, (seed, actions) in enumerate(extra["history"]):
            env = self.envs[e]
            obs, _ = env.reset(seed=seed)
            if follow:
                self.trackers[e].reset(obs)
            for step_actions in actions:
                obs, *_ = env.step(step_actions)
                if follow:
                    self.trackers[e].update(obs)
            self.obs[e] = obs
            self.history[e] = (seed, [dict(a) for a in actions])
        self.episodes_started = extra["episodes_started"]
        self.ep_return = np.asarray(extra["ep_return"], dtype=np.float64)
        self.ep_length = np.asarray(extra["ep_length"], dtype=np.int64)
        self.jumped = np.asarray(extra.get("jumped", [False] * len(self.envs)), dtype=bool)


class _Rows:
    """A feed-forward actor's minibatches: any set of (alive) agent-steps, ``x`` their inputs."""

    def __init__(self, actor: torch.nn.Module, x: torch.Tensor) -> None:
        self.actor, self.x = actor, x

    def minibatches(self, k: int, among: torch.Tensor | None = None) -> list[torch.Tensor]:
        """``k`` random minibatches of the agent-steps (of ``among``, if given)."""
        order = torch.randperm(len(self.x)) if among is None else among[torch.randperm(len(among))]
        return list(order.chunk(k))

    def log_probs(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return idx, torch.log_softmax(self.actor(self.x.index_select(0, idx)), -1)

    def log_probs_with_aux(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits, aux = self.actor.with_aux(self.x.index_select(0, idx))
        return idx, torch.log_softmax(logits, -1), torch.log_softmax(aux, -1)


class _Chunks:
    """A recurrent actor's minibatches, as rMAPPO trains them: chunks of ``length`` consecutive
    steps of one agent, each replayed from the hidden state stored at its start (zeroed where an
    episode begins inside it). Agent-steps are numbered as the alive ones of [T, B] flattened."""

    def __init__(self, actor: torch.nn.Module, x: torch.Tensor, hidden: torch.Tensor, done: torch.Tensor,
                 keep: torch.Tensor, length: int) -> None:
        T, B = x.shape[:2]
        self.actor, self.length = actor, length
        position = torch.cumsum(keep.long(), 0) - 1              # index among the alive agent-steps
        position = torch.where(keep, position, -1).reshape(T, B)
        starts = torch.cat([torch.zeros(1, B), done[:-1]])       # an episode begins after a done
        # Chunk c = (i, b) holds steps i*L .. i*L+L-1 of agent-column b: laid out once as [L, chunks, ...],
        # so a minibatch is one index along dim 1.
        by_chunk = lambda v: v.reshape(T // length, length, B, *v.shape[2:]).transpose(0, 1).reshape(  # noqa: E731
            length, (T // length) * B, *v.shape[2:])
        self.x, self.starts, self.position = by_chunk(x), by_chunk(starts), by_chunk(position)
        self.keep = self.position >= 0
        self.hidden = hidden[::length].reshape(-1, hidden.shape[-1])  # at each chunk's first step

    def minibatches(self, k: int, among: torch.Tensor | None = None) -> list[torch.Tensor]:
        """``k`` random sets of chunks (those holding any agent-step of ``among``, if given)."""
        chunks = torch.arange(self.x.shape[1])
        if among is not None:
            wanted = torch.zeros(int(self.keep.sum()), dtype=torch.bool)
            wanted[among] = True
            steps = self.position                                 # [L, C]
            hit = ((steps >= 0) & wanted[steps.clamp_min(0)]).any(0)
            chunks = chunks[hit]
        return list(chunks[torch.randperm(len(chunks))].chunk(k))

    def log_probs(self, chunks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.actor.sequence(*self._inputs(chunks))
        alive = self.keep[:, chunks]
        return self.position[:, chunks][alive], torch.log_softmax(logits[alive], -1)

    def log_probs_with_aux(self, chunks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits, aux = self.actor.sequence_with_aux(*self._inputs(chunks))
        alive = self.keep[:, chunks]
        return self.position[:, chunks][alive], torch.log_softmax(logits[alive], -1), torch.log_softmax(aux[alive], -1)

    def _inputs(self, chunks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # index_select: the same copy as x[:, chunks], 5x faster on CPU
        return self.x.index_select(1, chunks), self.hidden.index_select(0, chunks), self.starts.index_select(1, chunks)


class _Misses:
    """The situations an iteration met without a teacher there, counted in agent-steps; :meth:`take`
    hands over the ``per_iteration`` most missed (ties by context id) and forgets the rest."""

    def __init__(self, per_iteration: int) -> None:
        self.per_iteration = per_iteration
        self.pending: dict[str, tuple[int, list[str], list[tuple[str, ...]]]] = {}

    def missed(self, tracker: SituationTracker) -> None:
        seen, texts, options = self.pending.get(tracker.context_id, (0, list(tracker.texts), list(tracker.options)))
        self.pending[tracker.context_id] = (seen + 1, texts, options)

    def take(self) -> list[tuple[str, list[str], list[tuple[str, ...]]]]:
        if self.per_iteration <= 0:
            return []
        ranked = sorted(self.pending.items(), key=lambda kv: (-kv[1][0], kv[0]))[: self.per_iteration]
        self.pending = {}
        return [(cid, texts, options) for cid, (_, texts, options) in ranked]


class _Reach(_Misses):
    """A refresh's reach for a control kept to some situations (``--teach-only`` with ``--refresh``): the
    situations a refresh would label -- the same ones, as many per iteration -- join those the control
    teaches, at no cost. With a perfect teacher's choices it sizes what an LLM refresh has to cover."""

    def __init__(self, where: set[tuple[str, int]], per_iteration: int) -> None:
        super().__init__(per_iteration)
        self.where = where
        self.reached: list[tuple[str, int]] = []  # (context, agent), in the order they joined (checkpointed)

    def refresh(self, table: dict) -> int:
        taken = self.take()
        for cid, texts, _ in taken:
            pairs = [(cid, a) for a in range(len(texts))]
            self.where.update(pairs)
            self.reached.extend(pairs)
        return len(taken)

    def restore(self, reached: list) -> None:
        """Resume: the situations reached before."""
        self.reached = [(str(cid), int(a)) for cid, a in reached]
        self.where.update(self.reached)


class _Refresher(_Misses):
    """Labels, between iterations, the situations training met that the store lacks: by the very
    teacher the store was made with, appended to the store as new parts (the next run starts with
    them). Until then those steps have no KL term."""

    def __init__(self, store: Dataset, teacher_id: str | None, per_iteration: int, how: str | None = None) -> None:
        from llm4marl.pipeline.label import resolve_teacher_id

        super().__init__(per_iteration)
        self.store = store
        self.teacher_id = resolve_teacher_id(store, teacher_id)
        self.how = how or store.manifest["teachers"][self.teacher_id].get("aggregate", "last")
        self._teacher = None  # the LLM, loaded at the first refresh
        self.read: set[str] = set()  # label parts brought into the table (all again at the first refresh)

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

        taken = self.take()
        if not taken:
            return 0
        if self._teacher is None:
            self._teacher = teacher_from_manifest(self.store, self.teacher_id)
            remember_stored(self.store, self._teacher)
        run = label_contexts(self.store, self._teacher, taken)
        new = [p for p in teacher_parts(self.store, self.teacher_id) if p.name not in self.read]
        self.read.update(p.name for p in new)
        table.update(read_distributions(new, self.how))
        return len(run.results)


def _critic_fit(values: torch.Tensor, returns: torch.Tensor) -> dict[str, float]:
    """How well the critic's values (at rollout) fit the batch's return targets: their means and
    CleanRL's explained variance, 1 - Var(returns - values) / Var(returns)."""
    if returns.numel() < 2:
        return {"value_mean": math.nan, "return_mean": math.nan, "explained_variance": math.nan}
    var = float(returns.var())
    return {"value_mean": float(values.mean()), "return_mean": float(returns.mean()),
            "explained_variance": 1.0 - float((returns - values).var()) / var if var > 0 else math.nan}


METRIC_COLUMNS = ("iteration", "env_steps", "episodes", "success_rate", "mean_return", "episode_length",
                  "value_mean", "return_mean", "explained_variance", "kl_to_teacher", "kl_after_distill",
                  "advisor_weight", "teacher_coef", "jump_start",
                  "teacher_acted", "teacher_return",
                  "label_hit_rate", "new_labels", "sps", "seconds", "policy_loss", "value_loss", "entropy", "approx_kl",
                  "clip_fraction", "ppo_steps", "adv_std", "return_std", "eval_success_rate", "eval_mean_return",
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
    with training_lock(out):
        if not resume and (out / LATEST).exists():  # another trainer began and ended here meanwhile
            raise UserError(f"{out} already holds a training run: resume it with --resume {out}, "
                            "or use another --out.")
        rows = _train_loop(trainer, out, resume, on_iteration)
    return TrainResult(out, trainer.iteration_done, trainer.env_steps, rows, time.perf_counter() - started)


def _train_loop(trainer: Trainer, out: Path, resume: bool,
                on_iteration: Callable[[dict[str, float], int], None] | None) -> list[dict[str, float]]:
    """Train ``trainer`` into ``out`` (held by this process) up to its budget; the metrics rows."""
    rows: list[dict[str, float]] = []
    if resume:
        trainer.load(out)
        rows = read_metrics(out)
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
        if unlabelled_streak == 1 and config.teach_only is not None:
            log.warning("iteration %d: no agent-step was in the situations --teach-only %s keeps the teacher to, so "
                        "the KL term did nothing.", trainer.iteration_done, config.teach_only)
        elif unlabelled_streak == 1:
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
    return rows
