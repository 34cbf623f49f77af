"""Depth cameras → the policy's cloud (equiform/serve/camera.py): synthetic scenes with known
geometry (a table plane and a box, ray-cast analytically), depth units, invalid pixels, fusion,
bad calibrations, and the simulator's own clouds of the same scene before sampling."""

from __future__ import annotations

import numpy as np
import pytest

from equiform.errors import UserInputError
from equiform.geometry.clouds import WorkspaceBox
from equiform.serve.camera import CloudSpec, DepthCamera, cloud_from_depth, fused_points

BOX_LO, BOX_HI = np.array([-0.05, -0.04, 0.0]), np.array([0.05, 0.06, 0.08])  # a box standing on the table z = 0
H, W = 60, 80
K = np.array([[70.0, 0.0, 41.0], [0.0, 72.0, 29.5], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose, OpenCV axes (z towards ``target``, y down in the image)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def render(pose: np.ndarray) -> np.ndarray:
    """Depth along the optical axis of the table plane z = 0 and the box, per pixel centre (inf: nothing)."""
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([jj, ii, np.ones_like(jj)], -1).reshape(-1, 3) @ np.linalg.inv(K).T  # camera z = 1
    d = rays @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        plane = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
        t1, t2 = (BOX_LO - o) / d, (BOX_HI - o) / d
        near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
    box = np.where((far >= near) & (near > 0), near, np.inf)
    return np.minimum(plane, box).reshape(H, W)


def surface_distance(p: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearer of the table plane and the box's surface."""
    inside = np.all((p >= BOX_LO) & (p <= BOX_HI), axis=1)
    outside = np.linalg.norm(np.maximum(np.maximum(BOX_LO - p, p - BOX_HI), 0.0), axis=1)
    to_box = np.where(inside, np.minimum(p - BOX_LO, BOX_HI - p).min(axis=1), outside)
    return np.minimum(np.abs(p[:, 2]), to_box)


POSES = [look_at(np.array([0.45, -0.3, 0.4]), np.zeros(3)), look_at(np.array([-0.3, 0.35, 0.5]), np.array([0.0, 0.0, 0.04]))]


def test_a_plane_and_a_box_seen_by_a_tilted_camera_lie_on_their_surfaces_to_a_millimetre():
    depth = render(POSES[0])
    pts = DepthCamera(K, POSES[0]).points(depth)
    assert pts.shape == (int(np.isfinite(depth).sum()), 3) and pts.shape[0] > 0.9 * H * W
    assert surface_distance(pts).max() < 1e-3
    on_box = np.all((pts >= BOX_LO - 1e-6) & (pts <= BOX_HI + 1e-6), axis=1)
    assert 100 < on_box.sum() < pts.shape[0]  # both surfaces are seen


def test_millimetre_images_give_the_same_points_to_a_millimetre():
    depth = render(POSES[0])
    raw = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).astype(np.uint16)  # a z16 image: 0 = no data
    pts_m = DepthCamera(K, POSES[0]).points(depth)
    pts_mm = DepthCamera(K, POSES[0], depth_units="mm").points(raw)
    assert pts_mm.shape == pts_m.shape
    assert np.abs(pts_mm - pts_m).max() < 1e-3
    assert surface_distance(pts_mm).max() < 1e-3
    np.testing.assert_allclose(DepthCamera(K, POSES[0], depth_units=0.001).points(raw), pts_mm)


def test_pixels_without_a_surface_or_beyond_the_range_are_dropped():
    depth = render(POSES[0]).astype(np.float32)
    depth[:5] = 0.0
    depth[5:8] = np.nan
    near = float(np.nanmin(np.where(depth > 0, depth, np.nan)))
    kept = DepthCamera(K, POSES[0], max_range_m=near + 0.05).points(depth)
    assert 0 < kept.shape[0] < int((depth > 0).sum())
    cam_z = (kept - POSES[0][:3, 3]) @ POSES[0][:3, :3]  # back into the camera frame
    assert cam_z[:, 2].max() <= near + 0.05 + 1e-9
    assert np.isfinite(kept).all()


def test_two_cameras_fuse_into_the_cropped_sampled_cloud_of_the_spec():
    depths = [render(p) for p in POSES]
    cams = [DepthCamera(K, p, name=f"cam{i}") for i, p in enumerate(POSES)]
    fused = fused_points(depths, cams)
    assert fused.shape[0] == sum(int(np.isfinite(d).sum()) for d in depths)
    spec = CloudSpec(WorkspaceBox((-0.2, -0.2, 0.005), (0.2, 0.2, 0.3)), num_points=256)  # above the table: the box only
    cloud = cloud_from_depth(depths, cams, spec)
    assert cloud.shape == (256, 3) and cloud.dtype == np.float32
    assert np.all(cloud >= np.array(spec.box.low) - 1e-6) and np.all(cloud <= np.array(spec.box.high) + 1e-6)
    assert surface_distance(cloud.astype(np.float64)).max() < 1e-3
    # each camera sees a side of the box the other does not: the fused cloud spans both
    assert cloud[:, 0].min() < BOX_LO[0] + 0.01 and cloud[:, 0].max() > BOX_HI[0] - 0.01


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"intrinsic": np.eye(4)}, "intrinsic must be a finite (3, 3)"),
        ({"intrinsic": np.diag([70.0, -72.0, 1.0])}, "fx, fy > 0"),
        ({"camera_to_world": np.eye(3)}, "camera_to_world must be a finite (4, 4) or (3, 4)"),
        ({"camera_to_world": np.diag([1.0, 1.0, -1.0, 1.0])}, "is not a rotation"),
        ({"camera_to_world": np.diag([2.0, 1.0, 1.0, 1.0])}, "is not a rotation"),
        ({"depth_units": "cm"}, "depth_units must be one of"),
        ({"depth_units": -1.0}, "depth_units must be"),
        ({"max_range_m": 0.0}, "max_range_m must be > 0"),
    ],
)
def test_a_bad_calibration_is_a_one_line_error_naming_the_camera(kwargs, message):
    args = {"intrinsic": K, "camera_to_world": POSES[0], "name": "wrist", **kwargs}
    with pytest.raises(UserInputError, match=r"DepthCamera 'wrist': ") as err:
        DepthCamera(**args)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_images_are_one_line_errors():
    cam = DepthCamera(K, POSES[0], name="front")
    with pytest.raises(UserInputError, match=r"DepthCamera 'front': depth must be an \(H, W\) image, got shape \(60, 80, 1\)"):
        cam.points(np.zeros((H, W, 1)))
    with pytest.raises(UserInputError, match="depth must be a float or integer image, got bool"):
        cam.points(np.zeros((H, W), dtype=bool))
    with pytest.raises(UserInputError, match="2 depth images for 1 cameras"):
        cloud_from_depth([render(POSES[0])] * 2, [cam], CloudSpec(WorkspaceBox((-1, -1, -1), (1, 1, 1))))
    with pytest.raises(UserInputError, match="num_points must be >= 1"):
        CloudSpec(WorkspaceBox((-1, -1, -1), (1, 1, 1)), num_points=0)
    empty = cloud_from_depth([np.zeros((H, W))], [cam], CloudSpec(WorkspaceBox((-1, -1, -1), (1, 1, 1)), 16))
    assert empty.shape == (16, 3) and not empty.any()  # nothing seen: the all-zero cloud the simulator gives too


