"""The settings of one training run (``llm4marl train``): one frozen dataclass, saved as the run's
config.json. Every default names its source."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from llm4marl.distill.actors import ACTORS
from llm4marl.distill.schedules import SCHEDULES
from llm4marl.distill.teacher import SHARPEN_WHERE, parse_teach_only, parse_teacher
from llm4marl.envs import resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.teacher import AGGREGATES


@dataclass(frozen=True)
class TrainConfig:
    """Every default with its source: [M] the MAPPO reference (marlbenchmark/on-policy, NOTES.md),
    [P] our CPU pilot (NOTES.md), [L] LLM4Teach, [O] our choice, [S] chosen by the student
    measurements (docs/results.md, "The student")."""

    env: str
    out: Path
    labels: Path | None = None        # a labelled dataset of the same env (stage two)
    teacher: str | None = None        # labels | uniform | oracle | oracle:P; default: labels with --labels
    teacher_coef: float = 1.0         # lambda_0 [O]: KL and policy loss are both O(1) means
    teacher_temperature: float | None = None  # the teacher's option probabilities ** (1/T), renormalised; <1
    #                                   sharpens; None: 0.25 (AUTO_TEMPERATURE) where avoid_failures took an option
    #                                   out of the env's data, else 1 (resolved by Trainer, recorded) [S]
    avoid_failures: bool | None = None  # drop options that ended --labels' exploratory episodes in failure there;
    #                                   None: on for the LLM's labels, off for the controls (uniform, oracle) [S]
    teach_only: str | None = None     # a control (uniform, oracle...) teaches only in: "labelled", the situations
    #                                   --labels has labels for (the LLM's coverage, the control's choices);
    #                                   "visited:N", --labels' N most visited situations; None: everywhere [O]
    sharpen_where: str = "everywhere" # where teacher_temperature acts: everywhere | failing-envs (all of an env
    #                                   where avoid_failures took something out) | failing-situations [O]
    anneal_steps: int | None = None   # env steps over which lambda decays to 0; None: a tenth of total_steps [S]
    total_steps: int = 500_000        # env steps [O]
    num_envs: int = 16                # [P]
    rollout_steps: int = 128          # per env per iteration [P]
    epochs: int = 5                   # [O] (MAPPO uses 15 for hard tasks; 5 keeps CPU iterations short)
    minibatches: int = 1              # [M] (4: multi-agent tasks learn faster per env step, DoorKey ends less
    #                                   stable; docs/results.md, "The student")
    lr: float = 5e-4                  # [M]
    anneal_lr: bool = False           # the PPO step size linear from lr to 0 at total_steps (CleanRL's default) [O]
    adam_eps: float = 1e-5            # [M]
    gamma: float = 0.99               # [M]
    gae_lambda: float = 0.95          # [M]
    clip: float = 0.2                 # [M] (and the value's, with value_clip)
    target_kl: float = 0.0            # stop a batch's PPO epochs before the gradient step whose minibatch is
    #                                   further than this from the rollout policy (approx. KL; SB3's and
    #                                   CleanRL's --target-kl); 0: off [O]
    entropy_coef: float = 0.0         # [S] (MAPPO: 0.01; the bonus pulls away from a teacher, and buys
    #                                   plain MAPPO nothing measurable with the recurrent actor)
    value_coef: float = 1.0           # [M]
    adv_norm: str = "off"             # off: advantages as GAE gives them [S]; batch: to zero mean, unit std per
    #                                   batch ([M], the default until 2026-12-19); return: divided by the running
    #                                   std of the return (the value normaliser's), so a batch whose rewards have
    #                                   vanished is not scaled up (True / False, as config.json held: batch / off)
    value_clip: bool = False          # the plain Huber loss (SB3's default), the critic free to follow a falling
    #                                   return [S]; on: the value clipped around the rollout's by ``clip`` [M]
    max_grad_norm: float = 10.0       # [M]
    huber_delta: float = 10.0         # [M]
    hidden: int = 128                 # [S] (MAPPO: 64)
    actor: str = "auto"               # gru (local view, MLP, GRU) | gru-visits (+ earlier visits of here, 0-3+)
    #                                   | gru-visits-log (+ that count uncapped, log scale) | view
    #                                   (MLP alone) | map (remembered map, CNN) | auto: gru-visits with one agent,
    #                                   gru with more (actors.default_actor); recorded resolved [S]
    chunk_length: int = 8             # recurrent actor: steps per training chunk ([M] rMAPPO: 10; 8 divides 128)
    distill_epochs: int = 10          # extra actor-only passes over the batch's labelled steps, loss lambda*KL [S]
    distill_minibatches: int = 4      # minibatches of each of those passes [O]
    advisor: float = 0.0              # ADVISOR's alpha: each labelled step's KL weighted by w = exp(-alpha KL(pi_T ||
    #                                   pi_aux)), its RL loss by 1 - w (pi_aux: an imitation-only head); 0: off [O]
    jump_start: int = 0               # Jump-Start RL: the teacher acts for the first H steps of every episode, H
    #                                   shrinking linearly to 0 at anneal_steps; its steps train the KL term only [O]
    schedule: str = "linear"          # lambda_t: linear | llm4teach | adaptive | plateau | situation (schedules.py) [O]
    seed: int = 0
    threads: int | None = None        # torch threads; None: torch's default (the cores). Float sums, so every
    #                                   figure, depend on it: recorded resolved, a resumed run keeps it [O]
    fused_input: bool = True          # each network's LayerNorm + first Linear as one product (networks.NormFirst):
    #                                   the same function, other float rounding; off reproduces runs made before
    #                                   2026-12-20 to the digit (config.json's of then load with it off) [P]
    eval_every: int = 10              # iterations between greedy evaluations [O]
    eval_episodes: int = 20           # fixed seeds [O]
    teacher_id: str | None = None     # which teacher of the labelled dataset (when it holds several)
    aggregate: str | None = None      # its debate rounds: last | mean | first (= no debate); None: the label run's
    refresh: bool = True              # label situations the store lacks, with the store's own teacher; for a
    #                                   teach_only control: let those a refresh would label join its reach
    refresh_contexts: int = 16        # new situations labelled per iteration at most (most visited first) [O]
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    label: str | None = None          # the group this run belongs to in reports (default: algorithm + teacher)

    def __post_init__(self) -> None:
        if isinstance(self.adv_norm, bool):  # a config.json (or TOML) of when it was on / off
            object.__setattr__(self, "adv_norm", "batch" if self.adv_norm else "off")
        if self.avoid_failures is None:  # resolved, like anneal_steps: config.json says what the run did
            object.__setattr__(self, "avoid_failures", self.teacher_kind == "labels" and self.labels is not None
                               and self.teacher_coef > 0)
        if self.anneal_steps is None:  # recorded resolved in config.json, so a resumed run keeps it
            object.__setattr__(self, "anneal_steps", self.total_steps // 10)
        if self.threads is None:
            import torch

            object.__setattr__(self, "threads", torch.get_num_threads())

    @property
    def group(self) -> str:
        """``label`` or, by default, e.g. "MAPPO", "MAPPO+labels", "PPO+uniform" (PPO: one agent)."""
        if self.label:
            return self.label
        algo = "PPO" if self.n_agents == 1 else "MAPPO"
        kind = self.teacher_kind
        return algo if kind is None or self.teacher_coef == 0 else f"{algo}+{kind}"

    @property
    def n_agents(self) -> int:
        """The env's agents: ``env_kwargs``' ``agents``, else the registry's default."""
        return self.env_kwargs.get("agents", resolve(self.env).defaults.get("agents", 1))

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
        """A saved run's config (its config.json); settings it predates get the value it ran with."""
        known = {f.name for f in fields(cls)}
        if d.get("only_labelled"):  # its name for a few hours of 2026-12-22
            d = {**d, "teach_only": "labelled"}
        d = {**_ADDED_LATER, **{k: v for k, v in d.items() if k in known}}
        d["out"] = Path(d["out"])
        d["labels"] = None if d.get("labels") is None else Path(d["labels"])
        return cls(**d)


