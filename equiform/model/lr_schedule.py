"""The learning-rate factor of ``EquiFormPolicy``'s optimizer: linear warm-up, then constant or cosine decay."""

from __future__ import annotations

import math
from collections.abc import Callable


def lr_factor(warmup: int, total: int, cosine: bool) -> Callable[[int], float]:
    """``step -> factor`` for ``LambdaLR``: ``(step + 1) / (warmup + 1)`` during the warm-up, then 1
    or a cosine from 1 to 0 at step ``total``."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / (warmup + 1)
        if not cosine:
            return 1.0
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor
