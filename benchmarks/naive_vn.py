"""A straightforward (B, C, 3, N, k)-layout implementation of the same VN point network.

This is the layout of the original Vector Neurons code base and the authors' fork: channels
first, so every VN-Linear is a ``Linear`` applied after moving the channel axis last and back.
It exists only so ``stages_benchmark.py`` can time our channels-last network against it in one
process; it loads the weights of an ``equiform.stages.vn.VNPointNetwork`` and is checked to
produce the same output.
"""

from __future__ import annotations

import torch
from torch import nn

from equiform.geometry.neighbors import knn
from equiform.stages.vn import VNPointNetwork

_EPS = 1e-8


class NaiveVNLeakyReLU(nn.Module):
    def __init__(self, cin: int, cout: int, negative_slope: float) -> None:
        super().__init__()
        self.map_to_feat = nn.Linear(cin, cout, bias=False)
        self.map_to_dir = nn.Linear(cin, cout, bias=False)
        self.negative_slope = negative_slope

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, C, 3, ...)``."""
        p = self.map_to_feat(x.transpose(1, -1)).transpose(1, -1)
        d = self.map_to_dir(x.transpose(1, -1)).transpose(1, -1)
        dot = (p * d).sum(2, keepdim=True)
        mask = (dot >= 0).float()
        d_norm_sq = (d * d).sum(2, keepdim=True)
        relu = mask * p + (1 - mask) * (p - (dot / (d_norm_sq + _EPS)) * d)
        return self.negative_slope * p + (1 - self.negative_slope) * relu


class NaiveVNPointNetwork(nn.Module):
    def __init__(self, reference: VNPointNetwork) -> None:
        super().__init__()
        c, slope = reference.channels, reference.graph.negative_slope
        self.k = reference.k
        self.graph = NaiveVNLeakyReLU(3, c, slope)
        self.blocks = nn.ModuleList(NaiveVNLeakyReLU(2 * c, c, slope) for _ in reference.blocks)
        self.fuse = NaiveVNLeakyReLU(len(reference.blocks) * c, c, slope)
        pairs = [(self.graph, reference.graph), *zip(self.blocks, reference.blocks), (self.fuse, reference.fuse)]
        with torch.no_grad():
            for naive, ours in pairs:
                naive.map_to_feat.weight.copy_(ours.feature.weight.T)
                naive.map_to_dir.weight.copy_(ours.direction.weight.T)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` → ``(B, 3, C)``."""
        b, n, _ = points.shape
        _, idx = knn(points.detach(), points.detach(), self.k)
        x = points.transpose(1, 2)  # (B, 3, N)
        nbr = torch.stack([x[i][:, idx[i]] for i in range(b)])  # (B, 3, N, k)
        centre = x.unsqueeze(-1).expand_as(nbr)
        cross = torch.cross(nbr, centre, dim=1)
        feat = torch.stack([nbr - centre, centre, cross], dim=1)  # (B, 3ch, 3, N, k)
        h = self.graph(feat).mean(-1)  # (B, C, 3, N)
        outs = []
        for block in self.blocks:
            h = block(torch.cat([h, h.mean(-1, keepdim=True).expand_as(h)], dim=1))
            outs.append(h)
        return self.fuse(torch.cat(outs, dim=1)).mean(-1).transpose(1, 2)  # (B, 3, C)
