"""Isolated points: found by their neighbour distances, replaced by their nearest kept point.

A depth camera's flying pixels and reflections, and the evaluation's inserted outliers
(:func:`equiform.evaluation.evaluate.corrupt_cloud`), lie far from every surface. Farthest point sampling
prefers exactly such points (each is far from all others), so a few percent of them in the input
become a much larger share of the sampled cloud (``benchmarks/outliers_after_sampling.py``).

The rule (radius outlier removal with a scale taken from the cloud itself): a point is
*isolated* when the mean distance to its ``k`` nearest other points exceeds ``ratio`` times the
median of that mean over the cloud. It uses distances only, so it commutes with rigid motions
(up to ties at the threshold). With ``ratio >= 1`` at least half of every cloud is kept.

Each isolated point is replaced by a copy of its nearest kept point, so the cloud keeps its shape
``(B, N, 3)`` (batches stay rectangular) and farthest point sampling never picks the copy before
the point it duplicates.
"""

from __future__ import annotations

import torch
from torch import Tensor

from equiform.geometry.neighbors import knn
from equiform.geometry.sampling import gather_points

# Isolated points are moved this far (metres, along (1, 1, 1)) in the copy of the cloud that the
# replacement search runs against, so no query ever finds one of them first. Larger than any
# workspace by orders of magnitude, small enough that float32 squared distances stay exact enough.
_FAR = 1.0e4


def _check(points: Tensor, k: int, ratio: float) -> None:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"outliers: expected points (B, N, 3), got {tuple(points.shape)}")
    if not 1 <= k < points.shape[1]:
        raise ValueError(f"outliers: need 1 <= k < N, got k={k} for points {tuple(points.shape)}")
    if not ratio >= 1.0:
        raise ValueError(f"outliers: ratio must be >= 1 (a multiple of the median neighbour distance), got {ratio}")


def isolated_points(points: Tensor, k: int = 8, ratio: float = 3.0) -> Tensor:
    """``(B, N)`` bool: the points whose mean distance to their ``k`` nearest other points is
    more than ``ratio`` times the cloud's median of it. ``points``: ``(B, N, 3)``, no gradient."""
    _check(points, k, ratio)
    with torch.no_grad():
        sq_dist, _ = knn(points, points, k + 1)  # the first neighbour is the point itself
        spread = sq_dist[..., 1:].clamp_min(0).sqrt().mean(dim=-1)  # (B, N)
        scale = spread.median(dim=1, keepdim=True).values
        return spread > ratio * scale


def replace_isolated(points: Tensor, k: int = 8, ratio: float = 3.0) -> tuple[Tensor, Tensor]:
    """Replace every isolated point (:func:`isolated_points`) by a copy of its nearest kept point.

    Args:
        points: ``(B, N, 3)`` float clouds.
        k, ratio: the isolation rule (module docstring).

    Returns:
        the clouds ``(B, N, 3)`` (a new tensor, differentiable w.r.t. ``points``; kept points
        unchanged, bit for bit) and the
        ``(B, N)`` mask of the points that were replaced.
    """
    isolated = isolated_points(points, k, ratio)
    if not bool(isolated.any()):
        return points.clone(), isolated
    with torch.no_grad():
        reference = points + isolated.unsqueeze(-1).to(points.dtype) * _FAR
        _, nearest = knn(points, reference, 1)  # (B, N, 1): a kept point for every query
        source = torch.where(isolated, nearest[..., 0], torch.arange(points.shape[1], device=points.device))
    return gather_points(points, source), isolated  # differentiable w.r.t. the kept points
