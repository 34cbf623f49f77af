"""The authors' invariant point encoder: a PointMLP-style local aggregation over every point.

The authors' "AggEncoder" (645,824 parameters at ``dim = 64``), fed the canonical cloud of each
observation step, so its output is invariant when the frame is equivariant:

1. per point ``f_i = ReLU(LN(Linear(3 → D)(x_i)))``;
2. for each point ``i`` and each of its ``k`` nearest neighbours ``j`` (the point itself
   included): ``a_ij = alpha ⊙ (f_j - f_i) / (s + 1e-5) + beta`` with ``s`` one unbiased std per
   sample over all ``(f_j - f_i)`` entries and a learnable per-channel affine ``alpha, beta``;
3. ``h_ij = LN(Linear(2D → 4D)([a_ij; f_i]))``, a residual MLP (hidden ``8D``) per pair, the max
   over the ``k`` neighbours;
4. ``LN(Linear(4D → 4D))``, a residual MLP per point, the max over points, ``LN(Linear(4D → D))``.

Almost all the arithmetic is step 3's residual MLP, two ``4D × 8D`` matmuls for every one of
the ``B·N·k`` pairs (at ``B = 64`` clouds of 256 points, ~1e11 flops forward); it cannot be
avoided without changing the function. What is avoided:

* the ``2D → 4D`` transfer layer is linear in ``[a_ij; f_i]``, so it is split into per-point
  terms, ``W_a (alpha ⊙ f_j) / (s + eps) + (W_f f_i + W_a beta + b - W_a (alpha ⊙ f_i) / (s + eps))``,
  computed on the ``N`` points and gathered, instead of a matmul over the ``N·k`` pairs;
* the neighbour gather happens once, on ``[f, W_a (alpha ⊙ f)]`` together;
* every layout is channels-last, so each linear map is one plain matmul over contiguous rows.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from equiform.errors import UserInputError
from equiform.geometry.neighbors import knn
from equiform.geometry.sampling import gather_points
from equiform.runtime import fast_bf16
from equiform.stages.layer_norm_relu import layer_norm_relu


class ResidualMLP(nn.Module):
    """``x ↦ ReLU(x + LN(Linear(ReLU(LN(Linear(x))))))`` over the last axis, ``dim → hidden → dim``."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.norm1 = nn.LayerNorm(hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the first norm fused to its ReLU (one pass each way on CPU); the in-place ReLU: add's
        # backward does not need its output, which saves a full-size temporary on the (B, N, k, 8D) pairs
        h = layer_norm_relu(self.fc1(x), self.norm1)
        return F.relu(x + self.norm2(self.fc2(h)), inplace=True)


