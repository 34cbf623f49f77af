"""RoboTwin episodes → the `robotwin` store (values, not only shapes), the joint-space refusal,
the two-arm policy's equivariance, and a short fit on a converted store.

The test files follow the layouts RoboTwin writes (see equiform/data/robotwin.py for the sources):
2.0 per-episode HDF5 (`endpose/*`, `joint_action/*`, `pointcloud`, `observation/<camera>/*`),
1.0 per-frame pickles (`endpose` (14,) with RPY, `joint_action`, `pointcloud`, `observation`).
Expected values are written out here by hand (explicit rotation matrices), not with the converter's code.
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import h5py
import lightning as L
import numpy as np
import pytest
import torch
import zarr
from helpers import run_equiform
from policy_helpers import box_samples, small_model_config
from test_equivariance import scene_cloud, vn_config

from datamodules import EpisodeDataModule
from datamodules.store import ZarrEpisodeStore
from datamodules.store_writer import EpisodeStoreWriter
from equiform import EquiFormPolicy
from equiform.data.robotwin import CloudOptions, ConvertConfig, convert_robotwin
from equiform.errors import DatasetError, DatasetKeyError, UserInputError
from equiform.geometry.clouds import backproject_depth
from equiform.model.schema import get_schema
from equiform.testing import assert_equivariant, policy_equivariance_error

T = 6  # frames per synthetic episode


# ------------------------------------------------------------------------------------ known poses
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def matrix_of_wxyz(q: np.ndarray) -> np.ndarray:
    """The textbook unit-quaternion matrix (w, x, y, z)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def left_pos(t: int) -> np.ndarray:
    return np.array([-0.3 + 0.01 * t, -0.1, 0.9 + 0.005 * t])


def right_pos(t: int) -> np.ndarray:
    return np.array([0.3 - 0.01 * t, -0.12, 0.95])


def left_quat(t: int) -> np.ndarray:  # about z by 0.1 t
    return np.array([math.cos(0.05 * t), 0.0, 0.0, math.sin(0.05 * t)])


def right_quat(t: int) -> np.ndarray:  # about x by 0.2 t
    return np.array([math.cos(0.1 * t), math.sin(0.1 * t), 0.0, 0.0])


LEFT_GRIP = np.array([1.0, 1.0, 0.6, 0.0, 0.0, 0.0])
RIGHT_GRIP = np.arange(T) / (T - 1)


# ------------------------------------------------------------------------------------ cameras
def camera(C: np.ndarray, axes_cv: np.ndarray, f: float = 4.0, h: int = 4, w: int = 6) -> dict[str, np.ndarray]:
    """A camera at ``C`` whose OpenCV axes (x right, y down, z forward) are the columns of
    ``axes_cv`` (world frame): intrinsic_cv, extrinsic_cv (world → camera) and cam2world_gl."""
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    R_cw = axes_cv.T
    E = np.concatenate([R_cw, (-R_cw @ C)[:, None]], axis=1)
    M = np.eye(4)
    M[:3, :3] = axes_cv @ np.diag([1.0, -1.0, -1.0])  # OpenGL axes: x right, y up, z backward
    M[:3, 3] = C
    return {"intrinsic_cv": K, "extrinsic_cv": E, "cam2world_gl": M}


HEAD_C = np.array([0.0, -0.05, 1.5])
HEAD_AXES = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]).T  # looking straight down: x → +x, y → -y, z → -z
WRIST_C = np.array([-0.2, 0.1, 1.3])
WRIST_AXES = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]).T  # looking down, turned: x → +y, y → +x


def head_depth_mm() -> np.ndarray:
    d = np.full((4, 6), 500.0)  # 0.5 m below the camera: z = 1.0
    d[0, 0] = 0.0  # no surface
    d[3, 5] = 1000.0  # z = 0.5, below RoboTwin's crop (z >= 0.7401): cropped away
    return d


