"""Observation clouds from depth: the workspace crop box, crop + pad + FPS, and back-projection of
OpenCV-convention depth images.

Shared by the simulator's cameras (:mod:`equiform.sim.pointcloud`) and the dataset converters
that need no simulator (:mod:`equiform.data.robotwin`), so both build clouds the same way. NumPy in,
NumPy out; the farthest point sampling is :func:`equiform.geometry.sampling.farthest_point_sample`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from equiform.geometry.sampling import farthest_point_sample


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned crop box in the world frame (metres)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    @staticmethod
    def above_table(table_top: Sequence[float], half_xy: float = 0.3, z_low: float = 0.02, z_high: float = 0.62) -> "WorkspaceBox":
        """The authors' workspace crop: x, y = table centre ± 0.3; z from table + 0.02 (table excluded) to + 0.62."""
        x, y, z = (float(v) for v in table_top)
        return WorkspaceBox((x - half_xy, y - half_xy, z + z_low), (x + half_xy, y + half_xy, z + z_high))

    def as_attribute(self) -> dict[str, list[float]]:
        """``{"low": [x, y, z], "high": [x, y, z]}``: how a store's attributes and a checkpoint record it."""
        return {"low": [float(v) for v in self.low], "high": [float(v) for v in self.high]}

    @staticmethod
    def from_attribute(value: object, where: str) -> WorkspaceBox:
        """The inverse of :meth:`as_attribute`; ``ValueError`` naming ``where`` for anything else."""
        try:
            low, high = (np.asarray(value[k], dtype=np.float64) for k in ("low", "high"))  # type: ignore[index]
        except (TypeError, KeyError, ValueError) as err:
            raise ValueError(f"{where}: expected {{'low': [x, y, z], 'high': [x, y, z]}}, got {value!r}") from err
        if low.shape != (3,) or high.shape != (3,) or not (np.isfinite(low).all() and np.isfinite(high).all()) or not (low < high).all():
            raise ValueError(f"{where}: expected finite 3-vectors with low < high, got low {low.tolist()}, high {high.tolist()}")
        return WorkspaceBox(tuple(low.tolist()), tuple(high.tolist()))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3+) -> (N,)`` bool."""
        xyz = points[:, :3]
        return np.all((xyz >= np.asarray(self.low)) & (xyz <= np.asarray(self.high)), axis=1)


def crop_and_sample(points: np.ndarray, box: WorkspaceBox, num_points: int) -> np.ndarray:
    """Crop to ``box``, pad by duplicates when short, FPS to ``num_points``.

    Args:
        points: ``(M, C)`` with xyz first.

    Returns:
        ``(num_points, C)``; an all-zero cloud if nothing lies in the box (e.g. a camera fully
        occluded), so the episode goes on instead of crashing.
    """
    kept = points[box.contains(points)]
    if kept.shape[0] == 0:
        return np.zeros((num_points, points.shape[1]), dtype=np.float32)
    if kept.shape[0] < num_points:
        # cyclic duplicates keep the result deterministic; FPS below never picks a duplicate twice
        reps = np.resize(np.arange(kept.shape[0]), num_points)
        return kept[reps].astype(np.float32)
    xyz = torch.from_numpy(np.ascontiguousarray(kept[:, :3], dtype=np.float32)).unsqueeze(0)
    idx = farthest_point_sample(xyz, num_points)[0].numpy()
    return kept[idx].astype(np.float32)


def camera_frame_points(depth_m: np.ndarray, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the valid pixels of one depth image, OpenCV convention, and the mask
    of those pixels (row-major ``(H * W,)``).

    Pixel ``(row i, col j)`` is the ray through its centre ``(u, v) = (j + 0.5, i + 0.5)`` (image
    coordinates measured from the top-left image corner, the convention of a renderer's projection
    matrix built from ``K``); its camera-frame point is ``z * K^-1 [u, v, 1]`` (x right, y down,
    z along the optical axis). Pixels with depth ``<= 0`` or not finite (no surface) are dropped.

    Args:
        depth_m: ``(H, W)`` depth along the optical axis, metres.
        intrinsic: ``(3, 3)`` camera matrix ``K``.

    Returns:
        ``(M, 3)`` float64 points and the ``(H * W,)`` bool mask of the pixels they come from.
    """
    if depth_m.ndim != 2:
        raise ValueError(f"backproject_depth: depth must be (H, W), got shape {depth_m.shape}")
    if intrinsic.shape != (3, 3):
        raise ValueError(f"backproject_depth: intrinsic must be (3, 3), got shape {intrinsic.shape}")
    h, w = depth_m.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    z = depth_m.astype(np.float64).reshape(-1)
    valid = np.isfinite(z) & (z > 0)
    pixels = np.stack([jj.reshape(-1), ii.reshape(-1), np.ones(h * w)], axis=-1)[valid]
    return (pixels @ np.linalg.inv(intrinsic.astype(np.float64)).T) * z[valid, None], valid


def backproject_depth(depth_m: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """World-frame points of the valid pixels of one depth image (:func:`camera_frame_points`), for
    ``extrinsic = [R | t]`` world → camera: the world point of camera point ``p`` is ``R^T (p - t)``.

    Args:
        depth_m: ``(H, W)`` depth along the optical axis, metres.
        intrinsic: ``(3, 3)`` camera matrix ``K``.
        extrinsic: ``(3, 4)`` or ``(4, 4)`` world → camera ``[R | t]``.

    Returns:
        ``(M, 3)`` float64 world points, row-major pixel order.
    """
    if extrinsic.shape not in ((3, 4), (4, 4)):
        raise ValueError(f"backproject_depth: extrinsic must be (3, 4) or (4, 4), got shape {extrinsic.shape}")
    cam, _ = camera_frame_points(depth_m, intrinsic)
    R, t = extrinsic[:3, :3].astype(np.float64), extrinsic[:3, 3].astype(np.float64)
    return (cam - t) @ R
