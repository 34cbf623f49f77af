"""Vector Neuron layers (Deng et al., 2021) and the VN point network used for canonicalization.

Layout is channels-last: a vector feature is ``(..., 3, C)`` — the 3 spatial axes, then ``C``
channels — so every VN-Linear map is one plain ``matmul`` over the last axis and a rotation
``R`` acts on axis ``-2``. Every layer here satisfies ``f(R x) = R f(x)`` exactly (up to float
rounding): linear maps mix channels only, nonlinearities depend on rotation-invariant dot
products, pooling averages vectors.
"""

from __future__ import annotations

import torch
from torch import nn

from equiform.geometry.neighbors import knn
from equiform.geometry.sampling import gather_points
from equiform.stages import numba_kernels

_EPS = 1e-8


class VNLinear(nn.Module):
    """``(..., 3, Cin) → (..., 3, Cout)``: channel mixing without bias (a bias would break equivariance)."""

    def __init__(self, in_channels: int, out_channels: int, gain: float = 1.0) -> None:
        super().__init__()
        # std gain/sqrt(Cin) keeps the vector norms of a random input about constant through the
        # stack; smaller inits let norms decay layer by layer, leaving Gram–Schmidt ill-conditioned
        self.weight = nn.Parameter(torch.randn(in_channels, out_channels) * (gain / in_channels**0.5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.weight.to(x.dtype)  # the cast lets a float32 layer run a float64 frame pass


class VNLeakyReLU(nn.Module):
    """VN-(Leaky)ReLU with a learned direction: where a feature ``q`` points against its direction
    ``d`` (``<q, d> < 0``), its component along ``d`` is removed (scaled by ``negative_slope``).

    ``negative_slope=0`` is VN-ReLU. ``q`` and ``d`` are both linear maps of the input, so the
    layer is a VN-Linear followed by the nonlinearity (``VNLinearLeakyReLU`` in the VN paper).
    """

    def __init__(self, in_channels: int, out_channels: int, negative_slope: float = 0.0) -> None:
        super().__init__()
        self.feature = VNLinear(in_channels, out_channels, gain=2**0.5)  # He gain: the ReLU halves the energy
        self.direction = VNLinear(in_channels, out_channels)
        self.negative_slope = negative_slope
        self._stacked: tuple[tuple[object, ...], torch.Tensor] | None = None  # _stacked_weight's copy without autograd

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # one matmul for both maps: the inputs are read once
        return vn_leaky_relu_stacked(x @ _stacked_weight(self, x.dtype), self.negative_slope)


def _stacked_weight(layer: VNLeakyReLU, dtype: torch.dtype) -> torch.Tensor:
    """A :class:`VNLeakyReLU`'s two maps as one ``(Cin, 2 Cout)`` matrix ``[feature | direction]``.

    Without autograd (inference, validation) the matrix in ``dtype`` is kept until a weight
    changes (its storage or version counter: an optimizer or EMA step, ``load_state_dict``, a
    move): the float64 frame pass at inference would otherwise concatenate and convert every
    layer's weights on each call (~1.5 ms of a 30 ms ``predict_action``)."""
    f, d = layer.feature.weight, layer.direction.weight
    if torch.is_grad_enabled():  # (a copy made under inference_mode must never be saved for backward)
        return torch.cat([f, d], dim=1).to(dtype)
    key = (dtype, f.data_ptr(), f._version, d.data_ptr(), d._version)
    if layer._stacked is None or layer._stacked[0] != key:
        layer._stacked = (key, torch.cat([f.detach(), d.detach()], dim=1).to(dtype))
    return layer._stacked[1]


def vn_leaky_relu_reference(q: torch.Tensor, d: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """The VN nonlinearity written out with autograd ops, ``(..., 3, C)`` each: the straightforward
    computation that :func:`vn_leaky_relu` must equal (tests, ``benchmarks/train_step.py``)."""
    dot = (q * d).sum(dim=-2, keepdim=True)
    d_sq = (d * d).sum(dim=-2, keepdim=True)
    # remove (1 - slope) of the component along d where q points against d
    coef = (1.0 - negative_slope) * torch.clamp(dot, max=0.0) / (d_sq + _EPS)
    return q - coef * d


def _axis_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum_i a_i b_i`` over the 3 spatial axes of ``(..., 3, C)`` → ``(..., 1, C)``, without a
    full-size product temporary (three fused multiply-adds on contiguous channel rows)."""
    out = a[..., 0:1, :] * b[..., 0:1, :]
    out.addcmul_(a[..., 1:2, :], b[..., 1:2, :])
    return out.addcmul_(a[..., 2:3, :], b[..., 2:3, :])


class _VNLeakyReLU(torch.autograd.Function):
    """``out = q - c d`` with ``c = (1 - s) min(<q, d>, 0) / (|d|² + eps)`` per point and channel.

    The same function as :func:`vn_leaky_relu_reference`, with a hand-written backward: autograd
    would keep five full-size temporaries per layer and run ~15 passes over them; this keeps only
    ``q``, ``d`` and three ``(..., 1, C)`` coefficients, and the backward is one reduction and
    two fused passes. With ``G = <g, d>``, ``m = (1 - s) [<q, d> < 0] / (|d|² + eps)``:
    ``dq = g - G m d`` and ``dd = -c g - G m q + 2 G c / (|d|² + eps) d``.
    """

    @staticmethod
    def forward(ctx, q: torch.Tensor, d: torch.Tensor, negative_slope: float) -> torch.Tensor:  # type: ignore[override]
        inv = 1.0 / (_axis_dot(d, d) + _EPS)
        dot = _axis_dot(q, d)
        m = (dot < 0).to(q.dtype).mul_((1.0 - negative_slope)).mul_(inv)
        c = m * dot
        ctx.save_for_backward(q, d, c, m, inv)
        return torch.addcmul(q, c, d, value=-1.0)

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        q, d, c, m, inv = ctx.saved_tensors
        big_g = _axis_dot(g, d)
        gm = big_g * m
        dq = torch.addcmul(g, gm, d, value=-1.0) if ctx.needs_input_grad[0] else None
        dd = None
        if ctx.needs_input_grad[1]:
            dd = torch.addcmul(torch.mul(g, c).neg_(), gm, q, value=-1.0)
            dd.addcmul_(big_g * c * inv * 2.0, d)
        return dq, dd, None


class _NumbaVNLeakyReLU(torch.autograd.Function):
    """:class:`_VNLeakyReLU` on ``qd = [q | d]`` ``(..., 3, 2C)`` with the numba kernels
    (:mod:`equiform.stages.numba_kernels`): one pass forward, one pass backward, only ``qd``
    saved, and the gradient written as one tensor (no copy to join two halves)."""

    @staticmethod
    def forward(ctx, qd: torch.Tensor, negative_slope: float) -> torch.Tensor:  # type: ignore[override]
        ctx.negative_slope = negative_slope
        ctx.save_for_backward(qd)
        return numba_kernels.relu_forward(qd, negative_slope)

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        (qd,) = ctx.saved_tensors
        return numba_kernels.relu_backward(qd, g, ctx.negative_slope), None


def vn_leaky_relu_stacked(qd: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """:func:`vn_leaky_relu` of ``qd = [q | d]`` ``(..., 3, 2C)`` (one matmul's output) → ``(..., 3, C)``."""
    if numba_kernels.relu_applies(qd):
        if torch.is_grad_enabled() and qd.requires_grad:
            return _NumbaVNLeakyReLU.apply(qd, negative_slope)
        return numba_kernels.relu_forward(qd, negative_slope)
    return vn_leaky_relu(*qd.split(qd.shape[-1] // 2, dim=-1), negative_slope)


def vn_leaky_relu(q: torch.Tensor, d: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """The VN nonlinearity on features ``q`` and directions ``d``, both ``(..., 3, C)``: where ``q``
    points against ``d`` (``<q, d> < 0``), ``1 - negative_slope`` of its component along ``d`` is
    removed. Equal to :func:`vn_leaky_relu_reference`, in fewer memory passes."""
    if torch.is_grad_enabled() and (q.requires_grad or d.requires_grad):
        return _VNLeakyReLU.apply(q, d, negative_slope)
    dot = _axis_dot(q, d)
    c = dot.clamp_(max=0.0).mul_(1.0 - negative_slope).div_(_axis_dot(d, d).add_(_EPS))
    return torch.addcmul(q, c, d, value=-1.0)


class VNLinearAct(nn.Module):
    """The authors' VN layer ("VNLA"): a VN-Linear ``q = x W`` (``Cin → Cout``), then a
    VN-(Leaky)ReLU whose direction is a VN-Linear of the *output*, ``d = q U`` (``Cout → Cout``).

    This is the layer of the Vector Neurons code base's ``VNLinearAndLeakyReLU`` without batch
    norm, which the authors' network uses (``Cin·Cout + Cout²`` parameters, as in the authors' code). It differs
    from :class:`VNLeakyReLU`, whose direction is a map of the input (``2·Cin·Cout`` parameters).

    ``forward(x, global_feature)`` computes the layer on ``[x; g]`` (channels concatenated, ``g``
    broadcast over points) without building the concatenation: ``[x; g] W = x W_x + g W_g``, so
    the ``g`` half of the matmul runs once per cloud instead of once per point.
    """

    def __init__(self, in_channels: int, out_channels: int, negative_slope: float = 0.0) -> None:
        super().__init__()
        self.linear = VNLinear(in_channels, out_channels, gain=2**0.5)  # He gain: the ReLU halves the energy
        self.direction = VNLinear(out_channels, out_channels)
        self.negative_slope = negative_slope
        self.in_channels, self.out_channels = in_channels, out_channels

    def forward(self, x: torch.Tensor, global_feature: torch.Tensor | None = None) -> torch.Tensor:
        """``x (..., N, 3, Cx)`` (and ``global_feature (..., 1, 3, Cin - Cx)``) → ``(..., N, 3, Cout)``."""
        w = self.linear.weight.to(x.dtype)
        u = self.direction.weight.to(x.dtype)
        if self.in_channels < self.out_channels and global_feature is None:
            # narrow input (the graph layer, 3 channels): d = x (W U), so both maps are one matmul
            # over the narrow input instead of a Cout x Cout matmul over the wide output
            return vn_leaky_relu_stacked(x @ torch.cat([w, w @ u], dim=1), self.negative_slope)
        if global_feature is not None:
            cx = x.shape[-1]
            q = (x @ w[:cx]).add_(global_feature @ w[cx:])
        else:
            q = x @ w
        # [q | d] as one tensor: the nonlinearity then reads one buffer and writes one gradient
        return vn_leaky_relu_stacked(torch.cat([q, q @ u], dim=-1), self.negative_slope)


def graph_features(points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
    """Edge features for a centred cloud: ``(B, N, 3)``, ``(B, N, k)`` → ``(B, N, k, 3, 3)``.

    Channels: ``x_j - x_i``, ``x_i`` and ``x_j × x_i``; all rotate with the cloud (the cloud is
    centred, so ``x_i`` and the cross product are translation-free).
    """
    nbr = gather_points(points, neighbor_idx)  # (B, N, k, 3)
    centre = points.unsqueeze(2).expand_as(nbr)
    return torch.stack([nbr - centre, centre, torch.cross(nbr, centre, dim=-1)], dim=-1)


class _EdgeMeanVNLeakyReLU(torch.autograd.Function):
    """``mean_k VNLeakyReLU(F_e)`` over the ``k`` edges of each point, without materialising the
    ``(P, k, 3, 2C)`` features of all edges at once.

    ``F (P, k, 3, Cin)`` edge features and the layer's two maps stacked as ``w (Cin, 2C)``
    (``[feature | direction]``) → ``(P, 3, C)``. Same function as ``graph(F).mean(dim=1)`` with
    :class:`VNLeakyReLU`. Only ``F`` and ``w`` are saved; the backward recomputes each edge's ``q``
    and ``d`` (``Cin`` is the narrow graph input, so that is cheap) instead of keeping them.
    On CPU the numba kernels (:func:`equiform.stages.numba_kernels.edge_mean_forward`) keep one
    edge in registers; elsewhere (and where ``F`` needs a gradient) PyTorch ops run over ``chunk``
    points at a time, so their temporaries stay in cache, with the mean of ``q`` computed once per
    point as ``mean_k(F) W_q``.
    """

    @staticmethod
    def forward(ctx, feats: torch.Tensor, w: torch.Tensor, negative_slope: float, chunk: int) -> torch.Tensor:  # type: ignore[override]
        ctx.negative_slope, ctx.chunk = negative_slope, chunk
        if numba_kernels.edge_mean_applies(feats, w):
            ctx.save_for_backward(feats, w)
            return numba_kernels.edge_mean_forward(feats, w, negative_slope)
        p, k, _, cin = feats.shape
        c = w.shape[1] // 2
        mean_feats = feats.mean(dim=1)  # (P, 3, Cin)
        out = mean_feats @ w[:, :c]
        for a in range(0, p, chunk):
            q, d = (feats[a : a + chunk] @ w).split(c, dim=-1)
            coef = _axis_dot(q, d).clamp_(max=0.0).mul_((1.0 - negative_slope) / k).div_(_axis_dot(d, d).add_(_EPS))
            out[a : a + chunk].sub_((d * coef).sum(dim=1))
        ctx.save_for_backward(feats, w)
        return out

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        feats, w = ctx.saved_tensors
        slope, chunk = ctx.negative_slope, ctx.chunk
        if numba_kernels.edge_mean_applies(feats, w):
            return None, numba_kernels.edge_mean_weight_grad(feats, w, slope, g) if ctx.needs_input_grad[1] else None, None, None
        p, k, _, cin = feats.shape
        c = w.shape[1] // 2
        g = g.contiguous()
        need_feats, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        dw = torch.zeros_like(w) if need_w else None
        dfeats = torch.empty_like(feats) if need_feats else None
        if need_w:
            dw[:, :c] = feats.mean(dim=1).reshape(-1, cin).T @ g.reshape(-1, c)
        grad_qd = None
        for a in range(0, p, chunk):
            f = feats[a : a + chunk]
            qd = f @ w
            q, d = qd.split(c, dim=-1)
            gk = g[a : a + chunk].unsqueeze(1)  # (pc, 1, 3, C): the same output gradient for every edge
            inv = _axis_dot(d, d).add_(_EPS).reciprocal_()
            dot = _axis_dot(q, d)
            m = (dot < 0).to(q.dtype).mul_((1.0 - slope) / k).mul_(inv)  # d(coef/k)/d<q, d>
            coef = m * dot  # (1 - s) min(<q, d>, 0) / (|d|² + eps) / k
            gd = _axis_dot(gk, d)  # <g, d> per edge
            grad_dot = gd.mul(m).neg_()
            if grad_qd is None or grad_qd.shape != qd.shape:
                grad_qd = torch.empty_like(qd)
            dq, dd = grad_qd.split(c, dim=-1)
            torch.mul(d, grad_dot, out=dq)
            torch.mul(q, grad_dot, out=dd)
            dd.addcmul_(d, gd.mul_(coef).mul_(inv).mul_(2.0))
            dd.addcmul_(gk, coef, value=-1.0)
            if need_w:
                dw.add_(f.reshape(-1, cin).T @ grad_qd.reshape(-1, 2 * c))
            if need_feats:
                dfeats[a : a + chunk] = grad_qd @ w.T
        if need_feats:
            dfeats.add_((g @ w[:, :c].T).unsqueeze(1), alpha=1.0 / k)
        return dfeats, dw, None, None


def edge_mean_chunk(device: torch.device) -> int:
    """Points per chunk of :class:`_EdgeMeanVNLeakyReLU`'s PyTorch path: small on CPU, where the
    chunk's edge temporaries must stay in cache (of 32 to 8,192 points, 128 was the fastest at
    k = 10, C = 48, B = 32 on this project's 2-core CPU), everything at once on accelerators (one
    launch per op)."""
    return 128 if device.type == "cpu" else 1 << 30


class VNPointNetwork(nn.Module):
    """Centred cloud ``(B, N, 3)`` → per-cloud equivariant features ``(B, 3, C)``.

    A graph layer on k-nearest-neighbour edge features (one kNN per cloud), then ``num_blocks``
    per-point VN blocks that each see their input concatenated with its mean over points, then
    the concatenation of all block outputs mapped back to ``C`` channels and averaged over points.

    :meth:`forward` computes this with less memory traffic and fewer flops than the layer-by-layer
    :meth:`forward_reference` (the same function, ``tests/test_fast_layers.py``): the graph layer
    and its mean over neighbours without the edges' features in memory
    (:class:`_EdgeMeanVNLeakyReLU`), each block's ``[h, mean(h)] W`` as ``h W_h + mean(h) W_g``
    (the mean half once per cloud: half the blocks' matmul flops), and the nonlinearity in one
    pass each way (:func:`vn_leaky_relu_stacked`).
    """

    def __init__(self, channels: int = 48, k: int = 10, num_blocks: int = 4, negative_slope: float = 0.0) -> None:
        super().__init__()
        self.k = k
        self.graph = VNLeakyReLU(3, channels, negative_slope)
        self.blocks = nn.ModuleList(VNLeakyReLU(2 * channels, channels, negative_slope) for _ in range(num_blocks))
        self.fuse = VNLeakyReLU(num_blocks * channels, channels, negative_slope)
        self.channels = channels

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        b, n, _ = points.shape
        k = min(self.k, n)  # tiny clouds: use every point as a neighbour
        _, idx = knn(points.detach(), points.detach(), k)
        feats = graph_features(points, idx).reshape(b * n, k, 3, 3)
        w = _stacked_weight(self.graph, points.dtype)
        chunk = edge_mean_chunk(points.device)
        h = _EdgeMeanVNLeakyReLU.apply(feats, w, self.graph.negative_slope, chunk).reshape(b, n, 3, -1)
        outs = []
        for block in self.blocks:
            h = block_with_cloud_mean(block, h)
            outs.append(h)
        return self.fuse(torch.cat(outs, dim=-1)).mean(dim=1)

    def forward_reference(self, points: torch.Tensor) -> torch.Tensor:
        """The layer-by-layer computation (main at 18110a8) that :meth:`forward` must equal."""
        k = min(self.k, points.shape[1])
        _, idx = knn(points.detach(), points.detach(), k)
        h = self.graph(graph_features(points, idx)).mean(dim=2)  # (B, N, 3, C)
        outs = []
        for block in self.blocks:
            h = block(torch.cat([h, h.mean(dim=1, keepdim=True).expand_as(h)], dim=-1))
            outs.append(h)
        return self.fuse(torch.cat(outs, dim=-1)).mean(dim=1)


def block_with_cloud_mean(block: VNLeakyReLU, h: torch.Tensor) -> torch.Tensor:
    """``block([h, mean_N(h)])`` for ``h (B, N, 3, C)`` without the concatenation:
    ``[h, g] W = h W_h + g W_g``, the ``g`` half once per cloud."""
    c = h.shape[-1]
    w = _stacked_weight(block, h.dtype)
    qd = (h @ w[:c]).add_(h.mean(dim=1, keepdim=True) @ w[c:])
    return vn_leaky_relu_stacked(qd, block.negative_slope)


def normalized_graph_features(points: torch.Tensor, neighbor_idx: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """The authors' edge features: ``(B, N, 3)`` centred cloud, ``(B, N, k)`` → ``(B, N, k, 3, 3)``.

    With ``n_ij`` the neighbours of point ``i`` (the query included) and ``mu_i`` their mean,
    ``ñ_ij = (n_ij - mu_i) / (sigma + eps)``, ``sigma`` one unbiased std per sample over all
    ``N·k·3`` entries of ``n - mu``. Channels: ``[x̂_i × ñ_ij, ñ_ij - x_i, x_i]`` with ``x`` the raw
    centred coordinates and ``x̂ = x / |x|``.

    ``n - mu`` has zero mean by construction (per point and coordinate), so its unbiased std is
    ``sqrt(sum (n - mu)² / (count - 1))``: written that way, ``sigma`` is a rotation-invariant
    sum of squares and not a subtraction of a rounding-level mean that depends on the axes.
    """
    b, n, k = neighbor_idx.shape
    nbr = gather_points(points, neighbor_idx)  # (B, N, k, 3)
    rel = nbr - nbr.mean(dim=2, keepdim=True)
    count = max(n * k * 3, 2)
    sigma = (rel.square().sum(dim=(1, 2, 3)) / (count - 1)).sqrt()  # (B,)
    rel = rel / (sigma + eps).view(b, 1, 1, 1)
    x = points.unsqueeze(2)  # (B, N, 1, 3)
    # a point at the centroid has no direction: x̂ = 0 there (x / max(|x|, tiny) stays equivariant)
    x_hat = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)
    cross = torch.cross(x_hat.expand_as(rel), rel, dim=-1)
    return torch.stack([cross, rel - x, x.expand_as(rel)], dim=-1)


class PaperVNPointNetwork(nn.Module):
    """The authors' VN network (57,744 parameters at the defaults).

    Centred cloud ``(B, N, 3)`` → ``(B, 3, C)``: :func:`normalized_graph_features` over the ``k``
    nearest neighbours, :class:`VNLinearAct` ``3 → C`` and a mean over the neighbours; then
    ``num_blocks`` blocks of two layers each, ``y = VNLA(C → C)(h)``,
    ``h = VNLA(2C → C)([y; mean_N(y)])``; the block outputs concatenated (``num_blocks·C``), a
    VN-Linear to ``C`` (no activation), and the mean over points.

    Implementation notes (same function, less work): the global-mean half of each second layer
    runs once per cloud (:class:`VNLinearAct` ``global_feature``), and the final VN-Linear is
    applied after the mean over points (a linear map commutes with the mean).
    """

    def __init__(self, channels: int = 48, k: int = 10, num_blocks: int = 4, negative_slope: float = 0.0) -> None:
        super().__init__()
        self.k = k
        self.channels = channels
        self.graph = VNLinearAct(3, channels, negative_slope)
        self.blocks = nn.ModuleList(
            nn.ModuleList(
                [VNLinearAct(channels, channels, negative_slope), VNLinearAct(2 * channels, channels, negative_slope)]
            )
            for _ in range(num_blocks)
        )
        self.fuse = VNLinear(num_blocks * channels, channels)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        k = min(self.k, points.shape[1])  # tiny clouds: use every point as a neighbour
        _, idx = knn(points.detach(), points.detach(), k)
        h = self.graph(normalized_graph_features(points, idx)).mean(dim=2)  # (B, N, 3, C)
        pooled = []
        for first, second in self.blocks:
            y = first(h)
            h = second(y, y.mean(dim=1, keepdim=True))
            pooled.append(h.mean(dim=1))  # (B, 3, C)
        return self.fuse(torch.cat(pooled, dim=-1))


class VNFrameRegressor(nn.Module):
    """Equivariant features ``(B, 3, C)`` → two equivariant vectors ``(B, 3, 2)``.

    ``direction_from_output=True`` uses the authors' :class:`VNLinearAct` layers (426,720
    parameters at the defaults, as in the authors' code) instead of :class:`VNLeakyReLU`.
    """

    def __init__(
        self,
        channels: int = 48,
        hidden: tuple[int, ...] = (480, 240),
        negative_slope: float = 0.2,
        direction_from_output: bool = False,
    ) -> None:
        super().__init__()
        dims = [channels, *hidden]
        layer = VNLinearAct if direction_from_output else VNLeakyReLU
        self.layers = nn.Sequential(*(layer(a, b, negative_slope) for a, b in zip(dims[:-1], dims[1:])))
        self.out = VNLinear(dims[-1], 2)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.out(self.layers(features))