def test_the_simulators_clouds_of_the_same_scene_match_before_sampling():
    """The raycast backend's depth images through DepthCamera give the simulator's own in-box points."""
    pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
    from equiform.sim.env import SimEnv
    from equiform.sim.pointcloud import RayCastPointCloud, nearest_distances, opencv_calibration

    env = SimEnv("stack_d1", point_cloud=False)
    try:
        env.reset(100000)
        model, data = env.env.sim.model._model, env.env.sim.data._data
        sim_cloud = RayCastPointCloud(model, env.spec.cameras)
        try:
            depths = sim_cloud.depth_images(data)
            cams = [DepthCamera(*opencv_calibration(model, data, cid, sim_cloud.size), name=name)
                    for name, cid in zip(sim_cloud.cameras, sim_cloud.camera_ids)]
            ours = fused_points([np.where(np.isfinite(d), d, 0.0) for d in depths], cams)
            ours = ours[sim_cloud.box.contains(ours)]
            theirs = sim_cloud.raw_points(data).astype(np.float64)
            theirs = theirs[sim_cloud.box.contains(theirs)]
        finally:
            sim_cloud.close()
    finally:
        env.close()
    # the same pixels (2,402 at this state) at the same places: only float32 depth rounding apart (~1e-7 m)
    assert ours.shape[0] > 1000 and ours.shape[0] == theirs.shape[0]
    assert nearest_distances(ours, theirs).max() < 1e-5 and nearest_distances(theirs, ours).max() < 1e-5