def wrist_depth_mm() -> np.ndarray:
    d = np.full((4, 6), 300.0)  # z = 1.0
    d[1, 2] = 0.0
    return d


def expected_depth_points() -> np.ndarray:
    """World points of every valid, kept pixel, from the camera geometry written out by hand."""
    out = []
    for i in range(4):
        for j in range(6):
            u, v = j + 0.5, i + 0.5  # pixel centres
            for depth, C, kind in ((head_depth_mm()[i, j] / 1000, HEAD_C, "head"), (wrist_depth_mm()[i, j] / 1000, WRIST_C, "wrist")):
                if depth <= 0:
                    continue
                xc, yc = (u - 3.0) / 4.0 * depth, (v - 2.0) / 4.0 * depth
                p = C + (np.array([xc, -yc, -depth]) if kind == "head" else np.array([yc, xc, -depth]))
                if p[2] >= 0.7401:
                    out.append(p)
    return np.array(out)


# ------------------------------------------------------------------------------------ files
def write_robotwin2_episode(path: Path, with_pointcloud: bool, n_points: int = 32, seed: int = 0,
                            cam2world_shift: float = 0.0) -> np.ndarray:
    """An episode<i>.hdf5 as RoboTwin 2.0's pkl2hdf5 writes it; returns the recorded cloud (or None)."""
    rng = np.random.default_rng(seed)
    pc = np.concatenate([rng.uniform(-0.3, 0.3, (T, n_points, 3)) + [0, 0, 0.9], rng.uniform(0, 1, (T, n_points, 3))], -1)
    with h5py.File(path, "w") as f:
        ep = f.create_group("endpose")
        ep["left_endpose"] = np.stack([np.concatenate([left_pos(t), left_quat(t)]) for t in range(T)])
        ep["right_endpose"] = np.stack([np.concatenate([right_pos(t), right_quat(t)]) for t in range(T)])
        ep["left_gripper"] = LEFT_GRIP
        ep["right_gripper"] = RIGHT_GRIP
        ja = f.create_group("joint_action")
        ja["left_arm"], ja["right_arm"] = rng.normal(size=(T, 6)), rng.normal(size=(T, 6))
        ja["left_gripper"], ja["right_gripper"] = LEFT_GRIP, RIGHT_GRIP
        ja["vector"] = np.concatenate([ja["left_arm"][()], LEFT_GRIP[:, None], ja["right_arm"][()], RIGHT_GRIP[:, None]], -1)
        f["pointcloud"] = pc if with_pointcloud else np.array([[] for _ in range(T)])  # RoboTwin's `[]` per frame: (T, 0)
        obs = f.create_group("observation")
        for name, C, axes, depth in (("head_camera", HEAD_C, HEAD_AXES, head_depth_mm()),
                                     ("left_camera", WRIST_C, WRIST_AXES, wrist_depth_mm())):
            g = obs.create_group(name)
            cam = camera(C, axes)
            cam["cam2world_gl"][0, 3] += cam2world_shift
            for key, value in cam.items():
                g[key] = np.stack([value] * T)
            g["rgb"] = np.array([b"\xff\xd8jpeg"] * T, dtype="S6")  # JPEG bytes (not decoded by the converter)
            g["depth"] = np.stack([depth] * T)
    return pc if with_pointcloud else None


