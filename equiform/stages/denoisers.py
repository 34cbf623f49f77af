"""Denoiser stage: a point set in, a smaller point set out. Must commute with rigid motions."""

from __future__ import annotations

import torch
from torch import nn

from equiform.geometry.sampling import farthest_point_sample, gather_points


class FarthestPointSampler(nn.Module):
    """Downsample every cloud to ``num_points`` by farthest point sampling (no denoising).

    FPS picks points by distances only, so it commutes with rigid motions exactly.
    """

    def __init__(self, num_points: int = 256) -> None:
        super().__init__()
        if num_points < 1:
            raise ValueError(f"FarthestPointSampler: num_points must be >= 1, got {num_points}")
        self.num_points = num_points

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(..., N, 3)`` → ``(..., num_points, 3)``."""
        lead, (n, c) = points.shape[:-2], points.shape[-2:]
        flat = points.reshape(-1, n, c)
        with torch.no_grad():
            idx = farthest_point_sample(flat.detach(), self.num_points)
        return gather_points(flat, idx).reshape(*lead, self.num_points, c)
