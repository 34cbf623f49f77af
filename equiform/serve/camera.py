"""Calibrated depth cameras → the world-frame cloud a policy was trained on.

What a robot program gives: for each camera a depth image, its intrinsics ``K`` and its pose
``camera_to_world`` (the hand-eye or extrinsic calibration, OpenCV camera axes: x right, y down, z
along the optical axis). What the policy was trained on: one world-frame cloud per step, the union
of the cameras' points cropped to the workspace box and sampled to the store's point count
(:class:`CloudSpec`; the simulator's stores: the box above the table, 1,024 points, then the
policy's own denoiser samples from there). :func:`cloud_from_depth` does the one from the other::

    cam = DepthCamera(K, camera_to_world, depth_units="mm", max_range_m=1.5)   # a RealSense z16 image
    cloud = cloud_from_depth([depth_image], [cam], CloudSpec(WorkspaceBox(lo, hi), 1024))
    obs = {"point_cloud": np.stack([previous_cloud, cloud]), ...}               # (n_obs_steps, N, 3)

Depth units: ``"m"`` (float images, what renderers and most SDKs' float output give), ``"mm"``
(``uint16`` images, the RealSense / Azure Kinect raw format) or a number of metres per unit. A pixel
with depth 0, NaN or infinity has no surface and is dropped, and so is one beyond ``max_range_m``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from equiform.errors import UserInputError
from equiform.geometry.clouds import WorkspaceBox, camera_frame_points, crop_and_sample

DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}


@dataclass(frozen=True)
class DepthCamera:
    """One calibrated depth camera.

    Args:
        intrinsic: ``(3, 3)`` camera matrix ``K`` (pixels).
        camera_to_world: ``(4, 4)`` or ``(3, 4)`` pose of the camera in the world frame, OpenCV axes.
        depth_units: ``"m"``, ``"mm"`` or metres per depth unit.
        max_range_m: pixels farther than this along the optical axis are dropped (``None``: no limit).
        name: for messages.
    """

    intrinsic: np.ndarray
    camera_to_world: np.ndarray
    depth_units: str | float = "m"
    max_range_m: float | None = None
    name: str = "camera"

    def __post_init__(self) -> None:
        K = np.asarray(self.intrinsic, dtype=np.float64)
        T = np.asarray(self.camera_to_world, dtype=np.float64)
        where = f"DepthCamera {self.name!r}"
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise UserInputError(f"{where}: intrinsic must be a finite (3, 3) matrix, got shape {K.shape}")
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.allclose(K[2], [0.0, 0.0, 1.0])):
            raise UserInputError(f"{where}: intrinsic must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
        if T.shape not in ((3, 4), (4, 4)) or not np.isfinite(T).all():
            raise UserInputError(f"{where}: camera_to_world must be a finite (4, 4) or (3, 4) matrix, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise UserInputError(f"{where}: camera_to_world's rotation is not a rotation (RᵀR = I, det R = +1, to 1e-4)")
        if self.metres_per_unit <= 0 or not math.isfinite(self.metres_per_unit):
            raise UserInputError(f"{where}: depth_units must be 'm', 'mm' or metres per unit > 0, got {self.depth_units!r}")
        if self.max_range_m is not None and not self.max_range_m > 0:
            raise UserInputError(f"{where}: max_range_m must be > 0 or None, got {self.max_range_m}")
        object.__setattr__(self, "intrinsic", K)
        object.__setattr__(self, "camera_to_world", T)

    @property
    def metres_per_unit(self) -> float:
        if isinstance(self.depth_units, str):
            if self.depth_units not in DEPTH_UNITS:
                raise UserInputError(f"DepthCamera {self.name!r}: depth_units must be one of {sorted(DEPTH_UNITS)} or a number, "
                                     f"got {self.depth_units!r}")
            return DEPTH_UNITS[self.depth_units]
        return float(self.depth_units)

    def points(self, depth: np.ndarray) -> np.ndarray:
        """World-frame points ``(M, 3)`` float64 of the pixels of ``depth`` ``(H, W)`` that see a surface."""
        depth = np.asarray(depth)
        if depth.ndim != 2 or depth.size == 0:
            raise UserInputError(f"DepthCamera {self.name!r}: depth must be an (H, W) image, got shape {depth.shape}")
        if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
            raise UserInputError(f"DepthCamera {self.name!r}: depth must be a float or integer image, got {depth.dtype}")
        metres = depth.astype(np.float64) * self.metres_per_unit
        if self.max_range_m is not None:
            metres = np.where(metres <= self.max_range_m, metres, np.nan)
        cam, _ = camera_frame_points(metres, self.intrinsic)
        R, t = self.camera_to_world[:3, :3], self.camera_to_world[:3, 3]
        return cam @ R.T + t


@dataclass(frozen=True)
class CloudSpec:
    """The cloud a policy's store holds per step: world-frame points inside ``box``, ``num_points`` of them."""

    box: WorkspaceBox
    num_points: int = 1024

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise UserInputError(f"CloudSpec: num_points must be >= 1, got {self.num_points}")
        if not all(lo < hi for lo, hi in zip(self.box.low, self.box.high)):
            raise UserInputError(f"CloudSpec: the box's low corner must lie below its high corner, got {self.box}")

    @staticmethod
    def from_record(observed_cloud: Mapping[str, Any] | None, source: str = "the policy") -> CloudSpec:
        """The spec a checkpoint records (``EquiFormPolicy.observed_cloud``, also the policy server's
        ``info()["observed_cloud"]``). ``UserInputError`` when it records no crop box (a policy
        trained on a store without the ``cloud_crop`` attribute): then build ``CloudSpec(box, N)``
        for the workspace box its training clouds were cropped to."""
        crop = (observed_cloud or {}).get("crop")
        if crop is None:
            raise UserInputError(
                f"{source} records no workspace crop box for its clouds (trained on a store without the "
                f"'cloud_crop' attribute); pass CloudSpec(WorkspaceBox(low, high), num_points) yourself"
            )
        try:
            box = WorkspaceBox.from_attribute(crop, f"{source}: observed_cloud['crop']")
        except ValueError as err:
            raise UserInputError(str(err)) from None
        return CloudSpec(box, int(observed_cloud["num_points"]))  # type: ignore[index]

    @staticmethod
    def of_policy(policy: Any) -> CloudSpec:
        """:meth:`from_record` of an :class:`~equiform.model.policy.EquiFormPolicy`."""
        return CloudSpec.from_record(getattr(policy, "observed_cloud", None), "the policy")


def fused_points(depths: Sequence[np.ndarray], cameras: Sequence[DepthCamera]) -> np.ndarray:
    """The union of the cameras' world-frame points ``(M, 3)`` float64, camera by camera."""
    if len(depths) != len(cameras):
        raise UserInputError(f"cloud_from_depth: {len(depths)} depth images for {len(cameras)} cameras")
    parts = [cam.points(d) for cam, d in zip(cameras, depths)]
    return np.concatenate(parts, axis=0) if parts else np.zeros((0, 3))


def cloud_from_depth(depths: Sequence[np.ndarray], cameras: Sequence[DepthCamera], spec: CloudSpec) -> np.ndarray:
    """The policy's observation cloud ``(spec.num_points, 3)`` float32: the cameras' points fused,
    cropped to ``spec.box``, padded by duplicates when short and sampled by FPS
    (:func:`equiform.geometry.clouds.crop_and_sample`, as the simulator's stores were made); an
    all-zero cloud when no point lies in the box."""
    return crop_and_sample(fused_points(depths, cameras), spec.box, spec.num_points)
