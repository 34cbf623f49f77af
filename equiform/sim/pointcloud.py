"""World-frame point clouds of MuJoCo cameras: GL-rendered depth or CPU ray casting.

Two backends give the same kind of cloud (same cameras, intrinsics, pixel grid, crop box, padding
and farthest point sampling); they differ in how each pixel's depth is found:

- ``"render"`` (:class:`DepthPointCloud`): ``mujoco.Renderer`` draws metric depth for each camera
  (one GL context shared by all cameras). With software GL (Mesa llvmpipe) drawing the visual
  meshes dominates the cost of a step.
- ``"raycast"`` (:class:`RayCastPointCloud`): ``mujoco.mj_multiRay`` casts one ray per pixel from
  each camera against the model's geoms, on the CPU, with no GL at all (a GL renderer is made only
  for the colours of ``rgb=True``). It hits the geom groups in :data:`RAYCAST_GEOM_GROUPS`
  (robosuite's collision geoms, group 0): the rendered cameras draw groups 0-2 (MuJoCo's default
  ``mjvOption``), and robosuite's collision meshes enclose its detailed visual meshes, so the
  nearest surface is mostly the collision one in both; the agreement is measured in
  ``benchmarks/sim_benchmark.py`` and asserted in ``tests/test_sim_raycast.py``.

Pixel ``(row i, col j)`` is back-projected through its *centre* ``(j + 0.5, i + 0.5)``: the
renderer reads a resolved (non-MSAA-sample) buffer, so integer pixel corners would put planes
several millimetres off (multisample anti-aliasing blends depths at object edges); the ray caster uses the same centres. Then: crop
to the workspace box, pad by duplicates when fewer than ``num_points`` survive, farthest point
sampling to ``num_points``.
"""

from __future__ import annotations

import atexit
import copy
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Union

try:
    import mujoco
except ModuleNotFoundError as err:  # the core install
    from equiform.errors import MissingExtraError

    raise MissingExtraError("sim", err.name, "simulation (MuJoCo point clouds)") from err
import numpy as np
import torch

from equiform.errors import UserInputError
from equiform.geometry.clouds import WorkspaceBox, crop_and_sample  # noqa: F401  (the sim's crop, re-exported)
from equiform.geometry.neighbors import knn
from equiform.sim.cloud_backends import check_cloud_backend
from equiform.sim.gl import gl_error

# Renderers still open at interpreter exit are closed while the GL library is alive (otherwise
# their __del__ runs after EGL teardown and prints tracebacks).
_OPEN: "weakref.WeakSet[DepthPointCloud | RayCastPointCloud]" = weakref.WeakSet()


_DEPTH_SKIPPED_EFFECTS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX)


def camera_scene_option() -> mujoco.MjvOption:
    """MuJoCo's default visual options without sites. robosuite's sites are fully transparent
    (alpha 0: invisible in colour) but still write depth, so a depth camera saw, e.g., the grip
    site's cylinder as a line of points from the gripper down to the table (measured: up to 90 of
    an 84x84 camera's in-box pixels, 2-4 cm in front of the true surface). No real camera sees them."""
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0
    return option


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


def camera_ids(model: mujoco.MjModel, cameras: Sequence[str]) -> list[int]:
    """Model ids of the named cameras, in order.

    Raises:
        KeyError: a camera name that the model does not have (the message lists those it has).
    """
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    ids = []
    for cam in cameras:
        if cam not in names:
            raise KeyError(f"point cloud: camera {cam!r} is not in the model; it has {names}")
        ids.append(names.index(cam))
    return ids


def pixel_rays(model: mujoco.MjModel, camera_id: int, size: int) -> np.ndarray:
    """Camera-frame ray through each pixel centre of a ``size x size`` image, row-major:
    ``(size², 3)`` float64, scaled so that z = -1 (MuJoCo cameras look along -z with +y up).

    A ray times the metric depth of its pixel (the distance along the optical axis, what the
    depth renderer returns) is the camera-frame point, and a world-frame ray ``R @ ray`` cast from
    the camera position hits at parameter ``t`` = that depth.
    """
    jj, ii = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[camera_id]) / 2)
    rays = np.stack([(jj - size / 2) / f, -(ii - size / 2) / f, -np.ones_like(jj)], axis=-1)
    return rays.reshape(-1, 3)


