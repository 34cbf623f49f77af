"""k-nearest-neighbour search, pure torch (the single kNN implementation of the project)."""

from __future__ import annotations

import torch
from torch import Tensor

from equiform.geometry.sampling import gather_points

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


def knn(query: Tensor, points: Tensor, k: int, chunk_size: int | None = None) -> tuple[Tensor, Tensor]:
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
        chunk_size: queries per chunk; default keeps ``B * chunk * N`` around 4M pairs.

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

    chunks = []
    with torch.no_grad():
        q_det = query.detach()
        points_t = points.detach().transpose(1, 2).contiguous()  # (B, D, N)
        for start in range(0, M, chunk_size):
            d = _sq_dist_chunk(q_det[:, start : start + chunk_size], points_t)
            d.nan_to_num_(nan=float("inf"))  # keeps "exactly k selected" true
            chunks.append(_select_k_smallest(d, k))
    idx = torch.cat(chunks, dim=1) if chunks else torch.zeros((B, 0, k), dtype=torch.int64, device=query.device)
    idx_by_index = torch.sort(idx, dim=-1).values  # ascending index, so the stable sort below breaks ties by index

    # Recompute the k distances with autograd, in the same arithmetic order as the selection so
    # the values (and hence the order) agree bit-for-bit.
    neighbours = gather_points(points, idx_by_index)  # (B, M, k, D)
    sq = query[:, :, None, 0] - neighbours[..., 0]
    sq = sq * sq
    for c in range(1, query.shape[-1]):
        t = query[:, :, None, c] - neighbours[..., c]
        sq = sq + t * t
    # Stable sort of index-ascending candidates -> ascending distance, ties by lower index.
    order = torch.sort(sq.detach(), dim=-1, stable=True).indices
    return torch.gather(sq, -1, order), torch.gather(idx_by_index, -1, order)

