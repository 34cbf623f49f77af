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


@numba.njit(cache=True, nogil=True)
def spatial_order(query):  # type: ignore[no-untyped-def]
    # (B, M, D) -> (B, M) int64: each cloud's queries in Morton (Z-curve) order of a 1024-cell
    # grid per axis over their bounding box, so that consecutive queries are near each other
    n_batch, n_query, dim = query.shape
    out = np.empty((n_batch, n_query), dtype=np.int64)
    codes = np.empty(n_query, dtype=np.int64)
    for b in range(n_batch if n_query > 0 else 0):
        codes[:] = 0
        for c in range(min(dim, 3)):
            lo = query[b, 0, c]
            hi = lo
            for m in range(n_query):
                lo = min(lo, query[b, m, c])
                hi = max(hi, query[b, m, c])
            scale = 1023.0 / (hi - lo) if hi > lo else 0.0
            for m in range(n_query):
                cell = min(1023, max(0, int((query[b, m, c] - lo) * scale)))
                code = 0
                for bit in range(10):
                    code |= ((cell >> bit) & 1) << (3 * bit + c)
                codes[m] |= code
        out[b] = np.argsort(codes, kind="mergesort")
    return out


BLOCK = 16  # points per block of brute's scan: each block's bounding box is tested first


@numba.njit(cache=True, nogil=True)
def block_boxes(points_t):  # type: ignore[no-untyped-def]
    # (B, D, N) -> (B, 2, D, n_blocks): the lower and upper corner of each block of BLOCK
    # consecutive points
    n_batch, dim, n = points_t.shape
    n_blocks = (n + BLOCK - 1) // BLOCK
    boxes = np.empty((n_batch, 2, dim, n_blocks), dtype=points_t.dtype)
    for b in range(n_batch):
        for c in range(dim):
            for blk in range(n_blocks):
                lo = points_t[b, c, blk * BLOCK]
                hi = lo
                for j in range(blk * BLOCK + 1, min(n, blk * BLOCK + BLOCK)):
                    lo = min(lo, points_t[b, c, j])
                    hi = max(hi, points_t[b, c, j])
                boxes[b, 0, c, blk] = lo
                boxes[b, 1, c, blk] = hi
    return boxes


@numba.njit(parallel=True, cache=True, nogil=True)
def brute(query, points, points_t, porder, boxes, qorder, k, start, use_start, out_idx, out_d):  # type: ignore[no-untyped-def]
    # Exhaustive search with block culling, the k smallest kept in (distance, index) order by
    # insertion. query (B, M, D); points (B, N, D); points_t (B, D, N) the points in
    # spatial_order (porder (B, N): each column's index into points), each coordinate row
    # contiguous; boxes its block_boxes; qorder (B, M) the queries in spatial_order; start
    # (B, M, s) candidate indices per query when use_start.
    # Each task takes a run of consecutive queries in that order. A query's list starts as its
    # start candidates (use_start) or else the previous query's k neighbours, at their distances
    # to it (start_from); a block whose box is farther than the current k-th distance is skipped
    # (in spatial order the candidates sit in a few blocks), and a point already taken is not
    # taken again. The box test is exact: rounding is monotonic, so a box's computed distance
    # never exceeds that of a point inside it. The result does not depend on the start lists.
    n_batch, n_query, dim = query.shape
    n = points_t.shape[2]
    run = 64
    n_runs = (n_query + run - 1) // run
    n_blocks = boxes.shape[3]
    for task in numba.prange(n_batch * n_runs):
        b = task // n_runs
        first = (task - b * n_runs) * run
        dist = np.empty(BLOCK, dtype=points_t.dtype)
        box_d = np.empty(n_blocks, dtype=points_t.dtype)
        taken = np.full(n, -1, dtype=np.int64)  # the query r that took point i
        prev = -1
        for r in range(first, min(first + run, n_query)):
            m = qorder[b, r]
            best_d = out_d[b, m]
            best_i = out_idx[b, m]
            count = 0
            if use_start:
                count = start_from(query, points, start[b, m], k, best_d, best_i, b, m, taken, r)
            elif prev >= 0:
                count = start_from(query, points, out_idx[b, prev], k, best_d, best_i, b, m, taken, r)
            worst = best_d[k - 1] if count == k else np.inf
            # each block's distance from the query: per coordinate the gap to the box (0 inside),
            # in the points' dtype and the order of the point distances (a wider type or another
            # order could round a box above a point inside it)
            qc = query[b, m, 0]
            zero = qc - qc
            for blk in range(n_blocks):
                t = max(max(boxes[b, 0, 0, blk] - qc, qc - boxes[b, 1, 0, blk]), zero)
                box_d[blk] = t * t
            for c in range(1, dim):
                qc = query[b, m, c]
                for blk in range(n_blocks):
                    t = max(max(boxes[b, 0, c, blk] - qc, qc - boxes[b, 1, c, blk]), zero)
                    box_d[blk] = box_d[blk] + t * t
            for blk in range(n_blocks):
                if box_d[blk] > worst:
                    continue
                lo = blk * BLOCK
                width = min(n - lo, BLOCK)
                qc = query[b, m, 0]
                for j in range(width):
                    t = qc - points_t[b, 0, lo + j]
                    dist[j] = t * t
                for c in range(1, dim):
                    qc = query[b, m, c]
                    for j in range(width):
                        t = qc - points_t[b, c, lo + j]
                        dist[j] = dist[j] + t * t
                for j in range(width):
                    d = dist[j]
                    if d > worst:
                        continue
                    i = porder[b, lo + j]
                    if taken[i] == r:  # in the list already (or dropped from it for a nearer one)
                        continue
                    if count < k:
                        p = count
                        count += 1
                    elif d < worst or i < best_i[k - 1]:  # d == worst: the lower index wins the tie
                        p = k - 1
                    else:
                        continue
                    insert(best_d, best_i, p, d, i)
                    if count == k:
                        worst = best_d[k - 1]
            prev = m


@numba.njit(cache=True, nogil=True)
def start_from(query, points, candidates, k, best_d, best_i, b, m, taken, r):  # type: ignore[no-untyped-def]
    # query m's list started as the first k distinct valid indices of candidates, at their
    # distances to it (in the arithmetic of the search), sorted, each marked as taken by r;
    # returns how many it holds. Nearby queries share most neighbours, so few points enter the
    # list after this, and its k-th distance bounds the search from the start.
    n = points.shape[1]
    count = 0
    for slot in range(candidates.shape[0]):
        if count == k:
            break
        j = candidates[slot]
        if j < 0 or j >= n or taken[j] == r:
            continue
        t = query[b, m, 0] - points[b, j, 0]
        d = t * t
        for c in range(1, query.shape[2]):
            t = query[b, m, c] - points[b, j, c]
            d = d + t * t
        insert(best_d, best_i, count, d, j)
        taken[j] = r
        count += 1
    return count
