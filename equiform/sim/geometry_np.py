"""Small numpy wrappers over :mod:`equiform.geometry.rotations` for the simulator's float64 arrays."""

from __future__ import annotations

import numpy as np
import torch

from equiform.geometry.rotations import (
    matrix_from_quat_xyzw,
    quat_xyzw_from_matrix,
    yaw_rotation,
)


def quat_xyzw_from_matrix_np(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3) -> (..., 4)`` xyzw."""
    return quat_xyzw_from_matrix(torch.from_numpy(np.asarray(R, dtype=np.float64))).numpy()


def matrix_from_quat_xyzw_np(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` xyzw ``-> (..., 3, 3)``."""
    return matrix_from_quat_xyzw(torch.from_numpy(np.asarray(q, dtype=np.float64))).numpy()


def yaw_matrix_np(angle: float) -> np.ndarray:
    """Rotation about +z by ``angle`` radians: ``(3, 3)``."""
    return yaw_rotation(torch.tensor(float(angle), dtype=torch.float64)).numpy()


def yaw_of(R: np.ndarray) -> float:
    """Heading of the x-axis of ``R (3, 3)`` in the world xy-plane (radians)."""
    return float(np.arctan2(R[1, 0], R[0, 0]))
