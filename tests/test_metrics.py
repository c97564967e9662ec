"""The paper's metrics and ours, on hand-computed curves."""

from __future__ import annotations

import math

import numpy as np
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


def test_smooth_weighted_by_episodes():
    y = [1.0, math.nan, 0.0, 0.5]
    w = [1, 0, 3, 2]
    # window 2: [1] -> 1; [1, -] -> 1; [-, 0] -> 0; (0*3 + .5*2)/5 = .2
    assert M.smooth(y, 2, w) == pytest.approx([1.0, 1.0, 0.0, 0.2])
    assert M.smooth(y, 2) == pytest.approx([1.0, 1.0, 0.0, 0.25])  # unweighted: (0 + .5) / 2
    assert np.isnan(M.smooth([math.nan, 1.0], 1, [0, 0])).all()  # no episodes: no rate
    # min_weight: the window reaches back until it holds 4 episodes (NaN before it can):
    # at 2 it needs 0..2, (1 + 0 * 3) / 4; at 3 it needs 2..3, (0 * 3 + .5 * 2) / 5
    assert M.smooth(y, 1, w, min_weight=4) == pytest.approx([math.nan, math.nan, 0.25, 0.2], nan_ok=True)


def test_steps_to_weighs_points_by_their_finished_episodes():
    x = [100, 200, 300, 400, 500, 600, 700]
    # long episodes: most iterations finish none (NaN) or one; one lucky episode at 300
    s = [0.0, math.nan, 1.0, math.nan, 0.0, math.nan, math.nan]
    n = [9, 0, 1, 0, 10, 0, 0]
    # a mean of points calls [0, -, 1] over 100..300 a 50 % rate: one episode in ten counted as half
    assert M.steps_to(x, s, 0.5, window=3) == 300
    # over episodes: 1 success in 20 episodes, 5 %, never 50 %
    assert math.isnan(M.steps_to(x, s, 0.5, window=3, episodes=n))
    assert M.steps_to(x, s, 0.05, window=3, episodes=n, min_episodes=20) == 500
    # the window reaches back until it holds min_episodes: at 500 it needs 100..500 (20 episodes)
    assert math.isnan(M.steps_to(x, s, 0.05, window=3, episodes=n, min_episodes=21))
    # many episodes per point: the rate is the episode-weighted mean over the window of points
    s2 = [0.0, 0.5, 1.0, 1.0]
    n2 = [10, 30, 10, 30]
    # windows of 2: (0*10 + .5*30)/40 = .375, (.5*30 + 1*10)/40 = .625, (10 + 30)/40 = 1
    assert M.steps_to([1, 2, 3, 4], s2, 0.6, window=2, episodes=n2, min_episodes=20) == 3
    assert M.steps_to([1, 2, 3, 4], s2, 0.7, window=2, episodes=n2, min_episodes=20) == 4
    # a mean of points would say .75 at x = 3 for the same curve
    assert M.steps_to([1, 2, 3, 4], s2, 0.7, window=2) == 3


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