def opencv_calibration(model: mujoco.MjModel, data: mujoco.MjData, camera_id: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A MuJoCo camera as a calibrated camera of the real world: its ``(3, 3)`` intrinsics ``K`` for
    a ``size x size`` image and its ``(4, 4)`` camera-to-world pose in OpenCV axes (x right, y down,
    z forward; MuJoCo's camera looks along -z with +y up), the same rays as :func:`pixel_rays`."""
    f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[camera_id]) / 2)
    K = np.array([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = data.cam_xmat[camera_id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = data.cam_xpos[camera_id]
    return K, pose


class _CameraSelection:
    """The cameras a source fuses: all of ``cameras`` unless one is dropped (:meth:`drop_camera`)."""

    cameras: tuple[str, ...]
    camera_ids: list[int]
    _all_camera_ids: list[int]

    def drop_camera(self, name: str | None) -> None:
        """Fuse every camera but ``name`` from the next observation on (``None``: all again), as a
        rig that lost one camera would; the crop box and ``num_points`` stay, so the cloud is
        sampled from the remaining views.

        Raises:
            UserInputError: ``name`` is not one of :attr:`cameras`, or it is the only camera.
        """
        if name is not None and name not in self.cameras:
            raise UserInputError(f"--drop-camera {name!r}: not a camera of this task's cloud; it has {list(self.cameras)}")
        if name is not None and len(self.cameras) == 1:
            raise UserInputError(f"--drop-camera {name!r}: the cloud has no other camera")
        self.camera_ids = [cid for cam, cid in zip(self.cameras, self._all_camera_ids) if cam != name]


class DepthPointCloud(_CameraSelection):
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

    backend = "render"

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
        self.camera_ids = camera_ids(model, self.cameras)
        self._all_camera_ids = list(self.camera_ids)
        self._renderer: mujoco.Renderer | None = None
        try:
            self._renderer = mujoco.Renderer(model, size, size)
        except Exception as err:  # the GL stack raises assorted types (RuntimeError, ImportError, OSError)
            raise gl_error(err) from err
        _OPEN.add(self)
        _register_close_all()
        self._rays = {cid: pixel_rays(model, cid, size) for cid in self._all_camera_ids}
        self._scene_option = camera_scene_option()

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
            self._renderer.update_scene(data, camera=cid, scene_option=self._scene_option)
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
                self._renderer.update_scene(data, camera=cid, scene_option=self._scene_option)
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


#: geom groups the ray caster hits: robosuite's collision geoms (group 0). Its visual geoms
#: (group 1) are detailed meshes (~180k triangles for the Panda, pedestal and gripper, ~10x the
#: collision meshes) that mostly lie inside the collision meshes; the rendered depth cameras draw
#: both groups, so the nearest surface they see is mostly the collision one as well.
#: ``benchmarks/sim_benchmark.py --agreement`` measures the difference.
RAYCAST_GEOM_GROUPS: tuple[int, ...] = (0,)


@dataclass
class _CameraRays:
    """World-frame rays of one camera at one pose: only the pixels whose ray crosses the box."""

    pos: np.ndarray  # (3,) camera position the rays were made for
    mat: np.ndarray  # (9,) camera orientation (row-major) the rays were made for
    pixels: np.ndarray  # (n,) int64 row-major pixel indices of the kept rays
    dirs: np.ndarray  # (n * 3,) float64 world directions (z = -1 in the camera frame), C-contiguous


def rays_crossing_box(origin: np.ndarray, dirs: np.ndarray, box: WorkspaceBox) -> np.ndarray:
    """``(n,)`` bool: which rays ``origin + t * dirs`` (``t >= 0``, ``dirs`` ``(n, 3)``) pass
    through the box (slab test). A ray that misses it can only produce a point outside the crop."""
    low, high = np.asarray(box.low, dtype=np.float64), np.asarray(box.high, dtype=np.float64)
    # a zero component would make 0 * inf = nan below; 1e-300 keeps the same side without nan
    safe = np.where(np.abs(dirs) < 1e-300, 1e-300, dirs)
    t1 = (low - origin) / safe
    t2 = (high - origin) / safe
    t_in = np.minimum(t1, t2).max(axis=1)
    t_out = np.maximum(t1, t2).min(axis=1)
    return t_out >= np.maximum(t_in, 0.0)


class RayCastPointCloud(_CameraSelection):
    """The cloud of :class:`DepthPointCloud` by CPU ray casting (``mujoco.mj_multiRay``), no GL.

    Every camera keeps its intrinsics (``cam_fovy``, ``size x size`` pixels, rays through the
    pixel centres) and its pose in ``data`` (``cam_xpos``/``cam_xmat``, so the eye-in-hand camera
    follows the arm). Per camera and step, one ``mj_multiRay`` call casts the rays of the pixels
    whose ray crosses the crop box (the others can only give points that the crop drops) against
    the geoms of ``geom_groups`` (default :data:`RAYCAST_GEOM_GROUPS`, the collision geoms).
    Those rays are reused while the camera does not move (fixed cameras: computed once).

    Why a private model copy with ``body_bvhadr = -1``: ``mj_multiRay`` (mujoco 3.3.7) first
    discards geoms whose per-body bounding angles, computed from the corners of their boxes, do
    not contain a ray; for a geom close to the camera the corners do not bound it (measured: the
    eye-in-hand camera missed the gripper's own hand mesh on 15.5% of its pixels, depth 4 cm
    instead of 13 cm). With no body bounding volumes the prefilter is skipped and every ray is
    tested against every geom (as ``mj_ray`` does, still with each mesh's own BVH); the copy keeps
    the simulation's model, which collision detection uses, unchanged. Geometry changed in the
    simulation's model after construction is not seen (:class:`~equiform.sim.env.SimEnv` changes
    none).

    Args:
        model: the ``mujoco.MjModel`` (robosuite: ``env.sim.model._model``).
        cameras: camera names in the model.
        box: workspace crop box.
        size: image height = width in pixels.
        num_points: points in the output cloud.
        rgb: also return colour, ``(num_points, 6)`` [xyz, rgb in 0..1]; the colour of a point is
            the GL-rendered colour of its pixel (this option alone needs GL).
        geom_groups: geom groups (0-5) the rays hit. Planes are always hit (MuJoCo's rule).

    Raises:
        UserInputError: a geom group outside 0-5, or ``size`` / ``num_points`` < 1.
        KeyError: a camera name that the model does not have.
        GLUnavailableError: ``rgb=True`` without a headless GL backend.
    """

    backend = "raycast"

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        box: WorkspaceBox | None = None,
        size: int = 84,
        num_points: int = 1024,
        rgb: bool = False,
        geom_groups: Sequence[int] = RAYCAST_GEOM_GROUPS,
    ) -> None:
        if size < 1 or num_points < 1:
            raise UserInputError(f"point cloud: size and num_points must be >= 1, got size={size}, num_points={num_points}")
        bad = [g for g in geom_groups if not 0 <= int(g) < mujoco.mjNGROUP]
        if bad or not len(geom_groups):
            raise UserInputError(f"point cloud: geom_groups must be a non-empty list of groups 0-{mujoco.mjNGROUP - 1}, "
                                 f"got {list(geom_groups)}")
        self.model = model
        self.cameras = tuple(cameras)
        self.box = box if box is not None else WorkspaceBox.above_table((0.0, 0.0, 0.8))
        self.size = size
        self.num_points = num_points
        self.rgb = rgb
        self.geom_groups = tuple(int(g) for g in geom_groups)
        self.camera_ids = camera_ids(model, self.cameras)
        self._all_camera_ids = list(self.camera_ids)
        self._rays = {cid: pixel_rays(model, cid, size) for cid in self._all_camera_ids}
        self._geomgroup = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
        self._geomgroup[list(self.geom_groups)] = 1
        self._ray_model = copy.deepcopy(model)
        self._ray_model.body_bvhadr[:] = -1
        self._cache: dict[int, _CameraRays] = {}
        # mj_multiRay's distance cutoff acts only inside the body prefilter switched off above
        self._cutoff = float(mujoco.mjMAXVAL)
        self._renderer: mujoco.Renderer | None = None
        self._scene_option = camera_scene_option()
        if rgb:
            try:
                self._renderer = mujoco.Renderer(model, size, size)
            except Exception as err:  # the GL stack raises assorted types
                raise gl_error(err) from err
            _OPEN.add(self)
            _register_close_all()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        _OPEN.discard(self)

    def _camera_rays(self, data: mujoco.MjData, cid: int) -> _CameraRays:
        """The kept rays of camera ``cid`` at its pose in ``data`` (recomputed only when it moved)."""
        pos, mat = data.cam_xpos[cid], data.cam_xmat[cid]
        cached = self._cache.get(cid)
        if cached is not None and np.array_equal(cached.pos, pos) and np.array_equal(cached.mat, mat):
            return cached
        dirs = self._rays[cid] @ mat.reshape(3, 3).T
        keep = np.flatnonzero(rays_crossing_box(pos, dirs, self.box))
        rays = _CameraRays(pos.copy(), mat.copy(), keep, np.ascontiguousarray(dirs[keep], dtype=np.float64).reshape(-1))
        self._cache[cid] = rays
        return rays

    def _cast(self, data: mujoco.MjData, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter of the nearest hit of each ray (``dirs`` flat ``(n * 3,)``): ``(n,)``
        float64, -1 where nothing is hit."""
        n = dirs.shape[0] // 3
        dist = np.empty(n, dtype=np.float64)
        geomid = np.empty(n, dtype=np.int32)
        if n:
            mujoco.mj_multiRay(self._ray_model, data, np.array(origin, dtype=np.float64), dirs, self._geomgroup,
                               1, -1, geomid, dist, n, self._cutoff)
        return dist

    def depth_images(self, data: mujoco.MjData) -> list[np.ndarray]:
        """One ``(size, size)`` float32 depth image per camera over *all* pixels (the quantity
        :meth:`DepthPointCloud.render_depth` returns; ``inf`` where the ray hits nothing). For
        comparisons; :meth:`raw_points` casts only the rays that cross the box."""
        out = []
        for cid in self.camera_ids:
            dirs = self._rays[cid] @ data.cam_xmat[cid].reshape(3, 3).T
            dist = self._cast(data, data.cam_xpos[cid], np.ascontiguousarray(dirs).reshape(-1))
            out.append(np.where(dist >= 0, dist, np.inf).astype(np.float32).reshape(self.size, self.size))
        return out

    def raw_points(self, data: mujoco.MjData) -> np.ndarray:
        """The hit points of the rays that cross the box, all cameras, world frame: ``(M, 3|6)``
        float32 (``M`` <= cameras x size²; rays that hit nothing give no point)."""
        clouds = []
        for cid in self.camera_ids:
            rays = self._camera_rays(data, cid)
            dist = self._cast(data, rays.pos, rays.dirs)
            hit = dist >= 0
            world = rays.pos + rays.dirs.reshape(-1, 3)[hit] * dist[hit, None]
            if self.rgb:
                colour = self._render_rgb(data, cid)[rays.pixels[hit]]
                world = np.concatenate([world, colour], axis=1)
            clouds.append(world)
        return np.concatenate(clouds, axis=0).astype(np.float32)

    def _render_rgb(self, data: mujoco.MjData, cid: int) -> np.ndarray:
        """``(size², 3)`` float32 colours in 0..1 of camera ``cid`` (GL)."""
        if self._renderer is None:
            raise RuntimeError("RayCastPointCloud: renderer already closed")
        self._renderer.update_scene(data, camera=cid, scene_option=self._scene_option)
        return self._renderer.render().reshape(-1, 3).astype(np.float32) / 255.0

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        """The observation cloud: ``(num_points, 3)`` or ``(num_points, 6)`` float32, world frame."""
        return crop_and_sample(self.raw_points(data), self.box, self.num_points)


PointCloudSource = Union[DepthPointCloud, RayCastPointCloud]


def make_point_cloud(
    backend: str,
    model: mujoco.MjModel,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    box: WorkspaceBox | None = None,
    size: int = 84,
    num_points: int = 1024,
    rgb: bool = False,
) -> PointCloudSource:
    """The point-cloud source for ``backend`` (``"raycast"`` or ``"render"``; see the module doc).

    Raises:
        UserInputError: an unknown backend (the message lists the known ones).
    """
    if check_cloud_backend(backend) == "raycast":
        return RayCastPointCloud(model, cameras, box, size, num_points, rgb)
    return DepthPointCloud(model, cameras, box, size, num_points, rgb)


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each point of ``a`` ``(N, 3+)`` the Euclidean distance (metres) to its nearest point of
    ``b`` ``(M, 3+)`` (xyz only): ``(N,)`` float64, by the project's :func:`~equiform.geometry.neighbors.knn`.
    One direction of the Chamfer distance; float64 so that sub-millimetre agreement is not rounding."""
    if a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError(f"nearest_distances: empty cloud (a {a.shape}, b {b.shape})")
    ta = torch.from_numpy(np.ascontiguousarray(a[:, :3], dtype=np.float64)).unsqueeze(0)
    tb = torch.from_numpy(np.ascontiguousarray(b[:, :3], dtype=np.float64)).unsqueeze(0)
    sq, _ = knn(ta, tb, 1)
    return sq[0, :, 0].sqrt().numpy()


def chamfer_report(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Both directions of the Chamfer distance between clouds ``a`` and ``b``, in metres:
    ``{"a_to_b_mean", "a_to_b_p95", "b_to_a_mean", "b_to_a_p95"}`` (mean and 95th percentile of the
    nearest-neighbour distances of each cloud's points to the other cloud)."""
    ab, ba = nearest_distances(a, b), nearest_distances(b, a)
    return {"a_to_b_mean": float(ab.mean()), "a_to_b_p95": float(np.percentile(ab, 95)),
            "b_to_a_mean": float(ba.mean()), "b_to_a_p95": float(np.percentile(ba, 95))}
