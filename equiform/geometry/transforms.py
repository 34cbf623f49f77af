"""Rigid transforms as ``(R, t)`` pairs, pure torch.

``R`` is ``(..., 3, 3)``, ``t`` is ``(..., 3)``; the transform maps a point ``x`` to ``R x + t``.
Leading dims broadcast against each other as in ``torch.matmul``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def apply_rotation(R: Tensor, x: Tensor) -> Tensor:
    """Rotate points: ``R x`` for each of the ``N`` points.

    Args:
        R: ``(..., 3, 3)``.
        x: ``(..., N, 3)``.

    Returns:
        ``(..., N, 3)``.
    """
    # Row-vector form x @ R^T == (R @ x^T)^T, broadcasting R over the N points.
    return torch.matmul(x, R.transpose(-1, -2))


def apply_rigid(R: Tensor, t: Tensor, x: Tensor) -> Tensor:
    """Apply ``x -> R x + t`` to each of the ``N`` points.

    Args:
        R: ``(..., 3, 3)``.
        t: ``(..., 3)``.
        x: ``(..., N, 3)``.

    Returns:
        ``(..., N, 3)``.
    """
    return apply_rotation(R, x) + t[..., None, :]


def compose_rigid(R1: Tensor, t1: Tensor, R2: Tensor, t2: Tensor) -> tuple[Tensor, Tensor]:
    """``T1 o T2`` (``T2`` applied first): ``x -> R1 (R2 x + t2) + t1``.

    Args:
        R1, R2: ``(..., 3, 3)``.
        t1, t2: ``(..., 3)``.

    Returns:
        ``(R1 R2, R1 t2 + t1)``: ``(..., 3, 3)``, ``(..., 3)``.
    """
    R = torch.matmul(R1, R2)
    t = torch.matmul(R1, t2[..., None])[..., 0] + t1
    return R, t


def invert_rigid(R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of ``x -> R x + t`` (``R`` orthonormal): ``(R^T, -R^T t)``.

    Args:
        R: ``(..., 3, 3)``.
        t: ``(..., 3)``.

    Returns:
        ``(..., 3, 3)``, ``(..., 3)``.
    """
    R_inv = R.transpose(-1, -2)
    t_inv = -torch.matmul(R_inv, t[..., None])[..., 0]
    return R_inv, t_inv


def to_homogeneous(R: Tensor, t: Tensor) -> Tensor:
    """Stack ``(R, t)`` into a homogeneous matrix ``[[R, t], [0, 1]]``.

    Args:
        R: ``(..., 3, 3)``.
        t: ``(..., 3)``.

    Returns:
        ``(..., 4, 4)`` (leading dims of ``R`` and ``t`` broadcast).
    """
    lead = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    dtype = torch.promote_types(R.dtype, t.dtype)
    M = torch.zeros(lead + (4, 4), dtype=dtype, device=R.device)
    M[..., :3, :3] = R
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    return M


def from_homogeneous(M: Tensor) -> tuple[Tensor, Tensor]:
    """Split a homogeneous matrix ``(..., 4, 4)`` into ``R`` ``(..., 3, 3)`` and ``t`` ``(..., 3)``."""
    if M.ndim < 2 or M.shape[-2:] != (4, 4):
        raise ValueError(f"from_homogeneous: expected shape (..., 4, 4), got {tuple(M.shape)}")
    return M[..., :3, :3], M[..., :3, 3]