# -- the checkpoint carries the cloud it was trained on -----------------------------------------
def test_a_policy_records_its_training_clouds_count_and_crop_and_the_camera_helper_rebuilds_them(tmp_path):
    """A 2-step fit on a store whose ``cloud_crop`` attribute names the box: the point count and box
    reach the checkpoint's hparams and the exported weights; ``CloudSpec.of_policy`` rebuilds them."""
    import lightning as L
    import torch
    import zarr
    from helpers import write_synthetic_store
    from policy_helpers import small_model_config

    from datamodules import EpisodeDataModule
    from equiform import EquiFormPolicy
    from equiform.io.weights import save_weights
    from equiform.zoo.loading import load_weights

    store = write_synthetic_store(tmp_path / "s.zarr", n_episodes=3, episode_length=20, n_points=64)
    box = WorkspaceBox((-0.3, -0.3, 0.82), (0.3, 0.3, 1.42))
    zarr.open_group(str(store), mode="r+").attrs["cloud_crop"] = box.as_attribute()
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(small_model_config(num_points=32, down_dims=(8, 16)))
    with pytest.raises(UserInputError, match="records no workspace crop box"):
        CloudSpec.of_policy(policy)  # before training it knows nothing of its clouds
    trainer = L.Trainer(accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, limit_val_batches=0, enable_checkpointing=False, default_root_dir=str(tmp_path))
    trainer.fit(policy, datamodule=EpisodeDataModule(str(store), batch_size=8, val_ratio=0.2, seed=0))
    assert policy.observed_cloud == {"num_points": 64, "crop": box.as_attribute()}
    trainer.save_checkpoint(tmp_path / "p.ckpt")
    reloaded = EquiFormPolicy.load_checkpoint_safely(str(tmp_path / "p.ckpt"))
    exported = load_weights(save_weights(policy, tmp_path / "entry"))
    for p in (reloaded, exported):
        assert CloudSpec.of_policy(p) == CloudSpec(box, 64)


def test_a_store_without_a_crop_records_the_count_only_and_a_bad_crop_is_named(tmp_path):
    import zarr
    from helpers import write_synthetic_store

    from datamodules import EpisodeDataModule
    from equiform.errors import DatasetError

    store = write_synthetic_store(tmp_path / "s.zarr", n_episodes=3, episode_length=20, n_points=64)
    dm = EpisodeDataModule(str(store), batch_size=8, val_ratio=0.2, seed=0)
    dm.setup("fit")
    assert dm.observed_cloud() == {"num_points": 64, "crop": None}
    with pytest.raises(UserInputError, match="records no workspace crop box"):
        CloudSpec.from_record(dm.observed_cloud(), "zoo:x/y")
    zarr.open_group(str(store), mode="r+").attrs["cloud_crop"] = {"low": [0, 0, 1], "high": [1, 1, 0.5]}
    dm = EpisodeDataModule(str(store), batch_size=8, val_ratio=0.2, seed=0)
    dm.setup("fit")
    with pytest.raises(DatasetError, match=r"s.zarr': attribute 'cloud_crop': expected finite 3-vectors with low < high"):
        dm.observed_cloud()
