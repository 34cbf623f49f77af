"""Farthest point sampling and index gathering.

Two FPS backends give bit-identical indices:

- ``"torch"``: batched pure-torch loop over the samples, any device/dtype;
- ``"numba"``: one compiled pass per sample over each cloud (:mod:`equiform.geometry.fps_kernels`,
  numba is a dependency), clouds in parallel, CPU float32/float64 with finite coordinates, the
  same arithmetic and tie-break as the torch loop.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from equiform.runtime import numba_installed, numba_threads_like_torch

FpsBackend = Literal["auto", "torch", "numba"]


def gather_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather per-batch rows: ``out[b, m(, j)] = points[b, idx[b, m(, j)]]``.

    Differentiable w.r.t. ``points``.

    Args:
        points: ``(B, N, C)``.
        idx: ``(B, M)`` or ``(B, M, k)`` integer indices into ``N``.

    Returns:
        ``(B, M, C)`` or ``(B, M, k, C)``.
    """
    if points.ndim != 3 or idx.ndim not in (2, 3) or idx.shape[0] != points.shape[0]:
        raise ValueError(
            f"gather_points: expected points (B, N, C) and idx (B, M) or (B, M, k), "
            f"got {tuple(points.shape)} and {tuple(idx.shape)}"
        )
    B, _, C = points.shape
    count = math.prod(idx.shape[1:])  # explicit, since reshape(-1) is ambiguous for empty tensors
    flat = idx.reshape(B, count, 1).expand(-1, -1, C).to(torch.int64)
    return torch.gather(points, 1, flat).reshape(tuple(idx.shape) + (C,))


def _sq_dist_to(points: Tensor, center: Tensor) -> Tensor:
    """Squared distances, channels accumulated in a fixed order (the numba kernel's arithmetic).

    Args:
        points: ``(B, N, C)``.
        center: ``(B, C)``.

    Returns:
        ``(B, N)``.
    """
    d = points[..., 0] - center[:, None, 0]
    d = d * d
    for c in range(1, points.shape[-1]):
        t = points[..., c] - center[:, None, c]
        d = d + t * t
    return d


def _fps_torch(points: Tensor, num_samples: int, start_index: int) -> Tensor:
    """Vanilla FPS, batched: ``(B, N, C)`` -> ``(B, num_samples)`` int64."""
    B, N, _ = points.shape
    batch = torch.arange(B, device=points.device)
    idx = torch.empty((B, num_samples), dtype=torch.int64, device=points.device)
    min_dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    current = torch.full((B,), start_index, dtype=torch.int64, device=points.device)
    for i in range(num_samples):
        idx[:, i] = current
        if i == num_samples - 1:
            break
        min_dist = torch.minimum(min_dist, _sq_dist_to(points, points[batch, current]))
        # Chosen points are marked below any real distance, so they are never picked again even
        # when the remaining points are exact duplicates (all distances 0).
        min_dist[batch, current] = -1.0
        current = torch.argmax(min_dist, dim=1)  # first maximum -> ties go to the lowest index
    return idx


def _fps_numba(points: Tensor, num_samples: int, start_index: int) -> Tensor:
    """FPS through the numba kernel (CPU float32/float64), same semantics as :func:`_fps_torch`."""
    if not numba_installed():
        raise ImportError("farthest_point_sample(backend='numba') needs the `numba` package (a dependency of equiform)")
    # deferred: fps_kernels imports numba, which stays out of `import equiform`
    from equiform.geometry import fps_kernels

    cloud = points.detach()
    if cloud.device.type != "cpu" or cloud.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"farthest_point_sample(backend='numba'): needs a CPU float32/float64 cloud, got {cloud.dtype} on {cloud.device}")
    out = torch.empty((points.shape[0], num_samples), dtype=torch.int64)
    with numba_threads_like_torch():
        fps_kernels.fps(cloud.transpose(1, 2).contiguous().numpy(), num_samples, start_index, out.numpy())
    return out


def farthest_point_sample(
    points: Tensor, num_samples: int, start_index: int = 0, backend: FpsBackend = "auto"
) -> Tensor:
    """Farthest point sampling.

    Starts at ``start_index``; each next point is the argmax of the minimum squared distance to
    the already chosen set, ties going to the lowest index. Indices are always unique (already
    chosen points are never re-picked, even for clouds with duplicate points). Deterministic.

    Backends: ``"torch"`` (any device/dtype), ``"numba"`` (CPU float32/float64), ``"auto"`` =
    ``"numba"`` when numba is installed and ``points`` is a finite float32/float64 CPU tensor, else
    ``"torch"``. Both give identical indices.

    Args:
        points: ``(B, N, C)`` (usually ``C = 3``; only the geometry is used, no gradient flows).
        num_samples: number of points to pick, ``1 <= num_samples <= N``.
        start_index: index of the first sample, ``0 <= start_index < N``.
        backend: see above.

    Returns:
        ``(B, num_samples)`` int64 indices into ``N`` (use :func:`gather_points`).

    Raises:
        ValueError: bad rank, ``num_samples`` or ``start_index`` out of range, unknown backend.
    """
    if points.ndim != 3:
        raise ValueError(f"farthest_point_sample: expected points (B, N, C), got {tuple(points.shape)}")
    B, N, _ = points.shape
    if not 1 <= num_samples <= N:
        raise ValueError(
            f"farthest_point_sample: need 1 <= num_samples <= N, got num_samples={num_samples} "
            f"for points {tuple(points.shape)}"
        )
    if not 0 <= start_index < N:
        raise ValueError(
            f"farthest_point_sample: need 0 <= start_index < N, got {start_index} for points {tuple(points.shape)}"
        )
    if backend == "auto":
        use_numba = (
            numba_installed()
            and points.device.type == "cpu"
            and points.dtype in (torch.float32, torch.float64)
            and bool(torch.isfinite(points).all())
        )
        backend = "numba" if use_numba else "torch"
    if backend == "torch":
        return _fps_torch(points.detach(), num_samples, start_index)
    if backend == "numba":
        return _fps_numba(points, num_samples, start_index)
    raise ValueError(f"farthest_point_sample: unknown backend {backend!r}; use 'auto', 'torch' or 'numba'")
