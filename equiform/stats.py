"""Success rates of evaluation episodes, with their 95 % Wilson score interval.

Every success rate the project reports (model cards, sweep cells, the mean over several
checkpoints) is built here, so they agree on rounding and on the interval.
"""

from __future__ import annotations

import math
from typing import Any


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
