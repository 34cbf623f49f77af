"""Simulation tasks, point clouds and scripted experts (robosuite on MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest

# equiform.sim first: it selects the headless GL backend before mujoco is imported
pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from equiform.errors import UnknownTaskError  # noqa: E402
from equiform.sim.actions import (  # noqa: E402
    delta_from_pose_action,
    osc_from_pose_action,
    pose_action,
    pose_action_from_delta,
)
from equiform.sim.env import SimEnv  # noqa: E402
from equiform.sim.experts import WaypointExpert  # noqa: E402
from equiform.sim.generate import record_episode  # noqa: E402
from equiform.sim.geometry_np import quat_xyzw_from_matrix_np, yaw_matrix_np  # noqa: E402
from equiform.sim.tasks import TASKS, get_task  # noqa: E402

HALF_SIZES = {"cubeA": 0.02, "cubeB": 0.025}


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(UnknownTaskError, match=rf"unknown task 'stack_d9'; known tasks: {', '.join(sorted(TASKS))}$"):
        get_task("stack_d9")
    assert {"lift", "stack_d0", "stack_d1", "stack_three_d1", "two_arm_lift", "two_arm_handover"} <= set(TASKS)


def _box_surface_distance(local: np.ndarray, half: float) -> np.ndarray:
    """Distance of box-frame points to the surface of a cube of half-size ``half``."""
    q = np.abs(local) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + np.abs(inside)


@pytest.mark.slow
def test_stack_d1_point_cloud_lies_on_the_cubes_and_excludes_the_table():
    env = SimEnv("stack_d1", point_cloud=True)
    try:
        for seed in (0, 1):
            obs = env.reset(seed)
            pc = obs["point_cloud"]
            assert pc.shape == (1024, 3) and pc.dtype == np.float32
            for name, pos, rot in zip(env.object_names, obs["object_pos"], obs["object_rot"]):
                half = HALF_SIZES[name]
                local = (pc.astype(np.float64) - pos) @ rot  # rows: R^T (p - c)
                in_box = np.all(np.abs(local) <= half + 0.005, axis=1)
                assert in_box.sum() >= 20, f"{name}: only {in_box.sum()} points near the cube"
                near = _box_surface_distance(local[in_box], half) < 0.005
                assert near.mean() >= 0.95, f"{name}: {near.mean():.1%} of its points within 5 mm of the surface"
            # table top (z = 0.8) cropped away: nothing below table + 2 cm
            assert pc[:, 2].min() >= 0.82 - 1e-4
    finally:
        env.close()


def test_stack_d1_layout_and_seeding():
    env = SimEnv("stack_d1", point_cloud=False)
    try:
        a = env.reset(5)["object_pos"]
        b = env.reset(5)["object_pos"]
        c = env.reset(6)["object_pos"]
        np.testing.assert_allclose(a, b)  # same seed, same initial state
        assert not np.allclose(a, c)
        xy = np.concatenate([env.reset(s)["object_pos"][:, :2] for s in range(20)])
        assert np.abs(xy).max() <= 0.20 + 1e-6 and np.abs(xy).max() > 0.08  # D1 range, beyond D0's
    finally:
        env.close()


def test_delta_and_absolute_actions_round_trip():
    rng = np.random.default_rng(0)
    eef = np.array([0.1, -0.05, 1.0])
    q = quat_xyzw_from_matrix_np(yaw_matrix_np(0.3) @ np.diag([1.0, -1.0, -1.0]))
    for _ in range(20):
        delta = rng.uniform(-1, 1, 7)
        a10 = pose_action_from_delta(delta, eef, q)
        np.testing.assert_allclose(delta_from_pose_action(a10, eef, q), delta, atol=1e-9)
        osc = osc_from_pose_action(a10)
        assert osc.shape == (7,)
    pos = np.array([0.0, 0.1, 0.9])
    np.testing.assert_allclose(osc_from_pose_action(pose_action(pos, np.eye(3), 1.0)), [0, 0.1, 0.9, 0, 0, 0, 1], atol=1e-12)


# the nut tasks and the two-arm tasks run the same ten seeded expert episodes with their stage
# checks in tests/test_nut_tasks.py and tests/test_two_arm.py
EXPERT_CHECKED_ELSEWHERE = {"nut_assembly_d0", "square_d2", "two_arm_lift", "two_arm_handover"}


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(set(TASKS) - EXPERT_CHECKED_ELSEWHERE))
def test_expert_succeeds_in_9_of_10_seeded_episodes(task):
    env = SimEnv(task, point_cloud=False)
    try:
        results = [record_episode(env, seed).success for seed in range(10)]
    finally:
        env.close()
    assert sum(results) >= 9, f"{task}: expert succeeded in {sum(results)}/10 ({results})"


def test_expert_for_an_unknown_task_is_an_error():
    with pytest.raises(KeyError, match="no scripted expert for task 'nope'"):
        WaypointExpert("nope")
