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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # one matmul for both maps: the inputs are read once
        w = torch.cat([self.feature.weight, self.direction.weight], dim=1).to(x.dtype)
        q, d = (x @ w).split(self.feature.weight.shape[1], dim=-1)
        dot = (q * d).sum(dim=-2, keepdim=True)
        d_sq = (d * d).sum(dim=-2, keepdim=True)
        # remove (1 - slope) of the component along d where q points against d
        coef = (1.0 - self.negative_slope) * torch.clamp(dot, max=0.0) / (d_sq + _EPS)
        return q - coef * d


def graph_features(points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
    """Edge features for a centred cloud: ``(B, N, 3)``, ``(B, N, k)`` → ``(B, N, k, 3, 3)``.

    Channels: ``x_j - x_i``, ``x_i`` and ``x_j × x_i``; all rotate with the cloud (the cloud is
    centred, so ``x_i`` and the cross product are translation-free).
    """
    nbr = gather_points(points, neighbor_idx)  # (B, N, k, 3)
    centre = points.unsqueeze(2).expand_as(nbr)
    return torch.stack([nbr - centre, centre, torch.cross(nbr, centre, dim=-1)], dim=-1)


class VNPointNetwork(nn.Module):
    """Centred cloud ``(B, N, 3)`` → per-cloud equivariant features ``(B, 3, C)``.

    A graph layer on k-nearest-neighbour edge features (one kNN per cloud), then ``num_blocks``
    per-point VN blocks that each see their input concatenated with its mean over points, then
    the concatenation of all block outputs mapped back to ``C`` channels and averaged over points.
    """

    def __init__(self, channels: int = 48, k: int = 10, num_blocks: int = 4, negative_slope: float = 0.0) -> None:
        super().__init__()
        self.k = k
        self.graph = VNLeakyReLU(3, channels, negative_slope)
        self.blocks = nn.ModuleList(VNLeakyReLU(2 * channels, channels, negative_slope) for _ in range(num_blocks))
        self.fuse = VNLeakyReLU(num_blocks * channels, channels, negative_slope)
        self.channels = channels

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        k = min(self.k, points.shape[1])  # tiny clouds: use every point as a neighbour
        _, idx = knn(points.detach(), points.detach(), k)
        h = self.graph(graph_features(points, idx)).mean(dim=2)  # (B, N, 3, C)
        outs = []
        for block in self.blocks:
            h = block(torch.cat([h, h.mean(dim=1, keepdim=True).expand_as(h)], dim=-1))
            outs.append(h)
        return self.fuse(torch.cat(outs, dim=-1)).mean(dim=1)


class VNFrameRegressor(nn.Module):
    """Equivariant features ``(B, 3, C)`` → two equivariant vectors ``(B, 3, 2)``."""

    def __init__(self, channels: int = 48, hidden: tuple[int, ...] = (480, 240), negative_slope: float = 0.2) -> None:
        super().__init__()
        dims = [channels, *hidden]
        self.layers = nn.Sequential(*(VNLeakyReLU(a, b, negative_slope) for a, b in zip(dims[:-1], dims[1:])))
        self.out = VNLinear(dims[-1], 2)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.out(self.layers(features))
