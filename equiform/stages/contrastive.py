"""Equivariant contrastive stage (paper §IV-C): training-only regularizer of the VN features.

For the reference step's centred cloud ``X`` the encoder gives equivariant features ``Ψ(X)``
(``(B, 3, C)``). An augmented view ``aug X = crop/drop/insert(jitter(R X))`` should map to
``R Ψ(X)``: the positive pair is ``(Ψ(aug X), R Ψ(X))``, the other samples of the batch are the
negatives, and the loss is InfoNCE on cosine similarities (both directions averaged).

Deviations from the authors' code, on purpose (their behaviour stays selectable):
- dropout really removes points (``dropout_mode="remove"``); the authors moved them to the
  origin (``"to_origin"``), which adds a spurious cluster at the centroid;
- the crop removes a contiguous region holding ``crop`` of the points; the authors' crop box was
  too small to touch more than ~0.01% of the points (``crop=0.0001`` reproduces that);
- jitter is given in metres: ``jitter_std=0.03`` is the paper's σ = 0.1 in the normalized units
  where the 0.6 m workspace spans [-1, 1].
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

import torch
import torch.nn.functional as F
from torch import nn

from equiform.geometry.neighbors import knn
from equiform.geometry.rotations import random_rotation, random_yaw_rotation
from equiform.geometry.sampling import gather_points
from equiform.geometry.transforms import apply_rotation

if TYPE_CHECKING:
    from equiform.stages.encoders import EquivariantEncoder


def info_nce(anchor: torch.Tensor, positive: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE over a batch: ``(B, D)``, ``(B, D)``; row ``i`` of each is a positive pair."""
    a, p = F.normalize(anchor, dim=-1), F.normalize(positive, dim=-1)
    logits = a @ p.T / temperature
    target = torch.arange(a.shape[0], device=a.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


class EquivariantContrastive(nn.Module):
    """InfoNCE between ``Ψ(aug X)`` and ``R Ψ(X)``.

    Args:
        temperature: InfoNCE temperature τ.
        weight: multiplies the loss before it is added to the action loss.
        max_angle_deg: augmentation rotation; SO(3) encoders draw uniform rotations, SO(2)
            encoders yaws in ``±max_angle_deg``.
        jitter_std: Gaussian jitter per coordinate, metres.
        crop: fraction of points removed as one contiguous region (the nearest neighbours of a
            random point).
        dropout: fraction of the remaining points removed at random.
        insert: fraction of new points inserted near random existing ones (``insert_std`` metres).
        dropout_mode: ``"remove"`` or the authors' ``"to_origin"``.
    """

    def __init__(
        self,
        temperature: float = 0.1,
        weight: float = 0.1,
        max_angle_deg: float = 180.0,
        jitter_std: float = 0.03,
        crop: float = 0.1,
        dropout: float = 0.1,
        insert: float = 0.1,
        insert_std: float = 0.005,
        dropout_mode: Literal["remove", "to_origin"] = "remove",
    ) -> None:
        super().__init__()
        for name, value in (("crop", crop), ("dropout", dropout), ("insert", insert)):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"EquivariantContrastive: {name} must be in [0, 1), got {value}")
        if crop + dropout >= 1.0:
            raise ValueError(f"EquivariantContrastive: crop + dropout must leave points, got {crop} + {dropout}")
        if dropout_mode not in ("remove", "to_origin"):
            raise ValueError(f"EquivariantContrastive: dropout_mode must be 'remove' or 'to_origin', got {dropout_mode!r}")
        self.temperature, self.weight = temperature, weight
        self.max_angle = math.radians(max_angle_deg)
        self.jitter_std, self.crop, self.dropout, self.insert, self.insert_std = jitter_std, crop, dropout, insert, insert_std
        self.dropout_mode = dropout_mode

    def augment(
        self, centred: torch.Tensor, group: Literal["SO3", "SO2"], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Centred clouds ``(B, N, 3)`` → augmented clouds ``(B, N', 3)`` and their rotations ``(B, 3, 3)``."""
        b, n, _ = centred.shape
        dev, dt = centred.device, centred.dtype

        def rand(*shape: int) -> torch.Tensor:
            return torch.rand(shape, generator=generator, device=dev, dtype=dt)

        def randn(*shape: int) -> torch.Tensor:
            return torch.randn(shape, generator=generator, device=dev, dtype=dt)

        if group == "SO3":
            R = random_rotation((b,), generator=generator, dtype=dt, device=dev)
        else:
            R = random_yaw_rotation((b,), max_angle=self.max_angle, generator=generator, dtype=dt, device=dev)
        x = apply_rotation(R, centred) + self.jitter_std * randn(b, n, 3)

        n_crop, n_drop = int(round(self.crop * n)), int(round(self.dropout * n))
        score = rand(b, n)  # lower = kept; the crop region and the n_drop highest scores go
        if n_crop > 0:
            seed = gather_points(x, (rand(b, 1) * n).long().clamp_max(n - 1))
            _, region = knn(seed.detach(), x.detach(), n_crop)  # (B, 1, n_crop): a contiguous patch
            score = score.scatter(1, region[:, 0], 2.0)
        order = score.argsort(dim=1)
        n_keep = n - n_crop - n_drop
        if self.dropout_mode == "to_origin":
            dropped = order[:, n_keep : n_keep + n_drop]
            x = x.scatter(1, dropped.unsqueeze(-1).expand(-1, -1, 3), 0.0)
            n_keep += n_drop
        x = gather_points(x, order[:, :n_keep].sort(dim=1).values)

        n_ins = int(round(self.insert * n))
        if n_ins > 0:
            src = (rand(b, n_ins) * x.shape[1]).long().clamp_max(x.shape[1] - 1)
            x = torch.cat([x, gather_points(x, src) + self.insert_std * randn(b, n_ins, 3)], dim=1)
        return x, R

    def loss(self, encoder: EquivariantEncoder, centred: torch.Tensor, features: torch.Tensor | None) -> torch.Tensor:
        """Weighted InfoNCE for the centred reference clouds ``(B, N, 3)`` and their ``Ψ(X) (B, 3, C)``."""
        if features is None:
            features = encoder.equivariant_features(centred)
        aug, R = self.augment(centred, encoder.group)
        z_aug = encoder.equivariant_features(aug)
        z_ref = R @ features
        return self.weight * info_nce(z_aug.flatten(1), z_ref.flatten(1), self.temperature)
