"""RoboTwin recorded episodes → the ``robotwin`` zarr store (two arms, Cartesian poses, 20-D actions).

No simulator is needed: the episodes already hold the end-effector poses. What RoboTwin writes,
as read in its public repositories (``RoboTwin-Platform/RoboTwin``, formerly
``TianxingChen/RoboTwin``; SAPIEN's conventions from ``haosulab/SAPIEN``):

**RoboTwin 2.0** — one HDF5 file per episode, ``data/<task>/<config>/data/episode<i>.hdf5``
(``policy/DP3/scripts/process_data.py`` reads them there). ``envs/_base_task.py::get_obs`` builds
one dict per saved frame and ``envs/utils/pkl2hdf5.py`` stacks each leaf over time::

    endpose/left_endpose    (T, 7)   x, y, z, qw, qx, qy, qz     (data_type.endpose)
    endpose/right_endpose   (T, 7)
    endpose/left_gripper    (T,)     opening in [0, 1], 1 = open
    endpose/right_gripper   (T,)
    joint_action/left_arm   (T, 6)   joint targets; left_gripper (T,); right_*; vector (T, 14)
    pointcloud              (T, N, 6) world xyz + rgb in [0, 1]   (data_type.pointcloud; else (T, 0))
    observation/<camera>/intrinsic_cv (T, 3, 3), extrinsic_cv (T, 3, 4), cam2world_gl (T, 4, 4),
                         rgb (T,) JPEG bytes, depth (T, H, W)                (data_type.depth)

- End poses: ``envs/robot/robot.py::_trans_endpose`` takes the end link's SAPIEN ``global_pose``
  (the **world** frame, the frame of the point cloud; no robot-base transform is involved), and
  ``transforms3d.quaternions.mat2quat`` orders the quaternion **(w, x, y, z)**. The pose's local +x
  axis points along the gripper: the grasp centre (``get_*_tcp_pose``) lies 0.12 m along it.
- Grippers: ``robot.py::set_gripper`` clips the value to [0, 1]; ``open_gripper`` sets 1 and
  ``close_gripper`` 0 (``is_*_gripper_open`` is ``> 0.8``).
- Point cloud: ``envs/camera/camera.py::get_pcd`` maps each camera's OpenGL ``Position`` picture
  to the world with ``cam2world_gl`` (the model matrix), crops to ``bbox`` (default
  ``[[-0.6, -0.35, 0.7401], [0.6, 0.35, 2]]`` m: the table top, at z = 0.74, is cut away), pads
  with zero rows when short and FPS-samples ``pcd_down_sample_num`` (1024) points; head camera
  only unless ``data_type.conbine``. ``task_config/demo_clean.yml`` records neither
  ``pointcloud`` nor ``depth`` by default.
- Depth: ``camera.py::get_depth`` writes ``-Position.z * 1000``: **millimetres** along the optical
  axis, float64, 0 where no surface was hit (multiplied by the alpha mask).
- Cameras: ``intrinsic_cv`` = ``get_intrinsic_matrix()`` (``K``), ``extrinsic_cv`` =
  ``get_extrinsic_matrix()`` = ``ros2cv · global_pose⁻¹``, world → camera in the OpenCV
  convention (x right, y down, z forward), ``cam2world_gl`` = ``get_model_matrix()``, camera →
  world in the OpenGL convention (x right, y up, z backward)
  (``src/sapien_renderer/camera_component.cpp``). Its projection matrix maps a camera point to
  window coordinate ``u = fx·x/z + cx`` measured from the image's left edge, so pixel column ``j``
  is centred on ``u = j + 0.5`` (same for rows), which :func:`backproject_depth` uses. Wrist
  cameras (``left_camera``, ``right_camera``) move with the arms: their matrices are per frame.
  ``task_config/_camera_config.yml``: D435 = 320 × 240, fovy 37°.

**RoboTwin 1.0** — one pickle per saved frame, ``data/<task>_<camera>_pkl/episode<i>/<j>.pkl``
(``envs/base_task.py::_take_picture`` in the 1.0 tree; ``script/pkl2zarr_dp.py`` reads them)::

    endpose        (14,)   per arm x, y, z, roll, pitch, yaw, gripper   (left, then right)
    joint_action   (14,)   per arm 6 joint targets, gripper
    pointcloud     (N, 6)  world xyz + rgb (head camera, or all four with data_type.conbine)
    observation/<head|left|right|front>_camera/{intrinsic_cv, extrinsic_cv, cam2world_gl, rgb, depth}

- ``endpose_transform`` takes the joint ``fl_joint6`` / ``fr_joint6`` ``global_pose`` (world
  frame) and SAPIEN's ``Pose.get_rpy()``, whose convention is ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``
  (``include/sapien/math/conversion.h``: ``RPYToQuat``).
- Gripper: ``open_*_gripper`` sets 0.045 and ``close_*_gripper`` 0 (the finger joint, metres;
  ``script/pkl2hdf5_rdt.py`` divides by 0.045). Later 1.0 revisions store a normalized [0, 1]
  value instead (``open_left_gripper(pos=1)``): pass ``gripper_open=1``.
- Depth and camera matrices as in 2.0 (``_get_camera_depth``: millimetres).

**What is written** (the decided ``robotwin`` layout, read by the ``robotwin`` schema preset):
``point_cloud`` (T, N, 3|6) world frame, metres; ``left_endpose`` / ``right_endpose`` (T, 7)
position + quaternion (w, x, y, z) (1.0: the RPY converted); ``left_gripper`` / ``right_gripper``
(T, 1) in [0, 1], 1 = open; ``action`` (T, 20) absolute, world frame, per arm (left, right)
``[position 3, rot6d rows 6, gripper 1]`` = the **next** frame's end pose and gripper (the last
frame repeats its own); root attribute ``rotation_encodings``. Recorded clouds are copied as they
are (xyz, plus rgb with ``rgb=True``); without one, the named cameras' depth images are
back-projected with their per-frame matrices into one world-frame cloud, cropped to RoboTwin's
``bbox`` and farthest-point sampled to ``num_points`` (:func:`equiform.geometry.clouds.crop_and_sample`).
"""

