"""One step of the geometric denoiser on CPU as one compiled (numba) pass per cloud.

A step of :class:`~equiform.stages.denoisers.GeometricDenoiser` (``"paper"`` variant) is: PCA
normals and means of every point's ``k`` nearest neighbours (:func:`~equiform.geometry.normals.estimate_normals`,
closed form, with its sign rule), the neighbours' normals averaged with signs aligned to the
centre's (:func:`~equiform.geometry.normals.average_neighbor_normals`), normalised, then the
normal or tangent projection. In eager PyTorch that is ~200 small ops over ``(B, N, k, 3)``
gathers (~15 ms for two 1,024-point clouds at one thread); here each point's neighbourhood is
read once per pass and nothing ``(B, N, k, ...)`` is written.

The formulas are those of the eager functions (the same closed-form eigen-solver, its branches
and its ``+z`` fallback, the third-moment sign rule, ``s_j = sign(n_c · n_j)`` with ``+1`` at 0,
``F.normalize``'s ``1e-12``), evaluated in float64 and rounded to the input dtype at the end, so
results equal the eager step to the eager path's own float32 rounding
(``tests/test_fast_layers.py``). Each cloud's result depends on that cloud only.

Importing this module imports numba (``equiform.stages.denoisers`` imports it only when it runs
the step, so that ``import equiform`` does not); the kernel compiles on first use and is cached
on disk. Its helpers are module-level functions called as globals: numba's disk cache cannot
reuse a kernel that holds another compiled function in a closure.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import Tensor

from equiform.runtime import numba_threads_like_torch


@numba.njit(cache=True, nogil=True, inline="always")
def unit(v0, v1, v2):  # type: ignore[no-untyped-def]
    length = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    ok = length > 0
    s = length if ok else 1.0
    return v0 / s, v1 / s, v2 / s, ok


@numba.njit(cache=True, nogil=True, inline="always")
def cross(a0, a1, a2, b0, b1, b2):  # type: ignore[no-untyped-def]
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True, nogil=True)
def cross_null(m00, m01, m02, m11, m12, m22):  # type: ignore[no-untyped-def]
    # the longest cross product of two rows of the symmetric matrix (first one on ties)
    c0 = cross(m00, m01, m02, m01, m11, m12)
    c1 = cross(m00, m01, m02, m02, m12, m22)
    c2 = cross(m01, m11, m12, m02, m12, m22)
    l0 = c0[0] * c0[0] + c0[1] * c0[1] + c0[2] * c0[2]
    l1 = c1[0] * c1[0] + c1[1] * c1[1] + c1[2] * c1[2]
    l2 = c2[0] * c2[0] + c2[1] * c2[1] + c2[2] * c2[2]
    best, length = c0, l0
    if l1 > length:
        best, length = c1, l1
    if l2 > length:
        best = c2
    return best


@numba.njit(cache=True, nogil=True)
def smallest_eigenvector(a00, a01, a02, a11, a12, a22):  # type: ignore[no-untyped-def]
    # equiform.geometry.normals._smallest_eigenpairs for one matrix
    mean = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    safe_p = p if p > 0 else 1.0
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    phi = math.acos(min(max(det / (2 * safe_p**3), -1.0), 1.0)) / 3
    largest = mean + 2 * p * math.cos(phi)
    smallest = mean + 2 * p * math.cos(phi + 2 * math.pi / 3)
    middle = min(max(3 * mean - largest - smallest, smallest), largest)
    d = cross_null(a00 - smallest, a01, a02, a11 - smallest, a12, a22 - smallest)
    d0, d1, d2, direct_ok = unit(d[0], d[1], d[2])
    if (middle - smallest) > (largest - middle) and direct_ok:
        return d0, d1, d2
    tv = cross_null(a00 - largest, a01, a02, a11 - largest, a12, a22 - largest)
    t0, t1, t2, top_ok = unit(tv[0], tv[1], tv[2])
    if not (top_ok and p > 0):
        return 0.0, 0.0, 1.0
    # an orthonormal basis (u, w) of the plane orthogonal to the top eigenvector
    x0, x1, x2 = abs(t0), abs(t1), abs(t2)
    h0, h1, h2 = 0.0, 0.0, 0.0
    if x0 <= x1 and x0 <= x2:
        h0 = 1.0
    elif x1 <= x2:
        h1 = 1.0
    else:
        h2 = 1.0
    uc = cross(t0, t1, t2, h0, h1, h2)
    u0, u1, u2, _ = unit(uc[0], uc[1], uc[2])
    w0, w1, w2 = cross(t0, t1, t2, u0, u1, u2)
    au0, au1, au2 = a00 * u0 + a01 * u1 + a02 * u2, a01 * u0 + a11 * u1 + a12 * u2, a02 * u0 + a12 * u1 + a22 * u2
    aw0, aw1, aw2 = a00 * w0 + a01 * w1 + a02 * w2, a01 * w0 + a11 * w1 + a12 * w2, a02 * w0 + a12 * w1 + a22 * w2
    puu = u0 * au0 + u1 * au1 + u2 * au2
    pww = w0 * aw0 + w1 * aw1 + w2 * aw2
    puw = u0 * aw0 + u1 * aw1 + u2 * aw2
    theta = 0.5 * math.atan2(2 * puw, puu - pww)
    s, c = math.sin(theta), math.cos(theta)
    return -s * u0 + c * w0, -s * u1 + c * w1, -s * u2 + c * w2


@numba.njit(parallel=True, cache=True, nogil=True)
def step_kernel(points, idx, orient, tangent, step, out):  # type: ignore[no-untyped-def]
    # points, out (B, N, 3); idx (B, N, k) into N; out = the normal (tangent=False) or tangent
    # projection of each point with its neighbourhood's mean and aggregated normal
    n_batch, n, _ = points.shape
    k = idx.shape[2]
    for b in numba.prange(n_batch):
        normals = np.empty((n, 3))
        means = np.empty((n, 3))
        for m in range(n):
            s0, s1, s2 = 0.0, 0.0, 0.0
            for j in range(k):
                q = idx[b, m, j]
                s0 += points[b, q, 0]
                s1 += points[b, q, 1]
                s2 += points[b, q, 2]
            c0, c1, c2 = s0 / k, s1 / k, s2 / k
            xx, yy, zz, xy, xz, yz = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
            for j in range(k):
                q = idx[b, m, j]
                o0, o1, o2 = points[b, q, 0] - c0, points[b, q, 1] - c1, points[b, q, 2] - c2
                xx += o0 * o0
                yy += o1 * o1
                zz += o2 * o2
                xy += o0 * o1
                xz += o0 * o2
                yz += o1 * o2
            xx, yy, zz, xy, xz, yz = xx / k, yy / k, zz / k, xy / k, xz / k, yz / k
            if xx + yy + zz > 0:
                v0, v1, v2 = smallest_eigenvector(xx, xy, xz, yy, yz, zz)
            else:  # every point coincides: no normal, the fixed axis
                v0, v1, v2 = 0.0, 0.0, 1.0
            third = 0.0
            for j in range(k):
                q = idx[b, m, j]
                along = (points[b, q, 0] - c0) * v0 + (points[b, q, 1] - c1) * v1 + (points[b, q, 2] - c2) * v2
                third += along * along * along
            sign = -1.0 if third < 0 else 1.0
            normals[m, 0], normals[m, 1], normals[m, 2] = sign * v0, sign * v1, sign * v2
            means[m, 0], means[m, 1], means[m, 2] = c0, c1, c2
        for m in range(n):
            a0, a1, a2 = 0.0, 0.0, 0.0
            for j in range(k):
                q = idx[b, m, j]
                n0, n1, n2 = normals[q, 0], normals[q, 1], normals[q, 2]
                if orient and n0 * normals[m, 0] + n1 * normals[m, 1] + n2 * normals[m, 2] < 0:
                    n0, n1, n2 = -n0, -n1, -n2
                a0 += n0
                a1 += n1
                a2 += n2
            a0, a1, a2 = a0 / k, a1 / k, a2 / k
            length = max(math.sqrt(a0 * a0 + a1 * a1 + a2 * a2), 1e-12)
            a0, a1, a2 = a0 / length, a1 / length, a2 / length
            x0, x1, x2 = float(points[b, m, 0]), float(points[b, m, 1]), float(points[b, m, 2])
            o0, o1, o2 = x0 - means[m, 0], x1 - means[m, 1], x2 - means[m, 2]
            along = o0 * a0 + o1 * a1 + o2 * a2
            if tangent:  # x - step (I - n n^T)(x - mean)
                out[b, m, 0] = x0 - step * (o0 - along * a0)
                out[b, m, 1] = x1 - step * (o1 - along * a1)
                out[b, m, 2] = x2 - step * (o2 - along * a2)
            else:  # x - step n n^T (x - mean)
                out[b, m, 0] = x0 - step * along * a0
                out[b, m, 1] = x1 - step * along * a1
                out[b, m, 2] = x2 - step * along * a2


def projection_step(points: Tensor, neighbor_idx: Tensor, orient: bool, tangent: bool, step: float) -> Tensor:
    """``points (B, N, 3)`` after one normal (``tangent=False``) or tangent step of the geometric
    denoiser with neighbourhoods ``neighbor_idx (B, N, k)`` (the points' own kNN); no gradient."""
    x = points.detach().contiguous()
    out = torch.empty_like(x)
    with numba_threads_like_torch():
        step_kernel(x.numpy(), neighbor_idx.contiguous().numpy(), orient, tangent, float(step), out.numpy())
    return out
