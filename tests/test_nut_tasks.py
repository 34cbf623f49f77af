"""The MimicGen nut tasks (nut_assembly_d0, square_d2): placements, progress stages, scripted expert."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from equiform.sim.actions import pose_action  # noqa: E402
from equiform.sim.env import SimEnv  # noqa: E402
from equiform.sim.geometry_np import matrix_from_quat_xyzw_np, yaw_of  # noqa: E402
from equiform.sim.nut_tasks import (  # noqa: E402
    NUT_ASSEMBLY_D0_BOUNDS,
    SQUARE_D2_NUT,
    SQUARE_D2_PEG,
)
from equiform.sim.scripted_experts import make_expert  # noqa: E402
from equiform.sim.tasks import get_task, progress_stages, task_from_robomimic_name  # noqa: E402

NUT_TASKS = ("nut_assembly_d0", "square_d2")


def test_registry_entries():
    assert get_task("nut_assembly_d0").max_steps == 500 and get_task("square_d2").max_steps == 400
    assert task_from_robomimic_name("NutAssembly_D0").name == "nut_assembly_d0"
    assert task_from_robomimic_name("Square_D2").name == "square_d2"
    assert "agentview_full" in get_task("square_d2").cameras and "agentview" not in get_task("square_d2").cameras
    assert "agentview" in get_task("nut_assembly_d0").cameras


def test_nut_assembly_d0_placements_are_mimicgen_bounds():
    env = SimEnv("nut_assembly_d0", point_cloud=False)
    try:
        assert env.object_names == ["SquareNut", "RoundNut", "peg1", "peg2"]
        pos = np.stack([env.reset(seed)["object_pos"] for seed in range(100)])  # (S, 4, 3)
    finally:
        env.close()
    for i, name in enumerate(("SquareNut", "RoundNut")):
        b = NUT_ASSEMBLY_D0_BOUNDS[name]
        assert all(b.contains(x, y) for x, y in pos[:, i, :2]), name
        # the whole range is used, not a corner of it
        assert np.ptp(pos[:, i, 1]) > 0.8 * (b.y[1] - b.y[0])
    np.testing.assert_allclose(pos[:, 2, :2], np.broadcast_to([0.23, 0.10], (100, 2)))  # robosuite's fixed pegs
    np.testing.assert_allclose(pos[:, 3, :2], np.broadcast_to([0.23, -0.10], (100, 2)))


def test_square_d2_placements_are_mimicgen_bounds_and_clear_of_the_peg():
    env = SimEnv("square_d2", point_cloud=False)
    try:
        assert env.object_names == ["SquareNut", "peg1"]
        obs = [env.reset(seed) for seed in range(200)]
        round_nut = env.env.sim.data.body_xpos[env.env.obj_body_id["RoundNut"]]
        round_peg = env.env.sim.data.body_xpos[env.env.sim.model.body_name2id("peg2")]
    finally:
        env.close()
    nut = np.stack([o["object_pos"][0] for o in obs])
    peg = np.stack([o["object_pos"][1] for o in obs])
    peg_yaw = np.array([yaw_of(o["object_rot"][1]) for o in obs])
    assert all(SQUARE_D2_NUT.contains(x, y) for x, y in nut[:, :2])
    assert all(SQUARE_D2_PEG.contains(x, y) for x, y in peg[:, :2])
    assert np.abs(nut[:, :2]).max() > 0.24 and np.abs(peg[:, :2]).max() > 0.24  # D2's wide range is used
    assert peg_yaw.min() >= -1e-9 and peg_yaw.max() <= np.pi / 2 + 1e-9 and np.ptp(peg_yaw) > 1.2
    # MimicGen's keep-out: nut horizontal radius (0.11) + the square peg's half-diagonal
    gap = np.linalg.norm(nut[:, :2] - peg[:, :2], axis=1)
    assert gap.min() > 0.11 + np.hypot(0.016, 0.016)
    assert round_nut[0] > 5 and round_peg[0] < -5  # both out of the scene


def test_square_d2_seeding_model_file_and_layout_rotation():
    env = SimEnv("square_d2", point_cloud=False)
    try:
        a = env.reset(3)["object_pos"]
        xml = env.model_xml()
        np.testing.assert_allclose(env.reset(3)["object_pos"], a)  # the peg is part of the seeded initial state
        assert not np.allclose(env.reset(4)["object_pos"][1], a[1])
        env.apply_model_file(xml)  # a recorded demo's model_file puts the peg back
        np.testing.assert_allclose(env.observe()["object_pos"][1], a[1], atol=1e-5)  # MJCF keeps 6 digits
    finally:
        env.close()
    turned = SimEnv("square_d2", point_cloud=False, layout_yaw=(90.0, 90.0))
    try:
        for _ in range(2):  # a second reset starts from the built poses again (no accumulation)
            b = turned.reset(3)["object_pos"]
            np.testing.assert_allclose(b[:, :2], np.stack([-a[:, 1], a[:, 0]], axis=1), atol=1e-9)
    finally:
        turned.close()


def _first_reached(env: SimEnv, seed: int) -> tuple[bool, int, dict[str, int | None]]:
    """One expert episode: success, length, and the first step at which each stage held."""
    expert = make_expert(env.spec.name)
    obs = env.reset(seed)
    first: dict[str, int | None] = {k: None for k in progress_stages(env.spec.name)}
    success = False
    for t in range(env.max_steps):
        obs = env.step(expert.act(obs))
        for k, v in env.env.progress().items():
            if v and first[k] is None:
                first[k] = t
        success = env.success()
        if success and expert.done:
            break
    return success, t + 1, first


@pytest.mark.slow
@pytest.mark.parametrize("task", NUT_TASKS)
def test_expert_succeeds_in_9_of_10_seeded_episodes_with_stages_in_order(task):
    env = SimEnv(task, point_cloud=False)
    try:
        runs = [_first_reached(env, seed) for seed in range(10)]
    finally:
        env.close()
    successes = [r[0] for r in runs]
    assert sum(successes) >= 9, f"{task}: {sum(successes)}/10, lengths {[r[1] for r in runs]}"
    for success, _, first in runs:
        if not success:
            continue
        steps = list(first.values())
        assert None not in steps, first  # every stage was reported
        assert steps == sorted(steps), first  # grasped <= lifted <= above_peg <= on_peg (per nut, square first)


@pytest.mark.parametrize("task", NUT_TASKS)
def test_random_actions_do_not_succeed(task):
    env = SimEnv(task, point_cloud=False)
    rng = np.random.default_rng(0)
    try:
        for seed in range(2):
            obs = env.reset(seed)
            pos, quat = obs["robot0_eef_pos"].copy(), obs["robot0_eef_quat"]
            rot = matrix_from_quat_xyzw_np(quat)
            for _ in range(120):
                target = pos + rng.uniform(-0.15, 0.15, 3)
                env.step(pose_action(target, rot, float(rng.choice([-1.0, 1.0]))))
                assert not env.success()
            assert not any(v for k, v in env.env.progress().items() if k.endswith("on_peg"))
    finally:
        env.close()
