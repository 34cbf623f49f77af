"""Encoder stage: observation → canonical frame ``(R, c)`` and conditioning features.

The policy calls an encoder in two steps, because normalization sits between them:

1. ``frame(points)`` gives, per sample, the rotation ``R (B, 3, 3)`` and translation ``c (B, 3)``
   of the canonical frame, computed in metric world coordinates;
2. the policy expresses everything in that frame and normalizes it;
3. ``features(points, state)`` turns the canonical, normalized observation into the head's
   condition ``(B, To * feature_dim)``.

``position_mode`` tells the normalizer whether positions arrive centred on the cloud centroid
(equivariant encoders) or in the world frame (DP3's identity frame).
"""

from __future__ import annotations

import torch
from torch import nn

from equiform.normalizer import PositionMode


class PointEncoder(nn.Module):
    """Interface shared by all encoders."""

    position_mode: PositionMode = "dataset"
    feature_dim: int  # per observation step

    def build(self, state_dim: int) -> None:
        """Create the layers that depend on the dataset's state width (called by the policy)."""
        raise NotImplementedError

    def frame(self, points: torch.Tensor, reference_step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``points (B, To, M, 3)`` metres → ``R (B, 3, 3)``, ``c (B, 3)``."""
        raise NotImplementedError

    def features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``points (B, To, M, 3)``, ``state (B, To, S)`` (canonical, normalized) → ``(B, To * feature_dim)``."""
        raise NotImplementedError


def _mlp(dims: list[int], layernorm: bool, final_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        last = i == len(dims) - 2
        if not last or final_activation:
            if layernorm:
                layers.append(nn.LayerNorm(b))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class MLPPointEncoder(PointEncoder):
    """DP3's encoder: per-point MLP, max-pool, projection; state MLP. Identity frame.

    Not equivariant: it sees world-frame positions (about a fixed dataset-wide centre).
    """

    position_mode: PositionMode = "dataset"

    def __init__(
        self,
        point_channels: tuple[int, ...] = (64, 128, 256),
        point_out_dim: int = 64,
        state_channels: tuple[int, ...] = (64, 64),
        use_layernorm: bool = True,
    ) -> None:
        super().__init__()
        self.point_mlp = _mlp([3, *point_channels], use_layernorm, final_activation=True)
        self.point_proj = nn.Sequential(nn.Linear(point_channels[-1], point_out_dim), nn.LayerNorm(point_out_dim))
        self.state_channels = tuple(state_channels)
        self.state_mlp: nn.Module | None = None
        self.feature_dim = point_out_dim + self.state_channels[-1]

    def build(self, state_dim: int) -> None:
        if self.state_mlp is None:
            self.state_mlp = _mlp([state_dim, *self.state_channels], layernorm=False, final_activation=False)

    def frame(self, points: torch.Tensor, reference_step: int) -> tuple[torch.Tensor, torch.Tensor]:
        b = points.shape[0]
        eye = torch.eye(3, dtype=points.dtype, device=points.device).expand(b, 3, 3)
        return eye, points.new_zeros(b, 3)

    def features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if self.state_mlp is None:
            raise RuntimeError("MLPPointEncoder.build(state_dim) must be called before use")
        b, to = points.shape[:2]
        point_feat = self.point_proj(self.point_mlp(points).amax(dim=-2))  # (B, To, F)
        state_feat = self.state_mlp(state)
        return torch.cat([point_feat, state_feat], dim=-1).reshape(b, to * self.feature_dim)
