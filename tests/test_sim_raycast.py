"""Ray-cast point clouds (``cloud_backend="raycast"``) against the GL-rendered ones."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

import mujoco  # noqa: E402  (after equiform.sim: it picks the headless GL backend)

from equiform.errors import UserInputError  # noqa: E402
from equiform.sim.env import SimEnv  # noqa: E402
from equiform.sim.experts import WaypointExpert  # noqa: E402
from equiform.sim.pointcloud import (  # noqa: E402
    DepthPointCloud,
    RayCastPointCloud,
    chamfer_report,
    crop_and_sample,
    pixel_rays,
    rays_crossing_box,
)

REPO = Path(__file__).resolve().parents[1]
# Agreement thresholds (metres). Measured over 12 states of stack_d1 and lift (benchmarks/
# sim_benchmark.py --agreement): in-box clouds before sampling, mean <= 0.07 mm and p95 <= 0.4 mm
# in both directions; the stored 1024-point clouds mean <= 1 mm (FPS picks other points once any
# point differs; the rendered cloud against itself sampled from another start is as far apart).
RAW_MEAN_MAX = 0.3e-3
RAW_P95_MAX = 1.0e-3
STORED_MEAN_MAX = 2.0e-3


@pytest.fixture(scope="module")
def lift_env():
    env = SimEnv("lift", point_cloud=False)
    yield env
    env.close()


def _expert_states(env: SimEnv, seed: int, at_steps: tuple[int, ...]):
    """Yield at the given step counts of an expert episode from ``reset(seed)``."""
    obs, expert = env.reset(seed), WaypointExpert(env.spec.name)
    for step in range(max(at_steps) + 1):
        if step in at_steps:
            yield step
        obs = env.step(expert.act(obs))


@pytest.mark.parametrize("task", ["stack_d1", "lift"])
def test_raycast_cloud_agrees_with_the_rendered_cloud_within_a_millimetre(task):
    env = SimEnv(task, point_cloud=False)
    model, data = env.env.sim.model._model, env.env.sim.data._data
    rendered_src = DepthPointCloud(model, env.spec.cameras)
    ray_src = RayCastPointCloud(model, env.spec.cameras)
    box = rendered_src.box
    try:
        reports = []
        for seed in (0, 1):
            for _ in _expert_states(env, seed, (0, 25, 50)):
                rendered, cast = rendered_src.raw_points(data), ray_src.raw_points(data)
                rendered, cast = rendered[box.contains(rendered)], cast[box.contains(cast)]
                assert 1500 < cast.shape[0] < 6000 and abs(cast.shape[0] - rendered.shape[0]) < 0.02 * rendered.shape[0]
                raw = chamfer_report(cast, rendered)
                stored = chamfer_report(crop_and_sample(cast, box, 1024), crop_and_sample(rendered, box, 1024))
                reports.append((raw, stored))
    finally:
        rendered_src.close()
        env.close()
    for raw, stored in reports:
        assert raw["a_to_b_mean"] < RAW_MEAN_MAX and raw["b_to_a_mean"] < RAW_MEAN_MAX, raw
        assert raw["a_to_b_p95"] < RAW_P95_MAX and raw["b_to_a_p95"] < RAW_P95_MAX, raw
        assert stored["a_to_b_mean"] < STORED_MEAN_MAX and stored["b_to_a_mean"] < STORED_MEAN_MAX, stored


def test_with_the_rendered_geom_groups_the_ray_depth_is_the_rendered_depth_pixel_for_pixel(lift_env):
    """Same intrinsics, extrinsics and pixel centres: casting the groups the cameras draw (0-2)
    reproduces the depth images except at a few silhouette pixels (the renderer samples MSAA
    positions, the rays go through pixel centres)."""
    model, data = lift_env.env.sim.model._model, lift_env.env.sim.data._data
    rendered_src = DepthPointCloud(model, lift_env.spec.cameras)
    ray_src = RayCastPointCloud(model, lift_env.spec.cameras, geom_groups=(0, 1, 2))
    try:
        for _ in _expert_states(lift_env, 0, (0, 30)):
            for camera, r, c in zip(lift_env.spec.cameras, rendered_src.render_depth(data), ray_src.depth_images(data)):
                assert np.isfinite(c).all(), camera  # the room's walls and floor close every view
                diff = c - r
                assert (np.abs(diff) > 1e-3).mean() < 0.04, camera
                # robosuite's invisible (alpha 0) sites wrote depth before camera_scene_option hid
                # them: 22-92 pixels per camera were > 1 cm nearer than any geom
                assert (diff > 0.01).sum() <= 3, camera
    finally:
        rendered_src.close()


def test_eye_in_hand_rays_see_the_gripper_as_single_rays_do(lift_env):
    """mj_multiRay's body prefilter drops geoms next to the camera (15% of the eye-in-hand pixels
    missed the hand); the private model without body bounding volumes must equal mj_ray per pixel."""
    model, data = lift_env.env.sim.model._model, lift_env.env.sim.data._data
    ray_src = RayCastPointCloud(model, ["robot0_eye_in_hand"])
    lift_env.reset(3)
    cid = ray_src.camera_ids[0]
    depth = ray_src.depth_images(data)[0].reshape(-1)
    dirs = pixel_rays(model, cid, ray_src.size) @ data.cam_xmat[cid].reshape(3, 3).T
    groups = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)
    geom = np.zeros(1, dtype=np.int32)
    single = np.array([mujoco.mj_ray(model, data, data.cam_xpos[cid].copy(), d.copy(), groups, 1, -1, geom) for d in dirs])
    np.testing.assert_allclose(depth, np.where(single >= 0, single, np.inf), rtol=0, atol=1e-6)
    near = depth < 0.1  # the hand's own collision mesh in the lower image rows (what the prefilter lost)
    assert near.mean() > 0.05


def test_fixed_cameras_reuse_their_rays_and_the_eye_in_hand_camera_follows_the_arm(lift_env):
    model, data = lift_env.env.sim.model._model, lift_env.env.sim.data._data
    cameras = lift_env.spec.cameras
    ray_src = RayCastPointCloud(model, cameras)
    obs = lift_env.reset(0)
    expert = WaypointExpert("lift")
    ray_src.raw_points(data)
    fixed_before = ray_src._cache[ray_src.camera_ids[0]]
    hand_before = ray_src._cache[ray_src.camera_ids[3]]
    for _ in range(5):
        obs = lift_env.step(expert.act(obs))
    cloud = ray_src(data)
    assert ray_src._cache[ray_src.camera_ids[0]] is fixed_before  # birdview: rays computed once
    hand_after = ray_src._cache[ray_src.camera_ids[3]]
    assert np.linalg.norm(hand_after.pos - hand_before.pos) > 1e-3  # the arm moved the camera
    np.testing.assert_array_equal(hand_after.pos, data.cam_xpos[ray_src.camera_ids[3]])
    fresh = RayCastPointCloud(model, cameras)(data)  # no cache: the same cloud, bit for bit
    np.testing.assert_array_equal(cloud, fresh)


def test_only_rays_that_cannot_reach_the_box_are_skipped(lift_env):
    model, data = lift_env.env.sim.model._model, lift_env.env.sim.data._data
    ray_src = RayCastPointCloud(model, lift_env.spec.cameras)
    lift_env.reset(1)
    for cid, depth in zip(ray_src.camera_ids, ray_src.depth_images(data)):
        dirs = pixel_rays(model, cid, ray_src.size) @ data.cam_xmat[cid].reshape(3, 3).T
        points = data.cam_xpos[cid] + dirs * np.where(np.isfinite(depth), depth, 0.0).reshape(-1, 1)
        in_box = ray_src.box.contains(points) & np.isfinite(depth).reshape(-1)
        kept = rays_crossing_box(data.cam_xpos[cid], dirs, ray_src.box)
        assert in_box.sum() > 50 and not (in_box & ~kept).any()
    bird = ray_src.camera_ids[0]
    bird_dirs = pixel_rays(model, bird, 84) @ data.cam_xmat[bird].reshape(3, 3).T
    assert rays_crossing_box(data.cam_xpos[bird], bird_dirs, ray_src.box).mean() < 0.5  # most of it looks past the box


def test_rgb_points_take_the_colour_of_their_pixel(lift_env):
    model, data = lift_env.env.sim.model._model, lift_env.env.sim.data._data
    ray_src = RayCastPointCloud(model, lift_env.spec.cameras, rgb=True)
    try:
        lift_env.reset(0)
        cloud = ray_src(data)
        assert cloud.shape == (1024, 6) and 0.0 <= cloud[:, 3:].min() and cloud[:, 3:].max() <= 1.0
        cube = lift_env.env.cube
        centre = data.xpos[model.body(cube.root_body).id]
        on_cube = np.all(np.abs(cloud[:, :3] - centre) < 0.021, axis=1)  # the 2 cm half-size red cube
        assert on_cube.sum() >= 10
        r, g, b = cloud[on_cube, 3:].mean(axis=0)
        assert r > 2 * g and r > 2 * b, (r, g, b)
    finally:
        ray_src.close()


def test_raycast_clouds_need_no_gl_and_the_render_backend_says_so(tmp_path):
    code = (
        "import equiform.sim\n"
        "from equiform.sim.env import SimEnv\n"
        "from equiform.sim.gl import GLUnavailableError\n"
        "env = SimEnv('lift', point_cloud=True, cloud_backend='raycast')\n"
        "cloud = env.reset(0)['point_cloud']\n"
        "assert env.cloud._renderer is None\n"
        "print('RAYCAST', cloud.shape, round(float(cloud[:, 2].min()), 3))\n"
        "try:\n"
        "    SimEnv('lift', point_cloud=True, cloud_backend='render')\n"
        "except GLUnavailableError:\n"
        "    print('RENDER REFUSED')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glfw"  # no display: GL contexts cannot be made
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "RAYCAST (1024, 3)" in proc.stdout and "RENDER REFUSED" in proc.stdout
    z_min = float(proc.stdout.split("RAYCAST (1024, 3) ")[1].split()[0])
    assert z_min >= 0.82  # the crop's lower face: table top 0.8 + 0.02


def test_an_unknown_backend_is_refused_before_the_simulator_starts(tmp_path):
    from equiform.sim.generate import generate

    expected = r"cloud_backend \(--cloud-backend\) must be one of \['raycast', 'render'\], got 'gl'"
    with pytest.raises(UserInputError, match=expected):
        SimEnv("lift", cloud_backend="gl")
    with pytest.raises(UserInputError, match="got 'gl'"):
        generate("lift", 1, tmp_path / "x.zarr", cloud_backend="gl", progress=False)
    assert not (tmp_path / "x.zarr").exists()
    cli = subprocess.run([sys.executable, "-c", "import sys; from equiform.cli import main; main(sys.argv[1:])", "data",
                          "generate", "lift", "--episodes", "1", "--out", str(tmp_path / "y.zarr"), "--cloud-backend", "gl"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 2 and "invalid choice: 'gl'" in cli.stderr and not (tmp_path / "y.zarr").exists()


@pytest.mark.slow
def test_cli_records_the_backend_and_resume_refuses_to_mix_backends(tmp_path):
    import zarr

    out = tmp_path / "lift.zarr"
    run = [sys.executable, "-c", "import sys; from equiform.cli import main; main(sys.argv[1:])", "data", "generate", "lift",
           "--episodes", "1", "--out", str(out)]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    first = subprocess.run(run + ["--cloud-backend", "render"], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert zarr.open_group(str(out), mode="r").attrs["cloud_backend"] == "render"
    before = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    second = subprocess.run(run[:-4] + ["--episodes", "2", "--out", str(out), "--resume"], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=600)  # default backend: raycast
    assert second.returncode == 2
    assert "holds clouds from the 'render' backend" in second.stderr and "--cloud-backend render" in second.stderr
    after = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert after == before  # refused before anything was written