def write_robotwin1_episode(folder: Path, gripper: np.ndarray, n_points: int = 32) -> dict:
    """episode<i>/<j>.pkl as RoboTwin 1.0's _take_picture writes them; returns the per-frame RPY."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1)
    rpy = {"left": [(0.2, -0.1, 0.3 + 0.05 * t) for t in range(T)], "right": [(0.0, 0.0, -0.4 * t) for t in range(T)]}
    for t in range(T):
        endpose = np.array([*left_pos(t), *rpy["left"][t], gripper[t], *right_pos(t), *rpy["right"][t], gripper[::-1][t]])
        frame = {
            "observation": {"head_camera": camera(HEAD_C, HEAD_AXES), "left_camera": camera(WRIST_C, WRIST_AXES)},
            "pointcloud": np.concatenate([rng.uniform(-0.3, 0.3, (n_points, 3)) + [0, 0, 0.9], rng.uniform(0, 1, (n_points, 3))], -1),
            "joint_action": rng.normal(size=14),
            "endpose": endpose,
        }
        with open(folder / f"{t}.pkl", "wb") as fh:
            pickle.dump(frame, fh)
    return rpy


def read_store(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    root = zarr.open_group(str(path), mode="r")
    return {k: root["data"][k][:] for k in root["data"].array_keys()}, dict(root.attrs)


def rows6(R: np.ndarray) -> np.ndarray:
    return R[:2].reshape(6)


# ------------------------------------------------------------------------------------ RoboTwin 2.0
def test_robotwin2_episode_maps_to_the_store_values(tmp_path):
    src = tmp_path / "data"
    src.mkdir()
    pc = write_robotwin2_episode(src / "episode0.hdf5", with_pointcloud=True)
    n = convert_robotwin(tmp_path, tmp_path / "out.zarr", ConvertConfig("robotwin2"), progress=False)  # finds data/
    assert n == 1
    d, attrs = read_store(tmp_path / "out.zarr")
    assert sorted(d) == ["action", "left_endpose", "left_gripper", "point_cloud", "right_endpose", "right_gripper"]
    assert attrs["rotation_encodings"] == {"action": "rot6d_rows", "left_endpose": "quat_wxyz", "right_endpose": "quat_wxyz"}
    assert attrs["schema"] == "robotwin" and attrs["point_cloud_from"] == ["recorded"]
    assert "cloud_crop" not in attrs  # RoboTwin cropped a recorded cloud: its box is not ours to state
    assert attrs["source_episodes"] == ["episode0.hdf5"]
    np.testing.assert_array_equal(d["point_cloud"], pc[..., :3].astype(np.float32))  # the recorded cloud, xyz
    for t in range(T):
        np.testing.assert_allclose(d["left_endpose"][t], np.concatenate([left_pos(t), left_quat(t)]), atol=1e-7)
        np.testing.assert_allclose(d["right_endpose"][t], np.concatenate([right_pos(t), right_quat(t)]), atol=1e-7)
    np.testing.assert_allclose(d["left_gripper"][:, 0], LEFT_GRIP, atol=1e-7)
    np.testing.assert_allclose(d["right_gripper"][:, 0], RIGHT_GRIP, atol=1e-7)
    a = d["action"]
    assert a.shape == (T, 20) and a.dtype == np.float32
    for t in range(T):
        n_ = min(t + 1, T - 1)  # the next frame's pose; the last frame repeats its own
        np.testing.assert_allclose(a[t, 0:3], left_pos(n_), atol=1e-6)
        np.testing.assert_allclose(a[t, 3:9], rows6(rot_z(0.1 * n_)), atol=1e-6)
        np.testing.assert_allclose(a[t, 9], LEFT_GRIP[n_], atol=1e-7)
        np.testing.assert_allclose(a[t, 10:13], right_pos(n_), atol=1e-6)
        np.testing.assert_allclose(a[t, 13:19], rows6(rot_x(0.2 * n_)), atol=1e-6)
        np.testing.assert_allclose(a[t, 19], RIGHT_GRIP[n_], atol=1e-7)


def test_robotwin2_rgb_keeps_the_recorded_colours(tmp_path):
    pc = write_robotwin2_episode(tmp_path / "episode3.hdf5", with_pointcloud=True)
    convert_robotwin(tmp_path / "episode3.hdf5", tmp_path / "out.zarr",
                     ConvertConfig("robotwin2", cloud=CloudOptions(rgb=True)), progress=False)
    d, _ = read_store(tmp_path / "out.zarr")
    np.testing.assert_array_equal(d["point_cloud"], pc.astype(np.float32))


def test_depth_pixels_land_at_their_world_points(tmp_path):
    """No recorded cloud: the head and wrist cameras' depth is back-projected into one world cloud."""
    write_robotwin2_episode(tmp_path / "episode0.hdf5", with_pointcloud=False)
    cloud = CloudOptions(cameras=("head_camera", "left_camera"), num_points=64)
    convert_robotwin(tmp_path, tmp_path / "out.zarr", ConvertConfig("robotwin2", cloud=cloud), progress=False)
    d, attrs = read_store(tmp_path / "out.zarr")
    assert attrs["point_cloud_from"] == ["depth"]
    assert attrs["cloud_crop"] == {"low": [-0.6, -0.35, 0.7401], "high": [0.6, 0.35, 2.0]}  # what a policy records
    expected = expected_depth_points()
    assert len(expected) == 24 - 2 + 24 - 1  # one head pixel without depth, one below the crop, one wrist pixel without depth
    assert d["point_cloud"].shape == (T, 64, 3)
    for t in range(T):  # fewer kept pixels than points: all of them, cyclically repeated
        got = np.unique(d["point_cloud"][t].astype(np.float64), axis=0)
        np.testing.assert_allclose(got, np.unique(expected, axis=0), atol=1e-6)
    # fewer points than pixels: farthest point sampling picks distinct kept pixels
    convert_robotwin(tmp_path, tmp_path / "few.zarr", ConvertConfig("robotwin2", cloud=CloudOptions(
        cameras=("head_camera", "left_camera"), num_points=16)), progress=False)
    few, _ = read_store(tmp_path / "few.zarr")
    frame = few["point_cloud"][0].astype(np.float64)
    assert len(np.unique(frame, axis=0)) == 16
    assert np.abs(frame[:, None] - expected[None]).max(-1).min(1).max() < 1e-6


