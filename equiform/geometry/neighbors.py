"""k-nearest-neighbour search (the single kNN implementation of the project).

Two backends give bit-identical indices and distances:

- ``"torch"``: brute force in chunks, any device/dtype;
- ``"numba"``: an exact search compiled with numba (a dependency), CPU float32/float64 only
  (:mod:`equiform.geometry.knn_kernels`). Each cloud's points are laid out in Morton (Z-curve)
  order in blocks of 16 with a bounding box each, and the queries are searched in the same order:
  a query's list starts as the previous query's neighbours at their distances to it, and a block
  whose box is farther than the current k-th distance is not read. Distances use the arithmetic of
  :func:`_sq_dist_chunk`, so the boxes' test is exact and the results equal the torch backend's.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from equiform.geometry.sampling import gather_points
from equiform.runtime import numba_installed, numba_threads_like_torch

KnnBackend = Literal["auto", "torch", "numba"]

# Default per-chunk budget: number of (query, point) pairs per batch chunk (~16 MiB per float32
# temporary). A few such temporaries are alive at once.
_PAIR_BUDGET = 1 << 22


def _sq_dist_chunk(query: Tensor, points_t: Tensor) -> Tensor:
    """Exact squared distances by explicit differences.

    Coordinates are accumulated in a fixed order (``dx^2 + dy^2 + dz^2``, plain IEEE ops, no fused
    multiply-add), so the same pair always gives bit-identical values and a point's distance to
    itself is exactly 0.

    Args:
        query: ``(B, m, D)``.
        points_t: ``(B, D, N)`` (transposed so each coordinate row is contiguous).

    Returns:
        ``(B, m, N)``.
    """
    d = query[:, :, 0, None] - points_t[:, None, 0, :]
    d.mul_(d)
    t = torch.empty_like(d)
    for c in range(1, query.shape[-1]):
        torch.sub(query[:, :, c, None], points_t[:, None, c, :], out=t)
        t.mul_(t)
        d.add_(t)
    return d


def _pair_sq_dist(query: Tensor, points: Tensor, idx: Tensor) -> Tensor:
    """Squared distances of the selected pairs, ``(B, M, k)``, differentiable, in the arithmetic
    of :func:`_sq_dist_chunk` (so bit-identical to the values the selection compared)."""
    neighbours = gather_points(points, idx)  # (B, M, k, D)
    sq = query[:, :, None, 0] - neighbours[..., 0]
    sq = sq * sq
    for c in range(1, query.shape[-1]):
        t = query[:, :, None, c] - neighbours[..., c]
        sq = sq + t * t
    return sq


def _select_k_smallest(d: Tensor, k: int) -> Tensor:
    """Indices of the ``k`` smallest entries of each row, ties broken by lower index.

    ``torch.topk`` returns the correct k smallest *values* but arbitrary indices among equal
    values. The index set is therefore only ambiguous when the k-th and (k+1)-th smallest values
    are equal; in that (rare) case the set is rebuilt explicitly: every entry strictly below the
    k-th value plus the lowest-index entries equal to it.

    Args:
        d: ``(B, m, N)`` without NaN, ``k <= N``.

    Returns:
        ``(B, m, k)`` int64, in no particular order.
    """
    n = d.shape[-1]
    if k == n:
        return torch.arange(n, device=d.device).expand(d.shape[:-1] + (n,))
    vals, inds = torch.topk(d, k + 1, dim=-1, largest=False, sorted=True)
    if not bool((vals[..., k] == vals[..., k - 1]).any()):
        return inds[..., :k]
    kth = vals[..., k - 1 : k]  # (B, m, 1)
    less = d < kth
    n_less = less.sum(dim=-1, keepdim=True, dtype=torch.int32)
    equal = d == kth
    rank_equal = equal.cumsum(dim=-1, dtype=torch.int32)  # 1-based rank among ties
    take = less | (equal & (rank_equal <= k - n_less))  # exactly k per row
    arange = torch.arange(n, device=d.device, dtype=torch.int64)
    key = torch.where(take, arange, torch.full_like(arange, n))
    # Keys of taken entries are distinct, so this topk is unambiguous.
    return torch.topk(key, k, dim=-1, largest=False, sorted=False).values


_NO_START = np.zeros((1, 1, 1), dtype=np.int64)  # brute's start argument when there is none


def _knn_numba(query: Tensor, points: Tensor, k: int, start: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The numba search on CPU: ``(B, M, k)`` distances and int64 indices, sorted by (distance, index)."""
    if not numba_installed():
        raise ImportError("knn(backend='numba') needs the `numba` package (a dependency of equiform: pip install numba)")
    # deferred: knn_kernels imports numba, which stays out of `import equiform`
    from equiform.geometry import knn_kernels

    q = query.detach().contiguous()
    p = points.detach().contiguous()
    B, M, _ = q.shape
    out_idx = torch.empty((B, M, k), dtype=torch.int64)
    out_d = torch.empty((B, M, k), dtype=q.dtype)
    qorder = knn_kernels.spatial_order(q.numpy())
    same = p.data_ptr() == q.data_ptr() and p.shape == q.shape  # a self-search: one order for both
    porder = qorder if same else knn_kernels.spatial_order(p.numpy())
    points_t = p.gather(1, torch.from_numpy(porder)[..., None].expand(-1, -1, p.shape[2])).transpose(1, 2).contiguous()
    boxes = knn_kernels.block_boxes(points_t.numpy())
    use_start = start is not None
    start_np = start.detach().to(device="cpu", dtype=torch.int64).contiguous().numpy() if use_start else _NO_START
    with numba_threads_like_torch():
        knn_kernels.brute(q.numpy(), p.numpy(), points_t.numpy(), porder, boxes, qorder, k, start_np, use_start,
                          out_idx.numpy(), out_d.numpy())
    return out_d, out_idx


