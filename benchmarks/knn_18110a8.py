"""The kNN search of main at 18110a8, for the benchmarks' reference computation only: the numba
sort-and-sweep kernel that ``equiform.geometry.neighbors`` ran on every cloud size then. Per cloud
the points are sorted along their widest axis; each query scans outwards from its own position in
that order and stops in a direction once the squared gap along the axis alone exceeds its current
k-th distance. The library's search (``equiform/geometry/knn_kernels.py``) replaced it; both give
the torch backend's results bit for bit (``tests/test_denoise_cache.py`` checks the library's).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import Tensor

from equiform.geometry.knn_kernels import insert  # the same sorted insertion as then
from equiform.geometry.sampling import gather_points
from equiform.runtime import numba_threads_like_torch


@numba.njit(parallel=True, cache=True, nogil=True)
def sweep(query, ordered, order, axis, k, out_idx, out_d):  # type: ignore[no-untyped-def]
    # query (B, M, D); ordered (B, N, D) = points[b, order[b]] with order the argsort of the
    # points along axis[b]; outputs (B, M, k) sorted by (distance, index into the points).
    n_batch, n_query, dim = query.shape
    n = ordered.shape[1]
    for bm in numba.prange(n_batch * n_query):
        b = bm // n_query
        m = bm - b * n_query
        a = axis[b]
        qa = query[b, m, a]
        lo, hi = 0, n  # first sorted position whose axis value is >= qa
        while lo < hi:
            mid = (lo + hi) // 2
            if ordered[b, mid, a] < qa:
                lo = mid + 1
            else:
                hi = mid
        up, down = lo, lo - 1
        best_d = out_d[b, m]
        best_i = out_idx[b, m]
        count = 0
        worst = np.inf
        while up < n or down >= 0:
            gap_up = np.inf
            if up < n:
                g = qa - ordered[b, up, a]
                gap_up = g * g
            gap_down = np.inf
            if down >= 0:
                g = qa - ordered[b, down, a]
                gap_down = g * g
            if gap_up <= gap_down:
                gap, s = gap_up, up
                up += 1
            else:
                gap, s = gap_down, down
                down -= 1
            # The full distance is >= its axis term, and the axis gaps only grow from here on:
            # once the nearer side's gap exceeds the k-th distance, no point left can enter.
            if count == k and gap > worst:
                break
            t = query[b, m, 0] - ordered[b, s, 0]
            d = t * t
            for c in range(1, dim):
                t = query[b, m, c] - ordered[b, s, c]
                d = d + t * t
            if count == k and d > worst:
                continue
            j = order[b, s]
            if count < k:
                p = count
                count += 1
            elif d < worst or j < best_i[k - 1]:  # d == worst: the lower index wins the tie
                p = k - 1
            else:
                continue
            insert(best_d, best_i, p, d, j)
            if count == k:
                worst = best_d[k - 1]


def knn_numba_18110a8(query: Tensor, points: Tensor, k: int, start: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """A drop-in for ``equiform.geometry.neighbors._knn_numba`` that runs :func:`sweep` (``start``: unused)."""
    q = query.detach().contiguous()
    p = points.detach().contiguous()
    B, M, _ = q.shape
    out_idx = torch.empty((B, M, k), dtype=torch.int64)
    out_d = torch.empty((B, M, k), dtype=q.dtype)
    axis = (p.amax(dim=1) - p.amin(dim=1)).argmax(dim=1)  # (B,) widest axis: fewest points per slab
    order = torch.sort(p.gather(2, axis[:, None, None].expand(-1, p.shape[1], 1))[..., 0], dim=1, stable=True).indices
    ordered = gather_points(p, order)  # (B, N, D): the scan reads memory in order
    with numba_threads_like_torch():
        sweep(q.numpy(), ordered.numpy(), order.numpy(), axis.numpy(), k, out_idx.numpy(), out_d.numpy())
    return out_d, out_idx
