"""Point-cloud distances built on :func:`equiform.geometry.neighbors.knn`."""

from __future__ import annotations

from typing import Literal

from torch import Tensor

from equiform.geometry.neighbors import knn


def chamfer_distance(
    x: Tensor,
    y: Tensor,
    reduction: Literal["mean", "sum", "none"] = "mean",
    chunk_size: int | None = None,
    squared: bool = True,
) -> Tensor:
    """Symmetric Chamfer distance (squared by default).

    Per batch element: mean over ``x`` of the squared distance to the nearest ``y`` point plus
    mean over ``y`` of the squared distance to the nearest ``x`` point (``squared=False``: the
    distances themselves, in the points' unit). Differentiable w.r.t. ``x`` and ``y`` (through the
    selected nearest pairs).

    Args:
        x: ``(B, N, 3)``.
        y: ``(B, M, 3)``.
        reduction: over the batch: ``"mean"`` / ``"sum"`` -> scalar, ``"none"`` -> ``(B,)``.
        chunk_size: forwarded to :func:`knn`.
        squared: sum the mean squared distances (the training-loss form) or the mean distances.

    Returns:
        ``()`` or ``(B,)``.
    """
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"chamfer_distance: unknown reduction {reduction!r}")
    d_xy, _ = knn(x, y, 1, chunk_size=chunk_size)  # (B, N, 1)
    d_yx, _ = knn(y, x, 1, chunk_size=chunk_size)  # (B, M, 1)
    if not squared:
        d_xy, d_yx = d_xy.sqrt(), d_yx.sqrt()
    per_batch = d_xy[..., 0].mean(dim=-1) + d_yx[..., 0].mean(dim=-1)  # (B,)
    if reduction == "mean":
        return per_batch.mean()
    if reduction == "sum":
        return per_batch.sum()
    return per_batch
