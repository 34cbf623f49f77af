"""Expressing observations and actions in a canonical frame ``T = (R, c)`` and back.

Everything here works in metric coordinates, before normalization: a point ``x`` becomes
``R^T (x - c)``, an orientation ``Q`` becomes ``R^T Q``, a rot6d (two matrix columns) has each
column rotated, grippers are invariant. One frame per sample is shared by all observation steps
and the whole action chunk (rule 4). :mod:`equiform.model.processor` applies these to each role.
"""

from __future__ import annotations

import torch

from equiform.geometry.transforms import apply_rotation


def _per_sample(R: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Reshape ``R (B, 3, 3)`` to broadcast against ``x (B, ..., K, 3)`` (or orientations ``(B, ..., 3, 3)``)."""
    return R.reshape(R.shape[0], *([1] * (x.dim() - 3)), 3, 3)


def points_to_frame(R: torch.Tensor, c: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``x (B, ..., 3)`` world → frame: ``R^T (x - c)``."""
    c = c.reshape(c.shape[0], *([1] * (x.dim() - 2)), 3)
    return apply_rotation(_per_sample(R, x).transpose(-1, -2), x - c)


def points_from_frame(R: torch.Tensor, c: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``x (B, ..., 3)`` frame → world: ``R x + c``."""
    c = c.reshape(c.shape[0], *([1] * (x.dim() - 2)), 3)
    return apply_rotation(_per_sample(R, x), x) + c


def vectors_to_frame(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Free vectors ``(B, ..., 3)`` world → frame: ``R^T v``."""
    return apply_rotation(_per_sample(R, v).transpose(-1, -2), v)


def vectors_from_frame(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return apply_rotation(_per_sample(R, v), v)


def rotations_to_frame(R: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Orientations ``Q (B, ..., 3, 3)`` world → frame: ``R^T Q``."""
    return _per_sample(R, Q).transpose(-1, -2) @ Q
