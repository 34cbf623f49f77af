"""CPU kernels (numba) of the stages' memory-bound layers.

Eager PyTorch runs an elementwise layer as several passes over memory (and its backward as
more); on a CPU whose memory bandwidth is the limit, these kernels do each layer in one pass
forward and one backward:

- the VN nonlinearity (:func:`relu_forward`, :func:`relu_backward`);
- the VN graph layer with its mean over the ``k`` edges of a point (:func:`edge_mean_forward`,
  :func:`edge_mean_weight_grad`): each edge's ``q = F W_q`` and ``d = F W_d`` stay in registers,
  only the ``(P, 3, C)`` mean and the weight gradient are written (channel loops innermost and
  branch-free where they can be, so LLVM vectorizes them);
- LayerNorm followed by ReLU over the last axis (:func:`layer_norm_relu_forward`,
  :func:`layer_norm_relu_backward`), the pair MLP of the invariant encoder, and the same with the
  max over each group's rows that ends that MLP (:func:`layer_norm_relu_max_forward`,
  :func:`layer_norm_relu_max_backward`).

The arithmetic is the formula of the layer they replace (:func:`equiform.stages.vn.vn_leaky_relu_reference`,
``nn.LayerNorm`` + ``nn.ReLU``), summed in a fixed order, with float64 sums across points for weight gradients;
results equal the eager computation to float rounding (``tests/test_fast_layers.py``).
Callers check :func:`numba_installed` and fall back to eager PyTorch without it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch

from equiform.runtime import numba_installed, numba_threads_like_torch

_EPS = 1e-8  # as in equiform.stages.vn


@functools.cache
def _relu_kernels() -> tuple[Callable[..., None], Callable[..., None]]:
    """The compiled (forward, backward) kernels of the VN nonlinearity on ``(R, 3, 2C)`` rows of
    ``[q | d]`` (contiguous, so the channel loops vectorize)."""
    import numba  # deferred: numba's import stays out of `import equiform`

    @numba.njit(parallel=True, cache=True, nogil=True)
    def forward(qd, slope, out):  # type: ignore[no-untyped-def]
        # out = q - c d, c = (1 - s) min(<q, d>, 0) / (|d|² + eps), per row and channel
        rows, _, width = qd.shape
        c_out = width // 2
        for r in numba.prange(rows):
            for c in range(c_out):
                q0, q1, q2 = qd[r, 0, c], qd[r, 1, c], qd[r, 2, c]
                d0, d1, d2 = qd[r, 0, c_out + c], qd[r, 1, c_out + c], qd[r, 2, c_out + c]
                dot = q0 * d0 + q1 * d1 + q2 * d2
                coef = (1.0 - slope) * min(dot, 0.0) / (d0 * d0 + d1 * d1 + d2 * d2 + _EPS)
                out[r, 0, c] = q0 - coef * d0
                out[r, 1, c] = q1 - coef * d1
                out[r, 2, c] = q2 - coef * d2

    @numba.njit(parallel=True, cache=True, nogil=True)
    def backward(qd, g, slope, grad):  # type: ignore[no-untyped-def]
        # with G = <g, d>, m = (1 - s) [<q, d> < 0] / (|d|² + eps), c = m <q, d>:
        # dq = g - G m d and dd = -c g - G m q + 2 G c / (|d|² + eps) d
        rows, _, width = qd.shape
        c_out = width // 2
        for r in numba.prange(rows):
            for c in range(c_out):
                g0, g1, g2 = g[r, 0, c], g[r, 1, c], g[r, 2, c]
                q0, q1, q2 = qd[r, 0, c], qd[r, 1, c], qd[r, 2, c]
                d0, d1, d2 = qd[r, 0, c_out + c], qd[r, 1, c_out + c], qd[r, 2, c_out + c]
                dot = q0 * d0 + q1 * d1 + q2 * d2
                inv = 1.0 / (d0 * d0 + d1 * d1 + d2 * d2 + _EPS)
                m = (1.0 - slope) * inv if dot < 0.0 else 0.0
                coef = m * dot
                big_g = g0 * d0 + g1 * d1 + g2 * d2
                a = big_g * m
                b = 2.0 * big_g * coef * inv
                grad[r, 0, c] = g0 - a * d0
                grad[r, 1, c] = g1 - a * d1
                grad[r, 2, c] = g2 - a * d2
                grad[r, 0, c_out + c] = b * d0 - a * q0 - coef * g0
                grad[r, 1, c_out + c] = b * d1 - a * q1 - coef * g1
                grad[r, 2, c_out + c] = b * d2 - a * q2 - coef * g2

    return forward, backward


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``(..., 3, C)`` → ``(R, 3, C)`` (a view where the leading dims merge, as for contiguous ``x``)."""
    return x.reshape(-1, 3, x.shape[-1])