def _use_numba(query: Tensor, points: Tensor) -> bool:
    return (
        numba_installed()
        and query.device.type == "cpu"
        and points.device.type == "cpu"
        and query.dtype in (torch.float32, torch.float64)
        and points.dtype == query.dtype
        and bool(torch.isfinite(query).all())
        and bool(torch.isfinite(points).all())
    )


def knn(
    query: Tensor, points: Tensor, k: int, chunk_size: int | None = None, backend: KnnBackend = "auto",
    start: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """k nearest neighbours of each query point among ``points`` (Euclidean).

    Neighbours are sorted by ascending squared distance, ties broken by lower index. When
    ``query`` is ``points`` each point is its own first neighbour (distance exactly 0; with exact
    duplicates, the lowest-index copy comes first).

    Distances are exact differences (not the ``|q|^2 + |p|^2 - 2 q.p`` expansion), so the order
    does not suffer from cancellation. Selection runs without autograd in chunks of ``chunk_size``
    queries so the ``(B, chunk, N)`` distance block stays small; the returned distances are then
    recomputed from the selected pairs with the same arithmetic (bit-identical values), so they are
    differentiable w.r.t. ``query`` and ``points`` (``idx`` is not). One host sync per chunk
    (the tie check).

    Args:
        query: ``(B, M, D)`` (usually ``D = 3``).
        points: ``(B, N, D)``.
        k: number of neighbours, ``1 <= k <= N``.
        chunk_size: queries per chunk (torch backend); default keeps ``B * chunk * N`` around 4M pairs.
        backend: ``"torch"``, ``"numba"`` (CPU float32/float64, finite input; module docstring) or
            ``"auto"`` = ``"numba"`` where it applies and numba is installed, else ``"torch"``.
            Both return bit-identical results.
        start: optional ``(B, M, s)`` integer indices into ``points``, candidate neighbours of each
            query (e.g. an earlier search's ``idx`` on slightly moved points): the ``"numba"``
            search starts from them, which only makes it faster; the result is the same for any
            ``start`` (indices outside ``[0, N)`` and repeats are ignored). The torch backend ignores it.

    Returns:
        ``sq_dist`` ``(B, M, k)`` (dtype of the inputs) and ``idx`` ``(B, M, k)`` int64 into ``points``.

    Raises:
        ValueError: on rank/batch/width mismatch, or ``k`` outside ``[1, N]``.
    """
    if query.ndim != 3 or points.ndim != 3:
        raise ValueError(
            f"knn: query and points must be (B, M, D) and (B, N, D), got {tuple(query.shape)} and {tuple(points.shape)}"
        )
    if query.shape[0] != points.shape[0] or query.shape[2] != points.shape[2]:
        raise ValueError(
            f"knn: batch/width mismatch between query {tuple(query.shape)} and points {tuple(points.shape)}"
        )
    B, M, _ = query.shape
    N = points.shape[1]
    if not 1 <= k <= N:
        raise ValueError(f"knn: need 1 <= k <= N, got k={k} for points {tuple(points.shape)}")
    if chunk_size is None:
        chunk_size = max(1, _PAIR_BUDGET // max(1, B * N))
    if chunk_size < 1:
        raise ValueError(f"knn: chunk_size must be >= 1, got {chunk_size}")
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"knn: unknown backend {backend!r}; use 'auto', 'torch' or 'numba'")
    if start is not None and (start.ndim != 3 or start.shape[:2] != (B, M) or start.dtype.is_floating_point):
        raise ValueError(f"knn: start must be integer indices (B, M, s) = ({B}, {M}, s), got {tuple(start.shape)} {start.dtype}")
    if backend == "numba" or (backend == "auto" and M > 0 and _use_numba(query, points)):
        with torch.no_grad():
            sq_sel, idx = _knn_numba(query, points, k, start)
        if not (torch.is_grad_enabled() and (query.requires_grad or points.requires_grad)):
            return sq_sel, idx
        # the same arithmetic with autograd: bit-identical values, already in (distance, index) order
        return _pair_sq_dist(query, points, idx), idx

    chunks = []
    with torch.no_grad():
        q_det = query.detach()
        points_t = points.detach().transpose(1, 2).contiguous()  # (B, D, N)
        for first in range(0, M, chunk_size):
            d = _sq_dist_chunk(q_det[:, first : first + chunk_size], points_t)
            d.nan_to_num_(nan=float("inf"))  # keeps "exactly k selected" true
            chunks.append(_select_k_smallest(d, k))
    idx = torch.cat(chunks, dim=1) if chunks else torch.zeros((B, 0, k), dtype=torch.int64, device=query.device)
    idx_by_index = torch.sort(idx, dim=-1).values  # ascending index, so the stable sort below breaks ties by index

    # Recompute the k distances with autograd, in the same arithmetic order as the selection so
    # the values (and hence the order) agree bit-for-bit.
    sq = _pair_sq_dist(query, points, idx_by_index)
    # Stable sort of index-ascending candidates -> ascending distance, ties by lower index.
    order = torch.sort(sq.detach(), dim=-1, stable=True).indices
    return torch.gather(sq, -1, order), torch.gather(idx_by_index, -1, order)

