"""Noise schedules for the diffusion heads."""

from __future__ import annotations

import math
from typing import Literal

import torch

BetaSchedule = Literal["linear", "squaredcos_cap_v2"]


def betas_for(schedule: BetaSchedule, num_timesteps: int, beta_start: float = 1e-4, beta_end: float = 2e-2) -> torch.Tensor:
    """``(T,)`` float64 betas.

    ``linear``: evenly spaced from ``beta_start`` to ``beta_end`` (DDPM).
    ``squaredcos_cap_v2``: the cosine schedule, ``alpha_bar(t) = cos²((t/T + 0.008)/1.008 · π/2)``,
    ``beta_i = min(1 − alpha_bar((i+1)/T) / alpha_bar(i/T), 0.999)``.
    """
    if num_timesteps < 1:
        raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, num_timesteps, dtype=torch.float64)
    if schedule == "squaredcos_cap_v2":
        def alpha_bar(t: torch.Tensor) -> torch.Tensor:
            return torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        i = torch.arange(num_timesteps, dtype=torch.float64)
        ratio = alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps)
        return (1 - ratio).clamp(max=0.999)
    raise ValueError(f"unknown beta schedule {schedule!r}; expected 'linear' or 'squaredcos_cap_v2'")
