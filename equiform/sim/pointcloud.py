"""World-frame point clouds from MuJoCo depth cameras.

Each camera renders metric depth with ``mujoco.Renderer`` (one GL context shared by all cameras).
Pixel ``(row i, col j)`` is back-projected through its *centre* ``(j + 0.5, i + 0.5)``: the
renderer reads a resolved (non-MSAA-sample) buffer, so integer pixel corners would put planes
several millimetres off (FACTS §4, MSAA pitfall). Then: crop to the workspace box, pad by
duplicates when fewer than ``num_points`` survive, farthest point sampling to ``num_points``.
"""

from __future__ import annotations

import atexit
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from equiform.geometry.sampling import farthest_point_sample
from equiform.sim.gl import gl_error

# Renderers still open at interpreter exit are closed while the GL library is alive (otherwise
# their __del__ runs after EGL teardown and prints tracebacks).
_OPEN: "weakref.WeakSet[DepthPointCloud]" = weakref.WeakSet()


_DEPTH_SKIPPED_EFFECTS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX)


_CLOSE_ALL_REGISTERED = False


def _close_all() -> None:
    for cloud in list(_OPEN):
        cloud.close()


def _register_close_all() -> None:
    """Register :func:`_close_all` once, *after* the first renderer exists: mujoco imports its GL
    backend (whose atexit hook terminates the EGL display) lazily with that renderer, and atexit
    runs hooks last-in first-out, so ours must come later to close contexts while EGL is alive."""
    global _CLOSE_ALL_REGISTERED
    if not _CLOSE_ALL_REGISTERED:
        atexit.register(_close_all)
        _CLOSE_ALL_REGISTERED = True


DEFAULT_CAMERAS = ("birdview", "agentview", "sideview", "robot0_eye_in_hand")


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned crop box in the world frame (metres)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    @staticmethod
    def above_table(table_top: Sequence[float], half_xy: float = 0.3, z_low: float = 0.02, z_high: float = 0.62) -> "WorkspaceBox":
        """FACTS §1: x, y = table centre ± 0.3; z from table + 0.02 (table excluded) to + 0.62."""
        x, y, z = (float(v) for v in table_top)
        return WorkspaceBox((x - half_xy, y - half_xy, z + z_low), (x + half_xy, y + half_xy, z + z_high))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3+) -> (N,)`` bool."""
        xyz = points[:, :3]
        return np.all((xyz >= np.asarray(self.low)) & (xyz <= np.asarray(self.high)), axis=1)


class DepthPointCloud:
    """Renders the named cameras of a MuJoCo model and fuses them into one world-frame cloud.

    Args:
        model: the ``mujoco.MjModel`` (robosuite: ``env.sim.model._model``).
        cameras: camera names in the model.
        box: workspace crop box.
        size: image height = width in pixels.
        num_points: points in the output cloud.
        rgb: also render colour and return ``(num_points, 6)`` [xyz, rgb in 0..1].

    Raises:
        GLUnavailableError: no headless GL backend (message says which package to install).
        KeyError: a camera name that the model does not have.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        box: WorkspaceBox | None = None,
        size: int = 84,
        num_points: int = 1024,
        rgb: bool = False,
    ) -> None:
        self.model = model
        self.cameras = tuple(cameras)
        self.box = box if box is not None else WorkspaceBox.above_table((0.0, 0.0, 0.8))
        self.size = size
        self.num_points = num_points
        self.rgb = rgb
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        self.camera_ids: list[int] = []
        for cam in self.cameras:
            if cam not in names:
                raise KeyError(f"point cloud: camera {cam!r} is not in the model; it has {names}")
            self.camera_ids.append(names.index(cam))
        self._renderer: mujoco.Renderer | None = None
        try:
            self._renderer = mujoco.Renderer(model, size, size)
        except Exception as err:  # the GL stack raises assorted types (RuntimeError, ImportError, OSError)
            raise gl_error(err) from err
        _OPEN.add(self)
        _register_close_all()
        # Camera-frame ray through each pixel centre, scaled so that z = -1 (MuJoCo cameras look
        # along -z with +y up); multiplying by the metric depth gives the camera-frame point.
        jj, ii = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
        self._rays: dict[int, np.ndarray] = {}
        for cid in self.camera_ids:
            f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
            rays = np.stack([(jj - size / 2) / f, -(ii - size / 2) / f, -np.ones_like(jj)], axis=-1)
            self._rays[cid] = rays.reshape(-1, 3)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        _OPEN.discard(self)

    def render_depth(self, data: mujoco.MjData) -> list[np.ndarray]:
        """One ``(size, size)`` float32 metric depth image per camera."""
        if self._renderer is None:
            raise RuntimeError("DepthPointCloud: renderer already closed")
        self._renderer.enable_depth_rendering()
        out = []
        for cid in self.camera_ids:
            self._renderer.update_scene(data, camera=cid)
            # shadows, reflections and the skybox change no depth value but cost ~16% of the render
            for flag in _DEPTH_SKIPPED_EFFECTS:
                self._renderer.scene.flags[flag] = 0
            out.append(self._renderer.render().copy())
        self._renderer.disable_depth_rendering()
        return out

    def raw_points(self, data: mujoco.MjData) -> np.ndarray:
        """All back-projected pixels of all cameras, world frame: ``(C * size², 3|6)`` float32."""
        depths = self.render_depth(data)
        colours = []
        if self.rgb:
            for cid in self.camera_ids:
                self._renderer.update_scene(data, camera=cid)
                colours.append(self._renderer.render().reshape(-1, 3).astype(np.float32) / 255.0)
        clouds = []
        for k, (cid, depth) in enumerate(zip(self.camera_ids, depths)):
            cam = self._rays[cid] * depth.reshape(-1, 1)
            R = data.cam_xmat[cid].reshape(3, 3)
            world = cam @ R.T + data.cam_xpos[cid]
            clouds.append(np.concatenate([world, colours[k]], axis=1) if self.rgb else world)
        return np.concatenate(clouds, axis=0).astype(np.float32)

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        """The observation cloud: ``(num_points, 3)`` or ``(num_points, 6)`` float32, world frame."""
        return crop_and_sample(self.raw_points(data), self.box, self.num_points)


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
