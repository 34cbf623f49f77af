"""The compiled (numba) kernels of :func:`equiform.geometry.neighbors.knn`'s ``"numba"`` backend.

Importing this module imports numba and compiles nothing (each kernel compiles on first use and is
cached on disk); ``equiform.geometry.neighbors`` imports it only when it runs a kernel, so that
``import equiform`` does not load numba. The kernels are module-level functions that call each
other as globals: numba's disk cache cannot reuse a kernel that holds another compiled function
in a closure (its cache key then changes in every process, so it compiled again in each one).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def insert(best_d, best_i, p, d, j):  # type: ignore[no-untyped-def]
    # put candidate (d, j) at slot p of the sorted best_d / best_i lists, shifting larger entries
    # up; (distance, index) order
    while p > 0 and (best_d[p - 1] > d or (best_d[p - 1] == d and best_i[p - 1] > j)):
        best_d[p] = best_d[p - 1]
        best_i[p] = best_i[p - 1]
        p -= 1
    best_d[p] = d
    best_i[p] = j


@numba.njit(parallel=True, cache=True, nogil=True)
def brute(query, points_t, k, out_idx, out_d):  # type: ignore[no-untyped-def]
    # every point's distance, the k smallest kept in (distance, index) order by insertion
    # query (B, M, D); points_t (B, D, N): each coordinate row contiguous, so the distance
    # loop over the points vectorizes
    n_batch, n_query, dim = query.shape
    n = points_t.shape[2]
    block = 32
    n_blocks = (n_query + block - 1) // block
    for task in numba.prange(n_batch * n_blocks):
        b = task // n_blocks
        first = (task - b * n_blocks) * block
        dist = np.empty(n, dtype=points_t.dtype)
        for m in range(first, min(first + block, n_query)):
            qc = query[b, m, 0]
            for j in range(n):
                t = qc - points_t[b, 0, j]
                dist[j] = t * t
            for c in range(1, dim):
                qc = query[b, m, c]
                for j in range(n):
                    t = qc - points_t[b, c, j]
                    dist[j] = dist[j] + t * t
            best_d = out_d[b, m]
            best_i = out_idx[b, m]
            count = 0
            worst = np.inf
            for j in range(n):
                d = dist[j]
                if count == k:
                    if not d < worst:  # an equal distance keeps the lower index already held
                        continue
                    p = k - 1
                else:
                    p = count
                    count += 1
                insert(best_d, best_i, p, d, j)
                if count == k:
                    worst = best_d[k - 1]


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