class AggregationEncoder(nn.Module):
    """PointMLP-style encoder on all points: ``(B, N, 3) → (B, dim)``; see the module docstring.

    Args:
        dim: ``D``, the embedding width and the output width (64 in the authors' code).
        k: neighbours per point, the point itself included (10); clouds with fewer points use all.
        eps: added to the per-sample std before dividing.
        checkpoint_clouds: when training, run the pair stage (pair features, pair MLP, max over
            neighbours) in chunks of this many clouds under activation checkpointing: only each
            chunk's input is kept for the backward pass, which recomputes the chunk. The pair
            activations (~0.75 GB in bf16, 1.5 GB in float32 at batch 32) shrink to one chunk's, for
            one more forward of the pair MLP. Exact: the per-sample statistics never cross clouds.
            ``None`` (default) keeps every activation.
        bf16_training: when training, run the encoder under bf16 autocast (its matmuls on the
            ``B·N·k`` pairs are ~95 % of its flops; bf16 makes the whole encoder 2.9x faster on a
            CPU with AMX/AVX512-BF16, ``benchmarks/train_step.py``). Evaluation and prediction stay
            float32. Its input, the canonical cloud, is invariant, so equivariance is untouched.
            ``"auto"``: only where bf16 matmuls are fast (:func:`equiform.runtime.fast_bf16`: CPUs
            with AVX512-BF16/AMX, GPUs with bf16); elsewhere bf16 is emulated and slower.
    """

    def __init__(
        self, dim: int = 64, k: int = 10, eps: float = 1e-5, checkpoint_clouds: int | None = None,
        bf16_training: bool | Literal["auto"] = False,
    ) -> None:
        super().__init__()
        if dim < 1 or k < 1:
            raise UserInputError(
                f"AggregationEncoder: dim and k must be >= 1, got dim={dim}, k={k} "
                "(PaperVNCanonicalEncoder: --model.encoder.init_args.point_dim / point_k)"
            )
        if checkpoint_clouds is not None and checkpoint_clouds < 1:
            raise UserInputError(f"AggregationEncoder: checkpoint_clouds must be >= 1 or None, got {checkpoint_clouds}")
        self.dim, self.k, self.eps = dim, k, eps
        self.checkpoint_clouds = checkpoint_clouds
        if bf16_training not in (True, False, "auto"):
            raise UserInputError(f"AggregationEncoder: bf16_training must be true, false or 'auto', got {bf16_training!r} "
                                 "(PaperVNCanonicalEncoder: --model.encoder.init_args.point_bf16)")
        self.bf16_training = bf16_training
        self.embed = nn.Sequential(nn.Linear(3, dim), nn.LayerNorm(dim), nn.ReLU())
        self.alpha = nn.Parameter(torch.ones(dim))
        self.beta = nn.Parameter(torch.zeros(dim))
        self.transfer = nn.Linear(2 * dim, 4 * dim)  # input order [a_ij; f_i]
        self.transfer_norm = nn.LayerNorm(4 * dim)
        self.pair_mlp = ResidualMLP(4 * dim, 8 * dim)
        self.point_linear = nn.Linear(4 * dim, 4 * dim)
        self.point_norm = nn.LayerNorm(4 * dim)
        self.point_mlp = ResidualMLP(4 * dim, 8 * dim)
        self.out_linear = nn.Linear(4 * dim, dim)
        self.out_norm = nn.LayerNorm(dim)
        self.out_dim = dim

    def pair_features(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` → the transferred pair features ``h_ij`` ``(B, N, k, 4D)`` (step 3's input, after LN)."""
        b, n, _ = points.shape
        d = self.dim
        f = self.embed(points)  # (B, N, D)
        _, idx = knn(points.detach(), points.detach(), min(self.k, n))
        w_a, w_f = self.transfer.weight[:, :d], self.transfer.weight[:, d:]  # (4D, D) each
        p = F.linear(f, w_a * self.alpha)  # W_a (alpha ⊙ f) per point, (B, N, 4D)
        grouped = gather_points(torch.cat([f, p], dim=-1), idx)  # one gather, (B, N, k, 5D)
        f_j, p_j = grouped.split([d, 4 * d], dim=-1)
        rel = f_j - f.unsqueeze(2)
        flat = rel.reshape(b, -1)
        # (B,), unbiased as in the authors' code (a lone entry has no unbiased std: use 0 then)
        scale = 1.0 / (flat.std(dim=1, correction=1 if flat.shape[1] > 1 else 0) + self.eps)
        scale = scale.view(b, 1, 1)
        anchor = F.linear(f, w_f, self.transfer.bias + w_a @ self.beta) - p * scale  # (B, N, 4D)
        h = torch.addcmul(anchor.unsqueeze(2), p_j, scale.unsqueeze(-1))  # one fused pass over the pairs
        return self.transfer_norm(h)

    def pair_stage(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` → ``(B, N, 4D)``: pair features, the residual pair MLP, the max over neighbours."""
        # max(dim).values rather than amax: the same values, and its backward is one scatter
        # instead of amax's compare-count-divide passes over the (B, N, k, 4D) pairs
        return self.pair_mlp(self.pair_features(points)).max(dim=2).values

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Canonical cloud ``(B, N, 3)`` → invariant features ``(B, dim)`` (float32 in bf16 training)."""
        if self.training and (self.bf16_training is True or (self.bf16_training == "auto" and fast_bf16(points.device))):
            with torch.autocast(device_type=points.device.type, dtype=torch.bfloat16):
                return self._forward(points).float()
        return self._forward(points)

    def _forward(self, points: torch.Tensor) -> torch.Tensor:
        chunk = self.checkpoint_clouds
        if chunk is not None and torch.is_grad_enabled() and self.training:
            h = torch.cat([checkpoint(self.pair_stage, part, use_reentrant=False) for part in points.split(chunk)])
        else:
            h = self.pair_stage(points)  # (B, N, 4D)
        h = self.point_mlp(self.point_norm(self.point_linear(h))).max(dim=1).values  # (B, 4D)
        return self.out_norm(self.out_linear(h))
