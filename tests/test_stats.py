"""The project's success-rate statistics: the bootstrap over initial states and the plateau slope."""

from __future__ import annotations

import numpy as np
import pytest

from equiform.stats import bootstrap_over_states, curve_slope, outcome_table, wilson_interval


def test_bootstrap_over_states_is_seeded_and_brackets_the_mean():
    rng = np.random.default_rng(1)
    table = rng.random((5, 50)) < 0.4
    lo, hi = bootstrap_over_states(table)
    assert (lo, hi) == bootstrap_over_states(table)  # seeded
    assert lo < table.mean() < hi and 0.0 <= lo and hi <= 1.0


def test_repeating_checkpoints_does_not_narrow_the_interval():
    # ten checkpoints that agree on every state carry no more information than one: the interval
    # resamples states, so it stays that of the 50 states (pooled episodes would give sqrt(10) narrower)
    one = np.random.default_rng(2).random((1, 50)) < 0.5
    assert bootstrap_over_states(np.repeat(one, 10, axis=0)) == bootstrap_over_states(one)
    lo, hi = bootstrap_over_states(one)
    k = int(one.sum())
    w_lo, w_hi = wilson_interval(10 * k, 500)
    assert hi - lo > 2 * (w_hi - w_lo)


def test_bootstrap_of_constant_outcomes_is_a_point():
    assert bootstrap_over_states(np.ones((3, 20), dtype=bool)) == (1.0, 1.0)
    assert bootstrap_over_states(np.zeros((3, 20), dtype=bool)) == (0.0, 0.0)
    with pytest.raises(ValueError, match="shape"):
        bootstrap_over_states(np.zeros((3, 0)))


def test_outcome_table_matches_runs_by_seed():
    runs = [{"results": [{"seed": 2, "success": True}, {"seed": 1, "success": False}, {"seed": 3, "success": True}]},
            {"results": [{"seed": 1, "success": True}, {"seed": 2, "success": False}]}]
    table, seeds = outcome_table(runs)
    assert seeds == [1, 2]
    assert table.tolist() == [[False, True], [True, False]]
    with pytest.raises(ValueError, match="no initial state"):
        outcome_table([{"results": [{"seed": 1, "success": True}]}, {"results": [{"seed": 2, "success": True}]}])


def test_curve_slope_in_points_per_thousand_steps():
    curve = [{"step": s, "success_rate": r} for s, r in [(1000, 0.0), (2000, 0.1), (3000, 0.2), (4000, 0.26), (5000, 0.30)]]
    # the last three: 20 %, 26 %, 30 % at 3k, 4k, 5k steps -> 5 points per 1,000 steps
    assert curve_slope(curve) == pytest.approx(5.0)
    assert curve_slope(list(reversed(curve))) == pytest.approx(5.0)  # order does not matter
    flat = curve + [{"step": 6000, "success_rate": 0.31}, {"step": 7000, "success_rate": 0.30}]
    assert curve_slope(flat) < 3.0  # the zoo's plateau test
    assert curve_slope(curve[:2]) is None
