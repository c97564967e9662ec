"""The paper's metrics and ours, as pure functions of a learning curve.

A learning curve is ``x`` (env steps, increasing) and ``y`` (a performance measure at those steps:
mean training return for the AULC, success rate for the steps-to-level figures).

Normalised AULC, as the paper (section 4) defines it::

    AULC        = sum_{i=1}^{n-1} (x_{i+1} - x_i) (y_i + y_{i+1}) / 2        (the trapezoid rule)
    AULC_max    = sum_{i=0}^{n-1} max_reward (y_{i+1} - y_i)                 (as printed)
    normalised  = AULC / AULC_max

The printed ``AULC_max`` sums differences of ``y``, which telescopes to ``max_reward (y_n - y_0)``:
not a maximum at all, and zero or negative for a flat or falling curve. We read it as a typo for
``x``: ``AULC_max = max_reward (x_n - x_1)``, the area of a curve that earns the best return from the
first step, so the normalised AULC lies in [0, 1] for returns in [0, max_reward] and does not
depend on the unit of ``x``. (DESIGN.md reads it the same way.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def _curve(x: Sequence[float], y: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Drop points whose y is NaN (iterations where no episode ended); x must increase."""
    xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"x and y must be 1-d of the same length, got {xa.shape} and {ya.shape}")
    keep = ~np.isnan(ya)
    xa, ya = xa[keep], ya[keep]
    if np.any(np.diff(xa) <= 0):
        raise ValueError("x must be strictly increasing")
    return xa, ya


def aulc(x: Sequence[float], y: Sequence[float]) -> float:
    """Area under the learning curve by the trapezoid rule (0 for fewer than 2 points)."""
    xa, ya = _curve(x, y)
    if len(xa) < 2:
        return 0.0
    return float(np.sum(np.diff(xa) * (ya[:-1] + ya[1:]) / 2))


def normalised_aulc(x: Sequence[float], y: Sequence[float], max_reward: float) -> float:
    """AULC / (max_reward * (x_n - x_1)); NaN for fewer than 2 points."""
    if max_reward <= 0:
        raise ValueError("max_reward must be positive")
    xa, ya = _curve(x, y)
    if len(xa) < 2:
        return math.nan
    return aulc(xa, ya) / (max_reward * float(xa[-1] - xa[0]))


def cumulative_reward(episode_returns: Sequence[float], episodes: Sequence[float] | None = None) -> float:
    """Total return of all training episodes. With ``episodes``, ``episode_returns`` are per-
    iteration means over ``episodes[i]`` episodes (iterations without episodes count 0)."""
    r = np.asarray(episode_returns, dtype=np.float64)
    w = np.ones_like(r) if episodes is None else np.asarray(episodes, dtype=np.float64)
    live = (w > 0) & ~np.isnan(r)
    return float(np.sum(r[live] * w[live]))


def smooth(y: Sequence[float], window: int, weights: Sequence[float] | None = None,
           min_weight: float = 0.0) -> np.ndarray:
    """Trailing mean over the last ``window`` points, NaNs skipped (NaN where all are NaN).

    With ``weights`` (e.g. each point's finished episodes, ``y`` being its mean over them) the mean
    is weighted, zero weights skipped, and the window reaches further back until its weights sum
    to ``min_weight`` (NaN where the whole history holds less)."""
    ya = np.asarray(y, dtype=np.float64)
    wa = np.ones_like(ya) if weights is None else np.asarray(weights, dtype=np.float64)
    wa = np.where(~np.isnan(ya) & (wa > 0), wa, 0.0)
    ya = np.where(wa > 0, ya, 0.0)
    out = np.full_like(ya, np.nan)
    for i in range(len(ya)):
        start = max(0, i - window + 1)
        while start > 0 and wa[start : i + 1].sum() < min_weight:
            start -= 1
        held = wa[start : i + 1].sum()
        if held > 0 and held >= min_weight:
            out[i] = float(np.sum(ya[start : i + 1] * wa[start : i + 1]) / held)
    return out


def steps_to(x: Sequence[float], success: Sequence[float], level: float, window: int = 5,
             episodes: Sequence[float] | None = None, min_episodes: int = 20) -> float:
    """The first x at which the training success rate over a trailing window of at least
    ``window`` points (a full window: one iteration holds few episodes early on) reaches
    ``level``; NaN if it never does.

    Without ``episodes`` the rate is the mean of the window's points. With ``episodes`` (finished
    episodes per point, ``success`` being each point's mean over them) it is over episodes, not
    points, and the window reaches back until it holds at least ``min_episodes``. That is what
    long episodes need: with 800-step episodes most iterations finish none or one, and one lucky
    episode would otherwise move a mean of points past every level at once."""
    xa = np.asarray(x, dtype=np.float64)
    s = smooth(success, window) if episodes is None else smooth(success, window, episodes, min_episodes)
    for i in range(window - 1, len(xa)):
        if not math.isnan(s[i]) and s[i] >= level:
            return float(xa[i])
    return math.nan


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (good at 0 and 1, unlike the normal one)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def median_steps(values: Sequence[float]) -> float:
    """Median of steps-to-level over seeds, a seed that never got there counting as infinitely
    many steps (so the median is NaN, i.e. 'never', when most seeds never got there)."""
    if not len(values):
        return math.nan
    m = float(np.median([math.inf if math.isnan(v) else v for v in values]))
    return math.nan if math.isinf(m) else m
