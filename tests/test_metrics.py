"""The paper's metrics and ours, on hand-computed curves."""

from __future__ import annotations

import math

import pytest

from llm4marl.distill import metrics as M


def test_aulc_is_the_trapezoid_rule():
    # (0,0) (10,1) (30,1): 10*(0+1)/2 + 20*(1+1)/2 = 5 + 20
    assert M.aulc([0, 10, 30], [0, 1, 1]) == pytest.approx(25.0)
    assert M.aulc([5], [1]) == 0.0


def test_normalised_aulc_reads_the_typo_as_x():
    # the area of 25 over max_reward * (30 - 0) = 30: 25/30; with max_reward 2, half that
    assert M.normalised_aulc([0, 10, 30], [0, 1, 1], 1.0) == pytest.approx(25 / 30)
    assert M.normalised_aulc([0, 10, 30], [0, 1, 1], 2.0) == pytest.approx(25 / 60)
    # a flat curve at the maximum is 1, at 0 is 0 (the printed y-differences would give 0/0)
    assert M.normalised_aulc([0, 1, 2], [1, 1, 1], 1.0) == pytest.approx(1.0)
    assert M.normalised_aulc([0, 1, 2], [0, 0, 0], 1.0) == 0.0
    # units of x do not matter
    assert M.normalised_aulc([0, 1000, 3000], [0, 1, 1], 1.0) == pytest.approx(25 / 30)


def test_nan_points_are_skipped_and_bad_curves_refused():
    # iterations where no episode ended have no return: the curve joins its neighbours
    assert M.aulc([0, 10, 20], [0, math.nan, 1]) == pytest.approx(10.0)
    with pytest.raises(ValueError):
        M.aulc([0, 0, 1], [0, 1, 1])
    with pytest.raises(ValueError):
        M.normalised_aulc([0, 1], [0, 1], 0.0)
    assert math.isnan(M.normalised_aulc([0], [1], 1.0))


def test_cumulative_reward():
    assert M.cumulative_reward([0.5, 1.0]) == pytest.approx(1.5)
    # per-iteration means weighted by their episode counts; an iteration with none counts 0
    assert M.cumulative_reward([0.5, math.nan, 0.25], [2, 0, 4]) == pytest.approx(2.0)


def test_steps_to_needs_a_full_smoothed_window():
    x = [100, 200, 300, 400, 500, 600]
    s = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    # windows of 3: [1,0,0]=.33 [0,0,1]=.33 [0,1,1]=.67 [1,1,1]=1 -> 50 % at 500, 90 % at 600
    assert M.steps_to(x, s, 0.5, window=3) == 500
    assert M.steps_to(x, s, 0.9, window=3) == 600
    assert math.isnan(M.steps_to(x, [0.2] * 6, 0.5, window=3))
    # the first point alone (one lucky iteration) does not count: its window is not full
    assert M.steps_to([1, 2], [1.0, 0.0], 0.5, window=2) == 2  # (1 + 0) / 2 = .5 at x = 2
    assert math.isnan(M.steps_to([1, 2], [1.0, 0.0], 0.6, window=2))


def test_median_steps_counts_never_as_infinite():
    assert M.median_steps([100, 300, math.nan]) == 300
    assert math.isnan(M.median_steps([100, math.nan, math.nan]))
    assert math.isnan(M.median_steps([]))


def test_wilson_interval():
    lo, hi = M.wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    lo, hi = M.wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-3)
    assert M.wilson_interval(0, 10)[0] == 0.0