def test_backproject_depth_uses_pixel_centres():
    cam = camera(HEAD_C, HEAD_AXES)
    depth = np.zeros((4, 6))
    depth[2, 3] = 0.5  # the pixel whose centre (3.5, 2.5) is half a pixel right and below the principal point (3, 2)
    p = backproject_depth(depth, cam["intrinsic_cv"], cam["extrinsic_cv"])
    np.testing.assert_allclose(p, [[HEAD_C[0] + 0.5 / 4 * 0.5, HEAD_C[1] - 0.5 / 4 * 0.5, HEAD_C[2] - 0.5]], atol=1e-12)


def test_inconsistent_camera_matrices_are_refused(tmp_path):
    write_robotwin2_episode(tmp_path / "episode0.hdf5", with_pointcloud=False, cam2world_shift=0.05)
    with pytest.raises(DatasetError, match=r"observation/head_camera: extrinsic_cv and cam2world_gl disagree by 0.05"):
        convert_robotwin(tmp_path, tmp_path / "out.zarr", ConvertConfig("robotwin2"), progress=False)
    assert not (tmp_path / "out.zarr").exists()  # a failed conversion leaves no store behind


def test_robotwin2_layout_errors_name_the_file_and_key(tmp_path):
    path = tmp_path / "episode0.hdf5"
    write_robotwin2_episode(path, with_pointcloud=False)
    with pytest.raises(DatasetError, match=r"episode0.hdf5: no recorded 'pointcloud' \(record with data_type.pointcloud"):
        convert_robotwin(path, tmp_path / "a.zarr", ConvertConfig("robotwin2", cloud=CloudOptions(source="recorded")),
                         progress=False)
    with pytest.raises(DatasetError, match=r"no camera 'right_camera' under 'observation' \(has \['head_camera', "
                                           r"'left_camera'\]\); choose cameras with --cameras"):
        convert_robotwin(path, tmp_path / "b.zarr", ConvertConfig("robotwin2"), progress=False)
    with h5py.File(path, "a") as f:
        del f["endpose/right_gripper"]
    with pytest.raises(DatasetError, match=r"no 'endpose/right_gripper' \(has \['left_endpose', 'left_gripper', 'right_endpose'\]\)"):
        convert_robotwin(path, tmp_path / "c.zarr", ConvertConfig("robotwin2"), progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserInputError, match="empty'?: no episode<i>.hdf5 files in it or in its data/ folder"):
        convert_robotwin(tmp_path / "empty", tmp_path / "d.zarr", ConvertConfig("robotwin2"), progress=False)
    assert not any(p.suffix == ".zarr" for p in tmp_path.iterdir())


