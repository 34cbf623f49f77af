"""Success rates of evaluation episodes, with their 95 % Wilson score interval.

Every success rate the project reports (model cards, sweep cells, the mean over several
checkpoints) is built here, so they agree on rounding and on the interval. The mean over several
checkpoints evaluated on the same initial states gets a bootstrap interval over those states
(:func:`bootstrap_over_states`): its episodes are not independent, so the Wilson interval of the
pooled episodes would be too narrow. :func:`curve_slope` is the plateau test of a learning curve.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate ``successes / n`` (``(0, 1)`` for ``n = 0``)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_summary(successes: int, episodes: int) -> dict[str, Any]:
    """``{"successes", "episodes", "success_rate", "wilson95"}`` of ``successes`` out of ``episodes``
    (the interval's ends rounded to 6 digits; rate 0 for no episodes)."""
    k, n = int(successes), int(episodes)
    lo, hi = wilson_interval(k, n)
    return {"successes": k, "episodes": n, "success_rate": k / n if n else 0.0, "wilson95": [round(lo, 6), round(hi, 6)]}


def bootstrap_over_states(
    outcomes: Sequence[Sequence[bool]] | np.ndarray, resamples: int = 10_000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile interval of the mean success over checkpoints and initial states.

    ``outcomes[c][s]`` is the success of checkpoint ``c`` from initial state ``s`` (every checkpoint
    on the same states, in the same order). Each resample draws the initial states with
    replacement and keeps every checkpoint's outcome on a drawn state together, so the interval
    reflects how many distinct states were tried, not how many episodes. Seeded: the same
    outcomes give the same interval.
    """
    table = np.asarray(outcomes, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] == 0:
        raise ValueError(f"bootstrap_over_states: expected (checkpoints, states) outcomes, got shape {table.shape}")
    per_state = table.mean(axis=0)  # each state's success rate over the checkpoints
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, per_state.size, size=(resamples, per_state.size))
    means = per_state[draws].mean(axis=1)
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return float(lo), float(hi)


def outcome_table(runs: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, list[int]]:
    """``(checkpoints, states)`` successes of evaluation results (``evaluate``'s ``results`` list per
    run) on their common initial states, matched by seed, and those seeds in order.

    Raises:
        ValueError: the runs share no initial state.
    """
    by_seed = [{int(r["seed"]): bool(r["success"]) for r in run["results"]} for run in runs]
    seeds = sorted(set.intersection(*(set(d) for d in by_seed))) if by_seed else []
    if not seeds:
        raise ValueError("outcome_table: the runs share no initial state (seed)")
    return np.array([[d[s] for s in seeds] for d in by_seed], dtype=bool), seeds


#: the zoo's plateau test: the last three learning-curve points rise less than this many
#: success-rate points per 1,000 steps (:func:`curve_slope`)
PLATEAU_SLOPE = 3.0


def curve_slope(points: Sequence[Mapping[str, Any]], last: int = 3) -> float | None:
    """Slope of the least-squares line through the last ``last`` learning-curve points, in
    success-rate percentage points per 1,000 steps (``points``: ``{"step", "success_rate"}``, any
    order); ``None`` with fewer than ``last`` points. The zoo's plateau test: a slope under :data:`PLATEAU_SLOPE`."""
    pts = sorted(points, key=lambda p: int(p["step"]))[-last:]
    if len(pts) < max(2, last):
        return None
    x = np.array([int(p["step"]) / 1000.0 for p in pts])
    y = np.array([100.0 * float(p["success_rate"]) for p in pts])
    return float(np.polyfit(x, y, 1)[0])
