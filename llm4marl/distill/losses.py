"""The math of MAPPO distilled from a teacher, as small pure functions (each unit-tested).

Shapes: time-major rollouts, ``[T, B]`` where B = envs x agents.
"""

from __future__ import annotations

import torch


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_value: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation (Schulman et al. 2016).

    ``rewards[t]``, ``dones[t]`` follow the action at step t (``dones[t] = 1`` if the episode ended
    there, so nothing after it is bootstrapped); ``values[t]`` is V(s_t); ``last_value`` is V of the
    state after the last step. Returns (advantages, returns = advantages + values)."""
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(steps)):
        next_value = last_value if t == steps - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * alive - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages, advantages + values


def ppo_policy_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, clip: float,
                    weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clipped surrogate, to minimise: -mean(min(r A, clip(r, 1-e, 1+e) A)), each agent-step
    weighted by ``weights`` if given (ADVISOR's 1 - w).
    Returns (loss, approx KL(old || new) = mean((r - 1) - log r), clip fraction)."""
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    unclipped = ratio * advantages
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages
    surrogate = torch.min(unclipped, clipped)
    loss = -(surrogate if weights is None else surrogate * weights).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
    return loss, approx_kl, clip_fraction


def huber(x: torch.Tensor, delta: float) -> torch.Tensor:
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def clipped_value_loss(values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float | None,
                       huber_delta: float | None = None) -> torch.Tensor:
    """MAPPO's value loss: the worse of the unclipped and the clipped (around the old value) error,
    squared or Huber, averaged; ``clip`` None: the unclipped error alone."""
    loss = (lambda e: 0.5 * e.pow(2)) if huber_delta is None else (lambda e: huber(e, huber_delta))
    if clip is None:
        return loss(returns - values).mean()
    clipped = old_values + (values - old_values).clamp(-clip, clip)
    return torch.max(loss(returns - values), loss(returns - clipped)).mean()


def kl_per_step(teacher_probs: torch.Tensor, student_logp: torch.Tensor) -> torch.Tensor:
    """KL(pi_T || pi_theta) of each agent-step: [N, actions] twice -> [N]."""
    safe = teacher_probs.clamp_min(1e-12)
    return (teacher_probs * (safe.log() - student_logp)).sum(-1)


def kl_to_teacher(teacher_probs: torch.Tensor, student_logp: torch.Tensor, mask: torch.Tensor,
                  weights: torch.Tensor | None = None) -> torch.Tensor:
    """KL(pi_T || pi_theta) averaged over the agent-steps that have a teacher (``mask`` 1), never a
    sum: the balance with the RL loss must not depend on batch size. 0 when no step has a teacher.
    With ``weights`` (ADVISOR's w), each step's KL is weighted, the mean still over the masked steps.

    ``teacher_probs``, ``student_logp``: [N, actions]; ``mask``, ``weights``: [N]."""
    per_step = kl_per_step(teacher_probs, student_logp) * mask
    if weights is not None:
        per_step = per_step * weights
    return per_step.sum() / mask.sum().clamp_min(1.0)


def advisor_weights(teacher_probs: torch.Tensor, aux_logp: torch.Tensor, mask: torch.Tensor,
                    alpha: float) -> torch.Tensor:
    """ADVISOR's per-step imitation weight (Weihs et al. 2021, "Bridging the Imitation Gap by
    Adaptive Insubordination"): w = exp(-alpha KL(pi_T || pi_aux)), pi_aux an auxiliary head
    trained by imitation alone. Where even it cannot follow the teacher -- the teacher acts on what
    the student does not see -- w is small and RL decides. No gradient; 0 where ``mask`` is 0."""
    with torch.no_grad():
        return torch.exp(-alpha * kl_per_step(teacher_probs, aux_logp)) * mask


class RunningNorm:
    """Running mean and variance of value targets (MAPPO's value normalisation)."""

    def __init__(self, eps: float = 1e-5) -> None:
        self.mean, self.var, self.count, self.eps = 0.0, 1.0, eps, eps

    def update(self, x: torch.Tensor) -> None:
        x = x.detach().double().flatten()
        n = x.numel()
        if n == 0:
            return
        mean, var = float(x.mean()), float(x.var(unbiased=False))
        total = self.count + n
        delta = mean - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + var * n + delta * delta * self.count * n / total) / total
        self.count = total

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / (self.var + 1e-8) ** 0.5

    def denormalise(self, x: torch.Tensor) -> torch.Tensor:
        return x * (self.var + 1e-8) ** 0.5 + self.mean

    def state_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, d: dict[str, float]) -> None:
        self.mean, self.var, self.count = d["mean"], d["var"], d["count"]