def test_episodes_with_different_cloud_sizes_are_refused(tmp_path):
    write_robotwin2_episode(tmp_path / "episode0.hdf5", with_pointcloud=True, n_points=32)
    write_robotwin2_episode(tmp_path / "episode1.hdf5", with_pointcloud=False)  # auto: back-projected, 1024 points
    cloud = CloudOptions(cameras=("head_camera", "left_camera"))
    with pytest.raises(DatasetError, match=r"episode1.hdf5: its point cloud \(depth\) has per-step shape \(1024, 3\), "
                                           r"episode0.hdf5's \(recorded\) \(32, 3\); .*--num-points 32"):
        convert_robotwin(tmp_path, tmp_path / "out.zarr", ConvertConfig("robotwin2", cloud=cloud), progress=False)
    assert not (tmp_path / "out.zarr").exists()


# ------------------------------------------------------------------------------------ RoboTwin 1.0
def test_robotwin1_episode_maps_rpy_and_metre_gripper_to_the_store(tmp_path):
    gripper = np.array([0.045, 0.045, 0.0225, 0.0, 0.0, 0.0])  # 1.0's finger opening, metres
    rpy = write_robotwin1_episode(tmp_path / "task_D435_pkl" / "episode0", gripper)
    convert_robotwin(tmp_path / "task_D435_pkl", tmp_path / "out.zarr", ConvertConfig("robotwin1"), progress=False)
    d, attrs = read_store(tmp_path / "out.zarr")
    assert attrs["source_format"] == "robotwin1" and attrs["point_cloud_from"] == ["recorded"]

    def sapien_rpy(r: float, p: float, y: float) -> np.ndarray:  # SAPIEN's RPYToQuat: Rz(yaw) Ry(pitch) Rx(roll)
        return rot_z(y) @ rot_y(p) @ rot_x(r)

    for t in range(T):
        np.testing.assert_allclose(d["left_endpose"][t, :3], left_pos(t), atol=1e-7)
        np.testing.assert_allclose(matrix_of_wxyz(d["left_endpose"][t, 3:].astype(np.float64)), sapien_rpy(*rpy["left"][t]), atol=1e-6)
        np.testing.assert_allclose(matrix_of_wxyz(d["right_endpose"][t, 3:].astype(np.float64)), rot_z(-0.4 * t), atol=1e-6)
        n_ = min(t + 1, T - 1)
        np.testing.assert_allclose(d["action"][t, 3:9], rows6(sapien_rpy(*rpy["left"][n_])), atol=1e-6)
        np.testing.assert_allclose(d["action"][t, 10:13], right_pos(n_), atol=1e-6)
    np.testing.assert_allclose(d["left_gripper"][:, 0], [1.0, 1.0, 0.5, 0.0, 0.0, 0.0], atol=1e-6)  # / 0.045
    np.testing.assert_allclose(d["right_gripper"][:, 0], [0.0, 0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(d["action"][:, 9], [1.0, 0.5, 0.0, 0.0, 0.0, 0.0], atol=1e-6)


def test_robotwin1_gripper_outside_its_range_names_the_flag(tmp_path):
    write_robotwin1_episode(tmp_path / "episode0", np.array([1.0, 1.0, 0.15, 0.15, 1.0, 1.0]))  # a normalized revision
    with pytest.raises(DatasetError, match=r"left gripper values span \[0.15, 1\], outside \[0, 0.045\] \(--gripper-open"):
        convert_robotwin(tmp_path / "episode0", tmp_path / "out.zarr", ConvertConfig("robotwin1"), progress=False)
    convert_robotwin(tmp_path / "episode0", tmp_path / "out.zarr", ConvertConfig("robotwin1", gripper_open=1.0), progress=False)
    d, _ = read_store(tmp_path / "out.zarr")
    np.testing.assert_allclose(d["left_gripper"][:, 0], [1.0, 1.0, 0.15, 0.15, 1.0, 1.0], atol=1e-6)


def test_robotwin1_pickles_cannot_run_code(tmp_path):
    folder = tmp_path / "episode0"
    folder.mkdir()
    with open(folder / "0.pkl", "wb") as fh:
        pickle.dump({"endpose": np.zeros(14), "cmd": print}, fh)  # a global outside numpy
    with pytest.raises(DatasetError, match=r"0.pkl'?: not a RoboTwin 1.0 frame pickle \(refusing to unpickle builtins.print"):
        convert_robotwin(folder, tmp_path / "out.zarr", ConvertConfig("robotwin1"), progress=False)


# ------------------------------------------------------------------------------------ the store, the CLI
def test_joint_space_store_is_refused_with_the_converter_named(tmp_path):
    """RoboTwin's DP3 export: point_cloud, state (14 joints), action (14 joints), no end poses."""
    path = tmp_path / "dp3.zarr"
    with EpisodeStoreWriter(path) as w:
        w.append({"point_cloud": np.zeros((5, 16, 6), np.float32), "state": np.zeros((5, 14), np.float32),
                  "action": np.zeros((5, 14), np.float32)})
    with pytest.raises(DatasetKeyError) as info:
        EpisodeDataModule(str(path), schema="robotwin").setup()
    msg = str(info.value)
    assert "holds joint-space data ('state'; keys ['action', 'point_cloud', 'state'])" in msg
    assert "missing 'left_endpose', 'left_gripper', 'right_endpose', 'right_gripper'" in msg
    assert "EquiForm needs Cartesian end-effector poses" in msg
    assert "`equiform data convert --format robotwin2 data/TASK/CONFIG OUT.zarr`" in msg


def test_robotwin_preset_reads_the_converter_layout(tmp_path):
    schema = get_schema("robotwin")
    assert schema.num_arms == 2 and schema.action_dim == 20 and schema.raw_action_dim == 20
    assert schema.observation_keys() == ["point_cloud", "left_endpose", "left_gripper", "right_endpose", "right_gripper"]
    write_robotwin2_episode(tmp_path / "episode0.hdf5", with_pointcloud=True)
    convert_robotwin(tmp_path, tmp_path / "out.zarr", ConvertConfig("robotwin2"), progress=False)
    store = ZarrEpisodeStore(tmp_path / "out.zarr", keys=schema.keys())
    schema.validate_shapes({k: store.shape(k)[1:] for k in schema.keys()}, source="converted")


def test_convert_cli_robotwin(tmp_path):
    write_robotwin2_episode(tmp_path / "episode0.hdf5", with_pointcloud=False)
    write_robotwin2_episode(tmp_path / "episode1.hdf5", with_pointcloud=False)
    r = run_equiform("data", "convert", "--format", "robotwin2", str(tmp_path), str(tmp_path / "o.zarr"),
                     "--cameras", "head_camera", "left_camera", "--num-points", "48", "--max-demos", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "1 episodes converted" in r.stdout
    d, _ = read_store(tmp_path / "o.zarr")
    assert d["point_cloud"].shape == (T, 48, 3)
    r = run_equiform("data", "convert", "--format", "robotwin2", str(tmp_path), str(tmp_path / "p.zarr"), "--cloud", "recorded",
                     cwd=tmp_path)
    assert r.returncode == 2 and "no recorded 'pointcloud'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "p.zarr").exists()
    r = run_equiform("data", "convert", str(tmp_path / "episode0.hdf5"), str(tmp_path / "q.zarr"), "--cloud", "depth",
                     cwd=tmp_path)
    assert r.returncode == 2 and "--cloud apply to --format robotwin2|robotwin1, not to robomimic files" in r.stderr
    r = run_equiform("data", "convert", str(tmp_path / "episode0.hdf5"), str(tmp_path / "q.zarr"), cwd=tmp_path)
    assert r.returncode == 2 and "looks like a RoboTwin 2.0 episode: pass --format robotwin2" in r.stderr


# ------------------------------------------------------------------------------------ the two-arm policy
def two_arm_obs(generator: torch.Generator, n_points: int = 128) -> dict[str, torch.Tensor]:
    def pose() -> torch.Tensor:
        q = torch.randn(2, 4, generator=generator)
        pos = (torch.rand(2, 3, generator=generator) - 0.5) * 0.4 + torch.tensor([0.0, 0.0, 0.9])
        return torch.cat([pos, q / q.norm(dim=-1, keepdim=True)], -1)

    return {"point_cloud": scene_cloud(n_points, generator, torch.float32), "left_endpose": pose(),
            "left_gripper": torch.rand(2, 1, generator=generator), "right_endpose": pose(),
            "right_gripper": torch.rand(2, 1, generator=generator)}


def test_two_arm_policy_is_equivariant_with_one_shared_frame():
    """One rigid motion g moves the cloud and both arms' poses; both arms' predicted actions must
    move by the same g (float32, metres): max over 10 motions and both arms < 1e-4."""
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config({**vn_config("SO3"), "schema": "robotwin"})
    policy.fit_normalizer(box_samples(policy))
    obs = two_arm_obs(torch.Generator().manual_seed(0))
    err = assert_equivariant(policy, obs, n=10, atol_m=1e-4, atol_rot=1e-4)
    assert err.position_m < 1e-4 and err.rotation < 1e-4


def test_two_arm_non_equivariant_policy_fails_the_same_check():
    """Negative control: the DP3-style encoder's world-frame actions do not follow the motions."""
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config({**small_model_config(), "schema": "robotwin"})
    policy.fit_normalizer(box_samples(policy))
    policy.eval()
    with torch.no_grad():
        err = policy_equivariance_error(policy, two_arm_obs(torch.Generator().manual_seed(0)), n=10)
    assert err.position_m > 1e-2, err


def test_short_fit_on_a_converted_robotwin_store(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        write_robotwin2_episode(src / f"episode{i}.hdf5", with_pointcloud=True, n_points=96, seed=i)
    convert_robotwin(src, tmp_path / "rt.zarr", ConvertConfig("robotwin2"), progress=False)
    torch.manual_seed(0)
    window = {"horizon": 4, "n_obs_steps": 2, "n_action_steps": 2}  # episodes of 6 frames
    policy = EquiFormPolicy.from_config({**small_model_config(num_points=64, down_dims=(16, 32)), "schema": "robotwin",
                                         "window": window})
    dm = EpisodeDataModule(str(tmp_path / "rt.zarr"), schema="robotwin", batch_size=4, val_ratio=0.0, **window)
    trainer = L.Trainer(accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
                        enable_checkpointing=False, limit_val_batches=0)
    trainer.fit(policy, datamodule=dm)
    assert trainer.global_step == 2
    store = ZarrEpisodeStore(tmp_path / "rt.zarr")
    obs = {k: store.read(k, 0, 2) for k in get_schema("robotwin").observation_keys()}
    action = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert action.shape == (2, 20) and np.isfinite(action).all()  # n_action_steps x (2 arms x 10)
