"""lambda_t, the weight of the KL term toward the teacher (``--schedule``), as small pure functions.

- ``linear`` (the paper's): from ``teacher_coef`` at step 0 to 0 at ``anneal_steps`` env steps.
- ``llm4teach`` (LLM4Teach's ``c``): ``teacher_coef`` (10 there) minus 0.005 per iteration, never
  below 0.1, and 0 from iteration 3,000 on.
- ``adaptive`` (ours): ``teacher_coef * clip(1 - R_student / R_teacher, 0, 1)``, where R_teacher is
  the teacher's own mean return, measured once by letting it act alone, and R_student the student's
  mean training return over recent episodes: the teacher's weight falls as the student's return
  reaches the teacher's, and comes back if the student falls behind again. A teacher that earns
  nothing gets no weight. Past ``anneal_steps`` lambda is 0, as with ``linear``. Measured: where
  part of the teacher cannot be imitated (RedBlueDoors: who is nearer the red door) the student
  never reaches its return, so lambda never falls and holds the student at what imitation gives.
- ``plateau`` (ours): lambda halves whenever the KL to the teacher has not fallen by 1 % in 5
  iterations -- the student has taken in what it can -- and is 0 below 1 % of ``teacher_coef``:
  imitation first, then RL alone, at a pace each env sets by itself. Past ``anneal_steps``, 0.
- ``situation`` (ours): the linear anneal, one per situation, started when the student first meets
  it: a labelled step of situation s at env step t weighs ``teacher_coef * linear(t - t_s)``, t_s the
  env step the student first met s (its context and agent) in training. The situations of the start
  are let go as with ``linear``; one that only a better student reaches (an agent holding the key of a
  door already open, late on LockedHallway-4Rooms) gets the teacher's full weight when it first comes.
  The refresh labels new situations while t < ``anneal_steps``, as with ``linear`` (as many labels).
  The KL term is the sum of w KL over every labelled step of the batch divided by their number, and
  the distillation pass's step follows the batch's mean w: equal weights give ``linear``. (Averaged
  over the steps still taught instead, a batch with a few new situations got lambda_0's full pull on
  them, and LockedHallway-4Rooms' students collapsed to a deterministic policy that never succeeds.)
  Measured: worse than both linear anneals there (1 success in 1M on two seeds; the default 85-327 by 500k).
"""

from __future__ import annotations

import math

SCHEDULES = ("linear", "llm4teach", "adaptive", "plateau", "situation")
LLM4TEACH_STEP, LLM4TEACH_FLOOR, LLM4TEACH_OFF = 0.005, 0.1, 3000


def linear(env_steps: int, coef0: float, anneal_steps: int) -> float:
    """lambda_t: linear from ``coef0`` at step 0 to 0 at ``anneal_steps`` (and 0 after)."""
    if anneal_steps <= 0:
        return 0.0
    return coef0 * max(0.0, 1.0 - env_steps / anneal_steps)


def situation(env_steps: int, first_met: int, coef0: float, anneal_steps: int) -> float:
    """The ``situation`` schedule's weight of a situation first met at env step ``first_met``."""
    return linear(env_steps - first_met, coef0, anneal_steps)


def llm4teach(iteration: int, coef0: float) -> float:
    """LLM4Teach's teacher coefficient at ``iteration`` (from 0)."""
    if iteration >= LLM4TEACH_OFF:
        return 0.0
    return max(LLM4TEACH_FLOOR, coef0 - LLM4TEACH_STEP * iteration)


def adaptive(student_return: float, teacher_return: float, coef0: float) -> float:
    """``coef0 * clip(1 - student / teacher, 0, 1)``; 0 for a teacher with no positive return."""
    if not teacher_return > 0:
        return 0.0
    return coef0 * min(1.0, max(0.0, 1.0 - student_return / teacher_return))


class RunningReturn:
    """The student's recent mean training return: an exponential average over iterations, weighted
    by the episodes each finished (an iteration that finished none leaves it as it was)."""

    def __init__(self, episodes: float = 20.0) -> None:
        self.value, self.weight, self.episodes = 0.0, 0.0, episodes

    def update(self, mean_return: float, n: int) -> None:
        if n <= 0:
            return
        keep = max(0.0, 1.0 - n / self.episodes)
        self.weight = keep * self.weight + n
        self.value += (n / self.weight) * (mean_return - self.value)

    def state_dict(self) -> dict[str, float]:
        return {"value": self.value, "weight": self.weight, "episodes": self.episodes}

    def load_state_dict(self, d: dict[str, float]) -> None:
        self.value, self.weight, self.episodes = d["value"], d["weight"], d["episodes"]


class Plateau:
    """The ``plateau`` schedule's state: lambda, the best KL so far, iterations since it improved."""

    def __init__(self, coef0: float, patience: int = 5, factor: float = 0.5, min_improvement: float = 0.01,
                 floor: float = 0.01) -> None:
        self.coef0, self.coef = coef0, coef0
        self.patience, self.factor, self.min_improvement, self.floor = patience, factor, min_improvement, floor
        self.best, self.since = math.inf, 0

    def update(self, kl: float) -> float:
        """Fold in one iteration's KL to the teacher (NaN: no labelled step, no news); lambda next."""
        if self.coef == 0.0 or math.isnan(kl):
            return self.coef
        if kl < self.best * (1.0 - self.min_improvement):
            self.best, self.since = kl, 0
        else:
            self.since += 1
            if self.since >= self.patience:
                self.coef *= self.factor
                self.since = 0
                if self.coef < self.floor * self.coef0:
                    self.coef = 0.0
        return self.coef

    def state_dict(self) -> dict[str, float]:
        return {"coef": self.coef, "best": self.best, "since": self.since}

    def load_state_dict(self, d: dict[str, float]) -> None:
        self.coef, self.best, self.since = d["coef"], d["best"], int(d["since"])