def relu_applies(qd: torch.Tensor) -> bool:
    """Whether :func:`relu_forward` applies to ``qd``: numba installed, CPU, float32/float64."""
    return qd.device.type == "cpu" and qd.dtype in (torch.float32, torch.float64) and numba_installed()


def relu_forward(qd: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """The VN nonlinearity of ``qd = [q | d]`` ``(..., 3, 2C)`` → ``(..., 3, C)`` in one pass."""
    forward, _ = _relu_kernels()
    rows = _rows(qd.detach()).contiguous()
    out = torch.empty((*qd.shape[:-1], qd.shape[-1] // 2), dtype=qd.dtype)
    with numba_threads_like_torch():
        forward(rows.numpy(), float(negative_slope), _rows(out).numpy())
    return out


def relu_backward(qd: torch.Tensor, g: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """The gradient ``(..., 3, 2C)`` of :func:`relu_forward` w.r.t. ``qd`` for the output gradient ``g``."""
    _, backward = _relu_kernels()
    grad = torch.empty(qd.shape, dtype=qd.dtype)
    with numba_threads_like_torch():
        backward(_rows(qd.detach()).contiguous().numpy(), _rows(g.detach()).contiguous().numpy(), float(negative_slope),
                 _rows(grad).numpy())
    return grad


@functools.cache
def _layer_norm_relu_kernels() -> tuple[Callable[..., None], Callable[..., None]]:
    """The compiled (forward, backward) kernels of ``relu(layer_norm(x))`` on ``(R, C)`` rows."""
    import numba  # deferred: numba's import stays out of `import equiform`

    @numba.njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc"})
    def forward(x, weight, bias, eps, out, mean, rstd):  # type: ignore[no-untyped-def]
        rows, c = x.shape
        for r in numba.prange(rows):
            s = x.dtype.type(0.0)
            for j in range(c):
                s += x[r, j]
            mu = s / c
            v = x.dtype.type(0.0)
            for j in range(c):
                t = x[r, j] - mu
                v += t * t
            inv = 1.0 / np.sqrt(v / c + eps)
            mean[r] = mu
            rstd[r] = inv
            for j in range(c):
                y = (x[r, j] - mu) * inv * weight[j] + bias[j]
                out[r, j] = y if y > 0.0 else 0.0

    # reassociation lets LLVM vectorize the per-row sums (a fixed order all the same: the compiled
    # code decides it, not the thread count)
    @numba.njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc"})
    def backward(x, weight, bias, mean, rstd, g, dx, dw_parts, db_parts):  # type: ignore[no-untyped-def]
        # dx = rstd (gy w - mean(gy w) - x̂ mean(gy w x̂)), gy = g [y > 0]; dw, db summed per task
        rows, c = x.shape
        tasks = dw_parts.shape[0]
        for t in numba.prange(tasks):
            gy = np.empty(c, dtype=x.dtype)
            xhat = np.empty(c, dtype=x.dtype)
            dw = np.zeros(c, dtype=np.float64)
            db = np.zeros(c, dtype=np.float64)
            for r in range(t * rows // tasks, (t + 1) * rows // tasks):
                mu, inv = mean[r], rstd[r]
                for j in range(c):
                    xhat[j] = (x[r, j] - mu) * inv
                for j in range(c):
                    gy[j] = g[r, j] if xhat[j] * weight[j] + bias[j] > 0.0 else 0.0
                for j in range(c):
                    dw[j] += gy[j] * xhat[j]
                    db[j] += gy[j]
                a = x.dtype.type(0.0)
                b = x.dtype.type(0.0)
                for j in range(c):
                    a += gy[j] * weight[j]
                    b += gy[j] * weight[j] * xhat[j]
                a /= c
                b /= c
                for j in range(c):
                    dx[r, j] = inv * (gy[j] * weight[j] - a - xhat[j] * b)
            dw_parts[t] = dw
            db_parts[t] = db

    return forward, backward


def layer_norm_relu_forward(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``relu(layer_norm(x))`` over the last axis, and the rows' mean and 1/std for the backward."""
    forward, _ = _layer_norm_relu_kernels()
    rows = x.detach().reshape(-1, x.shape[-1])
    if not rows.is_contiguous():
        rows = rows.contiguous()
    out = torch.empty_like(rows)
    mean = torch.empty(rows.shape[0], dtype=x.dtype)
    rstd = torch.empty(rows.shape[0], dtype=x.dtype)
    with numba_threads_like_torch():
        forward(rows.numpy(), weight.detach().contiguous().numpy(), bias.detach().contiguous().numpy(), float(eps),
                out.numpy(), mean.numpy(), rstd.numpy())
    return out.reshape(x.shape), mean, rstd


def layer_norm_relu_backward(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, mean: torch.Tensor, rstd: torch.Tensor, g: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients w.r.t. ``x``, ``weight`` and ``bias`` of :func:`layer_norm_relu_forward`."""
    _, backward = _layer_norm_relu_kernels()
    c = x.shape[-1]
    rows = x.detach().reshape(-1, c).contiguous()
    grad = g.detach().reshape(-1, c).contiguous()
    dx = torch.empty_like(rows)
    tasks = min(16, rows.shape[0]) or 1  # fixed: the sums do not depend on the thread count
    dw = torch.zeros((tasks, c), dtype=torch.float64)
    db = torch.zeros((tasks, c), dtype=torch.float64)
    with numba_threads_like_torch():
        backward(rows.numpy(), weight.detach().contiguous().numpy(), bias.detach().contiguous().numpy(), mean.numpy(),
                 rstd.numpy(), grad.numpy(), dx.numpy(), dw.numpy(), db.numpy())
    return dx.reshape(x.shape), dw.sum(dim=0).to(weight.dtype), db.sum(dim=0).to(bias.dtype)


@functools.cache
def _layer_norm_relu_max_kernels() -> tuple[Callable[..., None], Callable[..., None]]:
    """The compiled (forward, backward) kernels of ``max_k relu(layer_norm(x))`` on ``(G, k, C)``
    groups of rows: the ``(G, k, C)`` activations are neither written nor read back, and the
    backward routes each group's gradient to the row that held the maximum without a scatter."""
    import numba  # deferred: numba's import stays out of `import equiform`

    @numba.njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc"})
    def forward(x, weight, bias, eps, out, arg, mean, rstd):  # type: ignore[no-untyped-def]
        groups, k, c = x.shape
        for gi in numba.prange(groups):
            for j in range(c):
                out[gi, j] = -np.inf
                arg[gi, j] = 0
            for r in range(k):
                s = x.dtype.type(0.0)
                for j in range(c):
                    s += x[gi, r, j]
                mu = s / c
                v = x.dtype.type(0.0)
                for j in range(c):
                    t = x[gi, r, j] - mu
                    v += t * t
                inv = 1.0 / np.sqrt(v / c + eps)
                mean[gi, r] = mu
                rstd[gi, r] = inv
                for j in range(c):
                    y = (x[gi, r, j] - mu) * inv * weight[j] + bias[j]
                    y = y if y > 0.0 else 0.0
                    if y > out[gi, j]:  # strict: the first row of a tie holds the maximum
                        out[gi, j] = y
                        arg[gi, j] = r

    @numba.njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc"})
    def backward(x, weight, bias, mean, rstd, arg, g, dx, dw_parts, db_parts):  # type: ignore[no-untyped-def]
        # per row: gy = g where the row holds the group's maximum and y > 0, else 0; then the
        # LayerNorm backward of layer_norm_relu's kernel
        groups, k, c = x.shape
        tasks = dw_parts.shape[0]
        for t in numba.prange(tasks):
            gy = np.empty(c, dtype=x.dtype)
            xhat = np.empty(c, dtype=x.dtype)
            dw = np.zeros(c, dtype=np.float64)
            db = np.zeros(c, dtype=np.float64)
            for gi in range(t * groups // tasks, (t + 1) * groups // tasks):
                for r in range(k):
                    mu, inv = mean[gi, r], rstd[gi, r]
                    for j in range(c):
                        xhat[j] = (x[gi, r, j] - mu) * inv
                    for j in range(c):
                        keep = arg[gi, j] == r and xhat[j] * weight[j] + bias[j] > 0.0
                        gy[j] = g[gi, j] if keep else 0.0
                    for j in range(c):
                        dw[j] += gy[j] * xhat[j]
                        db[j] += gy[j]
                    a = x.dtype.type(0.0)
                    b = x.dtype.type(0.0)
                    for j in range(c):
                        a += gy[j] * weight[j]
                        b += gy[j] * weight[j] * xhat[j]
                    a /= c
                    b /= c
                    for j in range(c):
                        dx[gi, r, j] = inv * (gy[j] * weight[j] - a - xhat[j] * b)
            dw_parts[t] = dw
            db_parts[t] = db

    return forward, backward


def layer_norm_relu_max_forward(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``relu(layer_norm(x)).max(dim=-2).values`` for ``x (..., k, C)``, and for the backward the
    row of each maximum ``(..., C)`` and the rows' mean and 1/std ``(..., k)``."""
    forward, _ = _layer_norm_relu_max_kernels()
    k, c = x.shape[-2:]
    groups = x.detach().reshape(-1, k, c).contiguous()
    out = torch.empty((groups.shape[0], c), dtype=x.dtype)
    arg = torch.empty((groups.shape[0], c), dtype=torch.int32)
    mean = torch.empty((groups.shape[0], k), dtype=x.dtype)
    rstd = torch.empty((groups.shape[0], k), dtype=x.dtype)
    with numba_threads_like_torch():
        forward(groups.numpy(), weight.detach().contiguous().numpy(), bias.detach().contiguous().numpy(), float(eps),
                out.numpy(), arg.numpy(), mean.numpy(), rstd.numpy())
    lead = x.shape[:-2]
    return out.reshape(*lead, c), arg.reshape(*lead, c), mean.reshape(*lead, k), rstd.reshape(*lead, k)


def layer_norm_relu_max_backward(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, mean: torch.Tensor, rstd: torch.Tensor,
    arg: torch.Tensor, g: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients w.r.t. ``x``, ``weight`` and ``bias`` of :func:`layer_norm_relu_max_forward`."""
    _, backward = _layer_norm_relu_max_kernels()
    k, c = x.shape[-2:]
    groups = x.detach().reshape(-1, k, c).contiguous()
    n = groups.shape[0]
    dx = torch.empty_like(groups)
    tasks = min(16, n) or 1  # fixed: the sums do not depend on the thread count
    dw = torch.zeros((tasks, c), dtype=torch.float64)
    db = torch.zeros((tasks, c), dtype=torch.float64)
    with numba_threads_like_torch():
        backward(groups.numpy(), weight.detach().contiguous().numpy(), bias.detach().contiguous().numpy(),
                 mean.reshape(n, k).contiguous().numpy(), rstd.reshape(n, k).contiguous().numpy(),
                 arg.reshape(n, c).contiguous().numpy(), g.detach().reshape(n, c).contiguous().numpy(),
                 dx.numpy(), dw.numpy(), db.numpy())
    return dx.reshape(x.shape), dw.sum(dim=0).to(weight.dtype), db.sum(dim=0).to(bias.dtype)


@functools.cache
def _edge_mean_kernels() -> tuple[Callable[..., None], Callable[..., None]]:
    """The compiled (forward, backward) kernels of the graph layer's mean over edges (compiled on
    first use, cached on disk); callers check :func:`edge_mean_applies` first."""
    import numba  # deferred: numba's import stays out of `import equiform`

    @numba.njit(parallel=True, cache=True, nogil=True)
    def forward(feats, w, slope, out):  # type: ignore[no-untyped-def]
        # feats (P, k, 3, Cin), w (Cin, 2C), out (P, 3, C): out[p] = mean_e VNReLU(F_pe W)
        # = (sum_e q_e - sum_e c_e d_e) / k, c = (1 - s) min(<q, d>, 0) / (|d|² + eps). The edge maps
        # are written out here, not in a helper: on local arrays LLVM knows nothing aliases them and
        # vectorizes the channel loops (through a helper's arguments it did not: 4x slower)
        n_points, k, _, cin = feats.shape
        c_out = w.shape[1] // 2
        scale = 1.0 - slope
        for p in numba.prange(n_points):
            q = np.empty((3, c_out), dtype=w.dtype)
            d = np.empty((3, c_out), dtype=w.dtype)
            coef = np.empty(c_out, dtype=w.dtype)
            acc_q = np.zeros((3, c_out), dtype=w.dtype)
            acc_d = np.zeros((3, c_out), dtype=w.dtype)
            for e in range(k):
                for s in range(3):  # q = F W_q, d = F W_d of edge e, (3, C) each, summed over Cin in order
                    f = feats[p, e, s, 0]
                    for c in range(c_out):
                        q[s, c] = f * w[0, c]
                        d[s, c] = f * w[0, c_out + c]
                    for j in range(1, cin):
                        f = feats[p, e, s, j]
                        for c in range(c_out):
                            q[s, c] += f * w[j, c]
                            d[s, c] += f * w[j, c_out + c]
                for c in range(c_out):  # branch-free, so this loop vectorizes too
                    dot = q[0, c] * d[0, c] + q[1, c] * d[1, c] + q[2, c] * d[2, c]
                    coef[c] = scale * min(dot, 0.0) / (d[0, c] * d[0, c] + d[1, c] * d[1, c] + d[2, c] * d[2, c] + _EPS)
                for s in range(3):
                    for c in range(c_out):
                        acc_q[s, c] += q[s, c]
                        acc_d[s, c] += coef[c] * d[s, c]
            for s in range(3):
                for c in range(c_out):
                    out[p, s, c] = (acc_q[s, c] - acc_d[s, c]) / k

    @numba.njit(parallel=True, cache=True, nogil=True)
    def backward(feats, w, slope, g, dw_parts):  # type: ignore[no-untyped-def]
        # g (P, 3, C) = dL/d out; dw_parts (T, Cin, 2C) float64, zeroed: each task sums its points'
        # dL/dw, each point's k edges first in the input dtype (k·3 terms), then in float64
        n_points, k, _, cin = feats.shape
        c_out = w.shape[1] // 2
        tasks = dw_parts.shape[0]
        scale = (1.0 - slope) / k
        for t in numba.prange(tasks):
            dw = dw_parts[t]
            q = np.empty((3, c_out), dtype=w.dtype)
            d = np.empty((3, c_out), dtype=w.dtype)
            gq = np.empty((3, c_out), dtype=w.dtype)
            gd = np.empty((3, c_out), dtype=w.dtype)
            a = np.empty(c_out, dtype=w.dtype)
            b = np.empty(c_out, dtype=w.dtype)
            cf = np.empty(c_out, dtype=w.dtype)
            point_dw = np.empty((cin, 2 * c_out), dtype=w.dtype)
            for p in range(t * n_points // tasks, (t + 1) * n_points // tasks):
                point_dw[:] = 0.0
                for e in range(k):
                    for s in range(3):  # q = F W_q, d = F W_d of edge e, (3, C) each, summed over Cin in order
                        f = feats[p, e, s, 0]
                        for c in range(c_out):
                            q[s, c] = f * w[0, c]
                            d[s, c] = f * w[0, c_out + c]
                        for j in range(1, cin):
                            f = feats[p, e, s, j]
                            for c in range(c_out):
                                q[s, c] += f * w[j, c]
                                d[s, c] += f * w[j, c_out + c]
                    for c in range(c_out):
                        dot = q[0, c] * d[0, c] + q[1, c] * d[1, c] + q[2, c] * d[2, c]
                        inv = 1.0 / (d[0, c] * d[0, c] + d[1, c] * d[1, c] + d[2, c] * d[2, c] + _EPS)
                        m = scale * inv if dot < 0.0 else 0.0  # d(coef / k) / d<q, d>
                        coef = m * dot  # coef / k
                        gdot = g[p, 0, c] * d[0, c] + g[p, 1, c] * d[1, c] + g[p, 2, c] * d[2, c]  # <g, d>
                        a[c] = -gdot * m
                        b[c] = 2.0 * gdot * coef * inv
                        cf[c] = coef
                    # the mean over edges passes g / k to every edge's q
                    for s in range(3):
                        for c in range(c_out):
                            gq[s, c] = g[p, s, c] / k + a[c] * d[s, c]
                            gd[s, c] = a[c] * q[s, c] + b[c] * d[s, c] - cf[c] * g[p, s, c]
                    for s in range(3):
                        for j in range(cin):
                            f = feats[p, e, s, j]
                            for c in range(c_out):
                                point_dw[j, c] += f * gq[s, c]
                                point_dw[j, c_out + c] += f * gd[s, c]
                for j in range(cin):
                    for c in range(2 * c_out):
                        dw[j, c] += point_dw[j, c]

    return forward, backward


def edge_mean_applies(feats: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether the edge-mean kernels apply: numba installed, CPU float32/float64, no gradient to ``feats``."""
    return (
        feats.device.type == "cpu"
        and feats.dtype in (torch.float32, torch.float64)
        and w.dtype == feats.dtype
        and not feats.requires_grad
        and numba_installed()
    )


def edge_mean_forward(feats: torch.Tensor, w: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """``feats (P, k, 3, Cin)``, ``w (Cin, 2C)`` → ``mean_k VNReLU(F W)`` ``(P, 3, C)``."""
    forward, _ = _edge_mean_kernels()
    feats, w = feats.detach().contiguous(), w.detach().contiguous()
    out = torch.empty((feats.shape[0], 3, w.shape[1] // 2), dtype=w.dtype)
    with numba_threads_like_torch():
        forward(feats.numpy(), w.numpy(), float(negative_slope), out.numpy())
    return out


def edge_mean_weight_grad(feats: torch.Tensor, w: torch.Tensor, negative_slope: float, g: torch.Tensor) -> torch.Tensor:
    """The gradient ``(Cin, 2C)`` of :func:`edge_mean_forward` w.r.t. ``w`` for the output gradient ``g``."""
    _, backward = _edge_mean_kernels()
    feats, w = feats.detach().contiguous(), w.detach().contiguous()
    g = g.detach().to(w.dtype).contiguous()
    # a fixed number of tasks (not the thread count), so the summation order and the result do
    # not depend on how many threads run them
    tasks = min(16, feats.shape[0]) or 1
    # float64 sums across points: each weight's gradient adds up P·k·3 terms
    parts = torch.zeros((tasks, *w.shape), dtype=torch.float64)
    with numba_threads_like_torch():
        backward(feats.numpy(), w.numpy(), float(negative_slope), g.numpy(), parts.numpy())
    return parts.sum(dim=0).to(w.dtype)