#: How each batch's advantages are scaled (``--adv-norm``).
ADV_NORMS = ("batch", "return", "off")

#: Settings a config.json written before they existed lacks, with the value such a run had (not today's
#: default: an old run must load as what it was).
_ADDED_LATER: dict[str, Any] = {"actor": "view", "distill_epochs": 0, "adv_norm": "batch", "value_clip": True,
                                "fused_input": False, "avoid_failures": False,
                                "teacher_temperature": 1.0, "sharpen_where": "everywhere"}


def check(config: TrainConfig) -> None:
    """Refuse settings that cannot work, with one line each."""
    for name in ("total_steps", "num_envs", "rollout_steps", "epochs", "minibatches", "distill_minibatches",
                 "chunk_length"):
        if getattr(config, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1.")
    if config.threads is not None and config.threads < 1:
        raise UserError("--threads must be at least 1.")
    if config.target_kl < 0:
        raise UserError("--target-kl must be >= 0; 0 turns it off.")
    if config.distill_epochs < 0:
        raise UserError("--distill-epochs must be >= 0.")
    if config.actor not in (*ACTORS, "auto"):
        raise UserError(f"unknown --actor {config.actor!r}; choose auto, {', '.join(ACTORS)}.")
    if config.adv_norm not in ADV_NORMS:
        raise UserError(f"unknown --adv-norm {config.adv_norm!r}; choose {', '.join(ADV_NORMS)}.")
    if config.schedule not in SCHEDULES:
        raise UserError(f"unknown --schedule {config.schedule!r}; choose {', '.join(SCHEDULES)}.")
    if config.advisor < 0:
        raise UserError("--advisor (ADVISOR's alpha) must be >= 0; 0 turns it off.")
    if config.jump_start < 0:
        raise UserError("--jump-start (steps the teacher acts at each episode's start) must be >= 0; 0 turns it off.")
    if config.jump_start > 0 and (config.teacher_kind is None or config.teacher_coef == 0):
        raise UserError("--jump-start needs a teacher to act: give --labels or --teacher, and --teacher-coef > 0.")
    if config.teacher_temperature is not None and not config.teacher_temperature > 0:
        raise UserError("--teacher-temperature must be > 0 (1: the teacher as labelled; below 1 sharpens it).")
    if config.sharpen_where not in SHARPEN_WHERE:
        raise UserError(f"unknown --sharpen-where {config.sharpen_where!r}; choose {', '.join(SHARPEN_WHERE)}.")
    if config.sharpen_where != "everywhere" and not config.avoid_failures:
        raise UserError(f"--sharpen-where {config.sharpen_where} sharpens where --avoid-failures took options out: "
                        "add --avoid-failures (and --labels DATA).")
    if config.avoid_failures and config.labels is None:
        raise UserError("--avoid-failures learns which options fail from a dataset's exploratory episodes: give "
                        "--labels DATA (with --teacher uniform or oracle too, the dataset is read for that alone).")
    if config.teach_only is not None:
        parse_teach_only(config.teach_only)
        if config.labels is None or config.teacher_kind in (None, "labels"):
            raise UserError("--teach-only keeps a control (--teacher uniform, oracle, oracle-local...) to situations "
                            "of --labels DATA: give both (the LLM's labels teach only where they are anyway).")
    if config.teacher_coef < 0:
        raise UserError("--teacher-coef must be >= 0.")
    if config.refresh_contexts < 0:
        raise UserError(f"--refresh-contexts must be >= 0 (0: none labelled), not {config.refresh_contexts}.")
    if config.teacher is not None:
        parse_teacher(config.teacher)
    if config.aggregate is not None and config.aggregate not in AGGREGATES:
        raise UserError(f"unknown aggregate {config.aggregate!r}; choose {', '.join(AGGREGATES)}.")