from __future__ import annotations

import os
import pickle
import re
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import zarr
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)

from datamodules.store_writer import EpisodeStoreWriter
from equiform.errors import DatasetError, MissingExtraError, UserInputError
from equiform.geometry.clouds import WorkspaceBox, backproject_depth, crop_and_sample
from equiform.geometry.rotations import (
    encode_matrix,
    matrix_from,
    matrix_from_axis_angle,
    quat_wxyz_from_matrix,
)
from equiform.model.schema import CLOUD_CROP_ATTR, ROTATION_ENCODINGS_ATTR, get_schema

RobotwinFormat = Literal["robotwin2", "robotwin1"]
CloudSource = Literal["auto", "recorded", "depth"]
FORMATS: tuple[str, ...] = ("robotwin2", "robotwin1")
CLOUD_SOURCES: tuple[str, ...] = ("auto", "recorded", "depth")
ARMS = ("left", "right")  # arm 0, arm 1 of the robotwin schema
DEFAULT_CAMERAS = ("head_camera", "left_camera", "right_camera")  # RoboTwin 2.0's head and wrist cameras
#: RoboTwin's point-cloud crop (envs/camera/camera.py, ``bbox``): the table top (z = 0.74) excluded
ROBOTWIN_CROP = WorkspaceBox((-0.6, -0.35, 0.7401), (0.6, 0.35, 2.0))
DEPTH_SCALE_M = 1e-3  # RoboTwin depth images are millimetres
ROBOTWIN1_GRIPPER_OPEN = 0.045  # RoboTwin 1.0's open finger position (metres); closed = 0
CAMERA_POSE_TOLERANCE_M = 1e-3  # extrinsic_cv and cam2world_gl must describe the same camera pose
EPISODE_RE = re.compile(r"^episode_?(\d+)(\.hdf5)?$")
STORE_SCHEMA = get_schema("robotwin")


