"""The compiled (numba) kernel of :func:`equiform.geometry.sampling.farthest_point_sample`'s
``"numba"`` backend.

Imported only when it runs (so that ``import equiform`` does not load numba); compiled on first
use and cached on disk, a module-level function like :mod:`equiform.geometry.knn_kernels`.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(parallel=True, cache=True, nogil=True)
def fps(points_t, num_samples, start_index, out):  # type: ignore[no-untyped-def]
    # points_t (B, C, N), each coordinate row contiguous; out (B, num_samples) int64.
    # The arithmetic of sampling._fps_torch: squared distances (p - c)^2 summed over the
    # coordinates in order, a running minimum, chosen points marked -1, the first maximum next.
    n_batch, dim, n = points_t.shape
    for b in numba.prange(n_batch):
        min_d = np.full(n, np.inf, dtype=points_t.dtype)
        dist = np.empty(n, dtype=points_t.dtype)
        current = start_index
        for i in range(num_samples):
            out[b, i] = current
            if i == num_samples - 1:
                break
            centre = points_t[b, 0, current]
            for j in range(n):
                t = points_t[b, 0, j] - centre
                dist[j] = t * t
            for c in range(1, dim):
                centre = points_t[b, c, current]
                for j in range(n):
                    t = points_t[b, c, j] - centre
                    dist[j] = dist[j] + t * t
            for j in range(n):
                min_d[j] = min(min_d[j], dist[j])
            min_d[current] = -1.0  # never picked again, also among exact duplicates (distance 0)
            best = min_d[0]
            current = 0
            for j in range(1, n):
                if min_d[j] > best:  # strict: ties go to the lowest index
                    best = min_d[j]
                    current = j