@dataclass(frozen=True)
class CloudOptions:
    """How the stored cloud is made: the recorded ``pointcloud``, or the cameras' depth.

    ``source``: ``"recorded"`` (required), ``"depth"`` (always back-project) or ``"auto"``
    (recorded when the episode has one, else depth). ``cameras``, ``num_points`` and ``box`` apply
    to back-projected clouds; ``rgb`` keeps the recorded cloud's colours (xyz only otherwise).
    """

    source: CloudSource = "auto"
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    num_points: int = 1024
    box: WorkspaceBox = ROBOTWIN_CROP
    rgb: bool = False

    def __post_init__(self) -> None:
        if self.source not in CLOUD_SOURCES:
            raise UserInputError(f"cloud source (--cloud) must be one of {list(CLOUD_SOURCES)}, got {self.source!r}")
        if self.num_points < 1:
            raise UserInputError(f"--num-points must be >= 1, got {self.num_points}")
        if not self.cameras:
            raise UserInputError("--cameras: name at least one camera (e.g. head_camera left_camera right_camera)")
        if not all(lo < hi for lo, hi in zip(self.box.low, self.box.high)):
            raise UserInputError(f"--crop: each low must be below its high, got low {self.box.low}, high {self.box.high}")


# ------------------------------------------------------------------------------------ conversions
def quat_wxyz_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """SAPIEN's roll, pitch, yaw ``(..., 3)`` → quaternion (w, x, y, z) of ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    angles = torch.from_numpy(np.asarray(rpy, dtype=np.float64))
    about = [matrix_from_axis_angle(angles[..., i : i + 1] * torch.eye(3, dtype=torch.float64)[i]) for i in range(3)]
    return quat_wxyz_from_matrix(about[2] @ about[1] @ about[0]).numpy()


def _check_quaternions(q: np.ndarray, where: str) -> None:
    norm = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(~np.isfinite(norm) | (np.abs(norm - 1.0) > 1e-3))
    if bad.size:
        raise DatasetError(f"{where}: frame {int(bad[0])} holds a quaternion of norm {float(norm[bad[0]]):.4g}; "
                           "expected unit quaternions (w, x, y, z)")


def next_pose_actions(endposes: Sequence[np.ndarray], grippers: Sequence[np.ndarray]) -> np.ndarray:
    """Absolute actions ``(T, 10 * A)``: per arm the next frame's ``[position, rot6d rows, gripper]``
    (the last frame repeats its own), from end poses ``(T, 7)`` (xyz + quaternion w, x, y, z) and
    grippers ``(T, 1)``; computed in float64, returned as float32."""
    parts = []
    for pose, grip in zip(endposes, grippers):
        nxt = np.concatenate([pose[1:], pose[-1:]]).astype(np.float64)
        rot = matrix_from(torch.from_numpy(nxt[:, 3:7]), "quat_wxyz")
        parts += [nxt[:, :3], encode_matrix(rot, "rot6d_rows").numpy(), np.concatenate([grip[1:], grip[-1:]])]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def store_episode(endposes: Sequence[np.ndarray], grippers: Sequence[np.ndarray], cloud: np.ndarray,
                  where: str) -> dict[str, np.ndarray]:
    """One episode in the store layout (keys of the ``robotwin`` schema), validated."""
    T = cloud.shape[0]
    out: dict[str, np.ndarray] = {"point_cloud": cloud.astype(np.float32)}
    for side, pose, grip in zip(ARMS, endposes, grippers):
        if pose.shape != (T, 7) or grip.shape != (T, 1):
            raise DatasetError(f"{where}: {side} arm: expected end pose (T, 7) and gripper (T, 1) with T = {T} "
                               f"(point cloud frames), got {pose.shape} and {grip.shape}")
        _check_quaternions(pose[:, 3:7], f"{where}: {side}_endpose")
        if grip.size and (grip.min() < -1e-6 or grip.max() > 1 + 1e-6):
            raise DatasetError(f"{where}: {side} gripper values span [{grip.min():.4g}, {grip.max():.4g}]; RoboTwin records "
                               "the opening in [0, 1] (1 = open)")
        out[f"{side}_endpose"] = pose.astype(np.float32)
        out[f"{side}_gripper"] = grip.astype(np.float32)
    out["action"] = next_pose_actions(endposes, grippers)
    for key, a in out.items():
        if not np.isfinite(a).all():
            raise DatasetError(f"{where}: {key} holds non-finite values")
    return out


# ------------------------------------------------------------------------------------ clouds
def _camera_pose_mismatch(extrinsic: np.ndarray, cam2world_gl: np.ndarray) -> float:
    """Distance (m, plus rotation entries) between the camera poses of ``extrinsic_cv`` and ``cam2world_gl``."""
    R, t = extrinsic[:3, :3], extrinsic[:3, 3]
    gl_from_cv = np.diag([1.0, -1.0, -1.0])
    rot = np.abs(R.T @ gl_from_cv - cam2world_gl[:3, :3]).max()
    return float(max(rot, np.abs(-R.T @ t - cam2world_gl[:3, 3]).max()))


def depth_cloud(cameras: Mapping[str, Mapping[str, Any]], options: CloudOptions, where: str) -> np.ndarray:
    """One frame's cloud ``(num_points, 3)``: every named camera's depth back-projected to the
    world (``depth`` in mm, ``intrinsic_cv``, ``extrinsic_cv``; ``cam2world_gl`` when present must
    agree with ``extrinsic_cv``), cropped to ``options.box`` and farthest-point sampled."""
    clouds = []
    for name in options.cameras:
        if name not in cameras:
            raise DatasetError(f"{where}: no camera {name!r} under 'observation' (has {sorted(cameras)}); "
                               "choose cameras with --cameras")
        cam = cameras[name]
        for key in ("depth", "intrinsic_cv", "extrinsic_cv"):
            if key not in cam:
                hint = " (record with data_type.depth: true in the RoboTwin task config)" if key == "depth" else ""
                raise DatasetError(f"{where}: observation/{name} has no {key!r}{hint}; has {sorted(cam)}")
        depth = np.asarray(cam["depth"], dtype=np.float64)
        K, E = np.asarray(cam["intrinsic_cv"], np.float64), np.asarray(cam["extrinsic_cv"], np.float64)
        if "cam2world_gl" in cam:
            err = _camera_pose_mismatch(E, np.asarray(cam["cam2world_gl"], np.float64))
            if err > CAMERA_POSE_TOLERANCE_M:
                raise DatasetError(f"{where}: observation/{name}: extrinsic_cv and cam2world_gl disagree by {err:.3g} "
                                   "(expected inverse poses, OpenCV vs OpenGL axes); the camera matrices are not RoboTwin's")
        try:
            clouds.append(backproject_depth(depth * DEPTH_SCALE_M, K, E))
        except ValueError as err:
            raise DatasetError(f"{where}: observation/{name}: {err}") from None
    return crop_and_sample(np.concatenate(clouds, axis=0), options.box, options.num_points)


def _recorded_cloud(pc: np.ndarray, options: CloudOptions, where: str) -> np.ndarray:
    if pc.ndim != 3 or pc.shape[-1] < 3:
        raise DatasetError(f"{where}: 'pointcloud' must be (T, N, 3|6), got shape {pc.shape}")
    if options.rgb:
        if pc.shape[-1] < 6:
            raise UserInputError(f"{where}: --rgb needs a recorded cloud with rgb (T, N, 6), got shape {pc.shape}")
        return pc[..., :6]
    return pc[..., :3]


def _has_recorded_cloud(shape: tuple[int, ...]) -> bool:
    return len(shape) == 3 and shape[1] > 0


def _choose_source(options: CloudOptions, recorded: bool, where: str) -> Literal["recorded", "depth"]:
    if options.source == "recorded" and not recorded:
        raise DatasetError(f"{where}: no recorded 'pointcloud' (record with data_type.pointcloud: true, or pass "
                           "--cloud depth to back-project the cameras' depth)")
    if options.source == "depth" or not recorded:
        if options.rgb:
            raise UserInputError(f"{where}: --rgb keeps a recorded cloud's colours; back-projected clouds are xyz only "
                                 "(RoboTwin stores colour as JPEG)")
        return "depth"
    return "recorded"


# ------------------------------------------------------------------------------------ RoboTwin 2.0
def _h5py() -> Any:
    try:
        import h5py  # deferred: optional dependency h5py (the sim / robotwin extras)
    except ModuleNotFoundError as err:
        raise MissingExtraError("robotwin", err.name, "reading RoboTwin 2.0 HDF5 episodes") from err
    return h5py


def read_robotwin2_episode(path: str | os.PathLike[str], options: CloudOptions) -> tuple[dict[str, np.ndarray], str]:
    """One RoboTwin 2.0 ``episode<i>.hdf5`` → (store-layout arrays, the cloud's source)."""
    h5py = _h5py()
    where = str(path)
    try:
        f = h5py.File(where, "r")
    except (OSError, ValueError) as err:
        raise UserInputError(f"{where!r}: cannot read as HDF5 ({err})") from err
    with f:
        if "endpose" not in f or not isinstance(f["endpose"], h5py.Group) or not len(f["endpose"]):
            raise DatasetError(f"{where}: no 'endpose' group of end-effector poses (has {sorted(f.keys())}); RoboTwin "
                               "records it with data_type.endpose: true")
        ep = f["endpose"]
        poses, grips = [], []
        for side in ARMS:
            for key in (f"{side}_endpose", f"{side}_gripper"):
                if key not in ep:
                    raise DatasetError(f"{where}: no 'endpose/{key}' (has {sorted(ep.keys())})")
            pose, grip = np.asarray(ep[f"{side}_endpose"], np.float64), np.asarray(ep[f"{side}_gripper"], np.float64)
            if pose.ndim != 2 or pose.shape[1] != 7 or pose.shape[0] < 1:
                raise DatasetError(f"{where}: 'endpose/{side}_endpose' must be (T, 7) xyz + quaternion (w, x, y, z), "
                                   f"got shape {pose.shape}")
            grip = grip.reshape(-1, 1) if grip.ndim == 1 else grip
            if grip.shape != (pose.shape[0], 1):
                raise DatasetError(f"{where}: 'endpose/{side}_gripper' must be (T,) = ({pose.shape[0]},), got shape "
                                   f"{ep[f'{side}_gripper'].shape}")
            poses.append(pose)
            grips.append(grip)
        T = poses[0].shape[0]
        if poses[1].shape[0] != T:
            raise DatasetError(f"{where}: left and right end poses have {T} and {poses[1].shape[0]} frames")
        has_pc = "pointcloud" in f and _has_recorded_cloud(f["pointcloud"].shape)
        source = _choose_source(options, has_pc, where)
        if source == "recorded":
            cloud = _recorded_cloud(np.asarray(f["pointcloud"], np.float32), options, where)
        else:
            if "observation" not in f:
                raise DatasetError(f"{where}: no 'observation' group of cameras (has {sorted(f.keys())})")
            obs = f["observation"]
            frames = []
            for t in range(T):
                cams = {name: {k: obs[name][k][t] for k in ("depth", "intrinsic_cv", "extrinsic_cv", "cam2world_gl")
                               if k in obs[name]}
                        for name in options.cameras if name in obs}
                cams.update({name: {} for name in obs if name not in cams})  # listed in the error if one is asked
                frames.append(depth_cloud(cams, options, f"{where} frame {t}"))
            cloud = np.stack(frames)
        if cloud.shape[0] != T:
            raise DatasetError(f"{where}: 'pointcloud' has {cloud.shape[0]} frames, the end poses {T}")
    return store_episode(poses, grips, cloud, where), source


# ------------------------------------------------------------------------------------ RoboTwin 1.0
class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles only plain containers and numpy arrays/scalars: a frame file cannot run code."""

    ALLOWED = {("collections", "OrderedDict"), ("numpy", "ndarray"), ("numpy", "dtype"),
               ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar")}

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to unpickle {module}.{name} (only numpy arrays and containers)")


def _load_frame(path: Path) -> Mapping[str, Any]:
    try:
        with open(path, "rb") as fh:
            frame = _ArrayUnpickler(fh).load()
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError) as err:
        raise DatasetError(f"{str(path)!r}: not a RoboTwin 1.0 frame pickle ({err})") from None
    if not isinstance(frame, Mapping):
        raise DatasetError(f"{str(path)!r}: a RoboTwin 1.0 frame is a dict, got {type(frame).__name__}")
    return frame


def _frame_files(folder: Path) -> list[Path]:
    files = sorted((p for p in folder.glob("*.pkl") if p.stem.isdigit()), key=lambda p: int(p.stem))
    for i, p in enumerate(files):
        if int(p.stem) != i:
            raise DatasetError(f"{str(folder)!r}: frame {i}.pkl is missing (frames are 0.pkl, 1.pkl, ... in order)")
    if not files:
        raise DatasetError(f"{str(folder)!r}: no <j>.pkl frames")
    return files


def read_robotwin1_episode(folder: str | os.PathLike[str], options: CloudOptions,
                           gripper_open: float = ROBOTWIN1_GRIPPER_OPEN) -> tuple[dict[str, np.ndarray], str]:
    """One RoboTwin 1.0 ``episode<i>/`` folder of frame pickles → (store-layout arrays, the cloud's source).

    ``gripper_open``: the recorded gripper value of a fully open gripper (0.045 m in 1.0; 1 in
    revisions that store it normalized); values are divided by it, and a value above it is an error.
    """
    folder = Path(folder)
    where = str(folder)
    if gripper_open <= 0:
        raise UserInputError(f"--gripper-open must be > 0, got {gripper_open}")
    endpose, clouds, source = [], [], None
    for path in _frame_files(folder):
        frame = _load_frame(path)
        fw = str(path)
        if "endpose" not in frame:
            raise DatasetError(f"{fw}: no 'endpose' (has {sorted(frame)}); RoboTwin 1.0 records it with data_type.endpose")
        e = np.asarray(frame["endpose"], np.float64)
        if e.shape != (14,):
            raise DatasetError(f"{fw}: 'endpose' must be (14,) = per arm x, y, z, roll, pitch, yaw, gripper; got {e.shape}")
        endpose.append(e)
        pc = np.asarray(frame.get("pointcloud", []), np.float32)
        if source is None:
            source = _choose_source(options, _has_recorded_cloud((1, *pc.shape)), where)
        if source == "recorded":
            if pc.ndim != 2 or pc.shape[0] == 0:
                raise DatasetError(f"{fw}: 'pointcloud' must be (N, 3|6) like the episode's first frame, got {pc.shape}")
            clouds.append(_recorded_cloud(pc[None], options, fw)[0])
        else:
            clouds.append(depth_cloud(frame.get("observation", {}), options, fw))
    e = np.stack(endpose)
    poses, grips = [], []
    for i, side in enumerate(ARMS):
        block = e[:, 7 * i : 7 * i + 7]
        g = block[:, 6:7]
        if g.min() < -0.01 * gripper_open or g.max() > 1.01 * gripper_open:
            raise DatasetError(f"{where}: {side} gripper values span [{g.min():.4g}, {g.max():.4g}], outside [0, "
                               f"{gripper_open:g}] (--gripper-open: 0.045 for RoboTwin 1.0's metres, 1 for a "
                               "normalized gripper)")
        poses.append(np.concatenate([block[:, :3], quat_wxyz_from_rpy(block[:, 3:6])], axis=-1))
        grips.append(np.clip(g / gripper_open, 0.0, 1.0))
    try:
        cloud = np.stack(clouds)
    except ValueError:
        raise DatasetError(f"{where}: the frames' point clouds differ in size: {sorted({c.shape for c in clouds})}") from None
    return store_episode(poses, grips, cloud, where), str(source)


# ------------------------------------------------------------------------------------ files
def _episode_index(path: Path) -> int:
    m = EPISODE_RE.match(path.name)
    return int(m.group(1)) if m else -1


def find_episodes(src: str | os.PathLike[str], fmt: RobotwinFormat) -> list[Path]:
    """The episodes under ``src`` in index order.

    ``robotwin2``: an ``episode<i>.hdf5`` file, a folder of them, or a folder whose ``data/``
    holds them (``data/<task>/<config>``). ``robotwin1``: an ``episode<i>/`` folder of frame
    pickles or a folder of such folders (``data/<task>_<camera>_pkl``).
    """
    src = Path(src)
    if fmt not in FORMATS:
        raise UserInputError(f"--format must be one of {list(FORMATS)}, got {fmt!r}")
    if not src.exists():
        raise UserInputError(f"SRC {str(src)!r}: no such file or folder")
    if fmt == "robotwin2":
        if src.is_file():
            return [src]
        for folder in (src, src / "data"):
            found = sorted((p for p in folder.glob("*.hdf5") if _episode_index(p) >= 0), key=_episode_index)
            if found:
                return found
        raise UserInputError(f"SRC {str(src)!r}: no episode<i>.hdf5 files in it or in its data/ folder (RoboTwin 2.0 "
                             "writes data/<task>/<config>/data/episode<i>.hdf5)")
    if not src.is_dir():
        raise UserInputError(f"SRC {str(src)!r}: RoboTwin 1.0 episodes are folders of <j>.pkl frames")
    if (src / "0.pkl").exists():
        return [src]
    found = sorted((p for p in src.iterdir() if p.is_dir() and _episode_index(p) >= 0 and (p / "0.pkl").exists()),
                   key=_episode_index)
    if not found:
        raise UserInputError(f"SRC {str(src)!r}: no episode<i>/ folders with 0.pkl, 1.pkl, ... (RoboTwin 1.0 writes "
                             "data/<task>_<camera>_pkl/episode<i>/<j>.pkl)")
    return found


@dataclass(frozen=True)
class ConvertConfig:
    """``equiform data convert --format robotwin2|robotwin1`` as a value."""

    fmt: RobotwinFormat
    cloud: CloudOptions = field(default_factory=CloudOptions)
    gripper_open: float = ROBOTWIN1_GRIPPER_OPEN  # robotwin1 only
    max_demos: int | None = None

    def __post_init__(self) -> None:
        if self.fmt not in FORMATS:
            raise UserInputError(f"--format must be one of {list(FORMATS)}, got {self.fmt!r}")
        if self.gripper_open <= 0:
            raise UserInputError(f"--gripper-open must be > 0, got {self.gripper_open}")
        if self.max_demos is not None and self.max_demos < 1:
            raise UserInputError(f"--max-demos must be >= 1 (or left out for all episodes), got {self.max_demos}")


def iter_episodes(src: str | os.PathLike[str], config: ConvertConfig) -> Iterator[tuple[Path, dict[str, np.ndarray], str]]:
    """``(episode path, store-layout arrays, cloud source)`` for each episode of ``src``."""
    paths = find_episodes(src, config.fmt)
    paths = paths[: config.max_demos] if config.max_demos else paths
    read: Callable[[Path], tuple[dict[str, np.ndarray], str]]
    if config.fmt == "robotwin2":
        read = lambda p: read_robotwin2_episode(p, config.cloud)  # noqa: E731
    else:
        read = lambda p: read_robotwin1_episode(p, config.cloud, config.gripper_open)  # noqa: E731
    for p in paths:
        arrays, source = read(p)
        yield p, arrays, source


def convert_robotwin(src: str | os.PathLike[str], out: str | os.PathLike[str], config: ConvertConfig,
                     overwrite: bool = False, progress: bool = True) -> int:
    """Convert RoboTwin episodes to a ``robotwin`` zarr store (module docstring); returns the number of episodes."""


    paths = find_episodes(src, config.fmt)  # checked before the store is created
    total = min(len(paths), config.max_demos) if config.max_demos else len(paths)
    writer = EpisodeStoreWriter(out, overwrite=overwrite)
    names, sources = [], set()
    bar = Progress(TextColumn(f"convert {Path(src).name}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   disable=not progress)
    try:
        with bar:
            t = bar.add_task("", total=total)
            first: tuple[str, tuple[int, ...], str] | None = None
            for path, arrays, source in iter_episodes(src, config):
                shape = arrays["point_cloud"].shape[1:]
                if first is not None and shape != first[1]:
                    raise DatasetError(
                        f"{path}: its point cloud ({source}) has per-step shape {shape}, {first[0]}'s ({first[2]}) "
                        f"{first[1]}; one store holds one cloud size: pass --cloud recorded, or --cloud depth with "
                        f"--num-points {first[1][0]}")
                first = first or (path.name, shape, source)
                writer.append(arrays)
                names.append(path.name)
                sources.add(source)
                bar.advance(t)
    except BaseException:
        shutil.rmtree(writer.path, ignore_errors=True)  # a failed conversion leaves no (partial) store behind
        raise
    zarr.open_group(str(out), mode="r+").attrs.update({
        "schema": "robotwin", "source": str(src), "source_format": config.fmt, "source_episodes": names,
        "point_cloud_from": sorted(sources), "generator": "equiform data convert",
        ROTATION_ENCODINGS_ATTR: STORE_SCHEMA.rotation_encodings(),
        # the box is ours only when every cloud was back-projected here (a recorded one: RoboTwin's config)
        **({CLOUD_CROP_ATTR: config.cloud.box.as_attribute()} if sources == {"depth"} else {}),
    })
    return writer.num_episodes
