"""Two-arm tasks (robosuite, two Pandas side by side): experts, the robotwin store layout, evaluation
of two-arm policies and the rigid observation transform applied to both arms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr

# equiform.sim first: it selects the headless GL backend before mujoco is imported
pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from policy_helpers import small_model_config  # noqa: E402

from equiform import EquiFormPolicy  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.evaluation import evaluate as ev  # noqa: E402
from equiform.geometry.rotations import matrix_from, quat_wxyz_from_matrix  # noqa: E402
from equiform.model.processor import action_from_raw, raw_to_roles  # noqa: E402
from equiform.model.schema import get_schema  # noqa: E402
from equiform.sim.actions import pose_action  # noqa: E402
from equiform.sim.arms import TWO_ARM  # noqa: E402
from equiform.sim.env import SimEnv  # noqa: E402
from equiform.sim.generate import generate  # noqa: E402
from equiform.sim.scripted_experts import make_expert  # noqa: E402
from equiform.testing import assert_equivariant, box_normalizer_samples  # noqa: E402

TASKS = ("two_arm_lift", "two_arm_handover")


def _rollout(env: SimEnv, task: str, seed: int) -> tuple[bool, int, dict[str, bool]]:
    expert, obs = make_expert(task), env.reset(seed)
    reached = {k: False for k in env.env.progress_stages}
    for step in range(env.max_steps):
        obs = env.step(expert.act(obs))
        reached = {k: reached[k] or v for k, v in env.env.progress().items()}
        if env.success() and expert.done:
            return True, step + 1, reached
    return env.success(), env.max_steps, reached


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_nine_of_ten_seeds_passing_every_stage(task):
    env = SimEnv(task, point_cloud=False)
    try:
        runs = [_rollout(env, task, seed) for seed in range(10)]
    finally:
        env.close()
    successes = [r for r in runs if r[0]]
    assert len(successes) >= 9, f"{task}: expert {len(successes)}/10; {[(s, r[1], r[2]) for s, r in enumerate(runs)]}"
    for _, steps, reached in successes:
        assert all(reached.values()), reached  # every stage, in a successful episode
        assert steps < env.max_steps


def test_two_arm_layout_is_the_robotwin_layout_and_left_is_the_plus_y_robot():
    assert TWO_ARM.schema == get_schema("robotwin")
    assert TWO_ARM.schema.rotation_encodings() == {"action": "rot6d_rows", "left_endpose": "quat_wxyz",
                                                   "right_endpose": "quat_wxyz"}
    env = SimEnv("two_arm_lift", point_cloud=False)
    try:
        obs = env.reset(0)
        bases = [env.env.robots[r].base_pos for r in TWO_ARM.robots]
        assert bases[0][1] > 0.2 and bases[1][1] < -0.2  # facing +x, the left arm is on the +y side
        assert obs["left_endpose"][1] > 0.15 and obs["right_endpose"][1] < -0.15
        assert set(obs) >= {"left_endpose", "right_endpose", "left_gripper", "right_gripper"}
        assert not any(k.startswith("robot0_") for k in obs)
    finally:
        env.close()


@pytest.fixture(scope="module")
def lift_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("two_arm") / "lift.zarr"
    generate("two_arm_lift", 1, path, seed=3, progress=False)
    return path


def test_stored_layout_keys_shapes_and_conventions(lift_store):
    g = zarr.open_group(str(lift_store), mode="r")
    d = {k: g["data"][k][:] for k in g["data"].array_keys()}
    assert set(d) == {"point_cloud", "left_endpose", "right_endpose", "left_gripper", "right_gripper", "action", "episode_seed"}
    T = int(g["meta/episode_ends"][-1])
    assert d["point_cloud"].shape == (T, 1024, 3) and d["action"].shape == (T, 20)
    for side in ("left", "right"):
        assert d[f"{side}_endpose"].shape == (T, 7) and d[f"{side}_gripper"].shape == (T, 1)
    assert all(v.dtype == np.float32 for k, v in d.items() if k != "episode_seed")
    assert g.attrs["schema"] == "robotwin" and g.attrs["task"] == "two_arm_lift"
    assert g.attrs["rotation_encodings"] == {"action": "rot6d_rows", "left_endpose": "quat_wxyz", "right_endpose": "quat_wxyz"}
    assert list(g.attrs["cameras"]) == ["head", "robot1_eye_in_hand", "robot0_eye_in_hand"]
    schema = get_schema("robotwin")
    schema.validate_shapes({k: v.shape[1:] for k, v in d.items()})

    # the first row is the reset state of seed 3: quaternions are w, x, y, z of the grip sites
    env = SimEnv("two_arm_lift", point_cloud=False)
    try:
        env.reset(3)
        for arm, side in enumerate(("left", "right")):
            pos, rot = env.eef_pose(arm)
            np.testing.assert_allclose(d[f"{side}_endpose"][0, :3], pos, atol=1e-6)
            q = quat_wxyz_from_matrix(torch.from_numpy(rot)).numpy()
            stored = d[f"{side}_endpose"][0, 3:]
            assert min(np.abs(stored - q).max(), np.abs(stored + q).max()) < 1e-6, (stored, q)
    finally:
        env.close()

    # grippers: openings in [0, 1]; robosuite starts half open (finger qpos 0.0208 of 0.04), the expert
    # opens them fully, then closes them on the handles (2 cm bars: about a quarter open)
    for side in ("left", "right"):
        grip = d[f"{side}_gripper"][:, 0]
        assert grip.min() >= 0.0 and grip.max() <= 1.0
        assert 0.45 < grip[0] < 0.6 and grip[:30].max() > 0.9 and grip[-1] < 0.4
    assert set(np.unique(d["action"][:, [9, 19]])) <= {0.0, 1.0}  # commanded openings

    # the action at t is the pose reached at t + 1, up to the OSC controller's lag (measured: median
    # 2 cm, max 4.6 cm while the commanded pose moves at 1.2 cm per step; 3-4 deg mean)
    roles = raw_to_roles(schema, {k: torch.from_numpy(v) for k, v in d.items()}, dtype=torch.float64)
    act = action_from_raw(schema, torch.from_numpy(d["action"]), dtype=torch.float64).reshape(T, 2, 10)
    for arm in range(2):
        err = (act[:-1, arm, :3] - roles["eef_pos"][1:, arm]).norm(dim=-1)
        assert float(err.median()) < 0.03 and float(err.max()) < 0.06, (arm, float(err.median()), float(err.max()))
        R_act = matrix_from(act[:-1, arm, 3:9], "rot6d_columns")
        cos = ((R_act.transpose(-1, -2) @ roles["eef_rot"][1:, arm]).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
        angle = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
        assert float(angle.median()) < 5 and float(angle.max()) < 25, (arm, float(angle.median()), float(angle.max()))
    # the cloud: world frame, inside the crop box above the table
    pc = d["point_cloud"]
    assert pc[..., 2].min() >= 0.82 - 1e-4 and np.abs(pc[..., :2]).max() <= 0.3 + 1e-4


def _tiny_two_arm_policy(encoder: dict | None = None) -> EquiFormPolicy:
    cfg = small_model_config(num_points=64, down_dims=(8, 16), schema=get_schema("robotwin"))
    if encoder is not None:
        cfg["encoder"] = encoder
    policy = EquiFormPolicy.from_config(cfg)
    policy.fit_normalizer(box_normalizer_samples(policy, centre=(0.0, 0.0, 1.0), size=0.6))
    return policy.eval()


def test_eval_runs_a_tiny_two_arm_policy_and_refuses_a_single_arm_one():
    policy = _tiny_two_arm_policy()
    ev.check_action_layout(policy, "two_arm_lift")  # accepted
    with pytest.raises(UserInputError, match=r"does not match task 'stack_d1'.*2 arm\(s\) and action_dim 20.*needs 1 arm and action_dim 10"):
        ev.check_action_layout(policy, "stack_d1")
    single = EquiFormPolicy.from_config({**small_model_config(num_points=64, down_dims=(8, 16)), "schema": "mimicgen"})
    with pytest.raises(UserInputError, match=r"does not match task 'two_arm_lift'.*needs 2 arms and action_dim 20"):
        ev.check_action_layout(single, "two_arm_lift")
    cfg = ev.EvalConfig(task="two_arm_lift", episodes=1, max_steps=4, obs_rotate_deg=45, noise_std=0.002)
    result = ev.evaluate(cfg, policy=ev.CheckpointPolicy(policy, "two_arm_lift"), progress=False)
    assert result["episodes"] == 1 and result["results"][0]["steps"] == 4
    assert set(result["progress"]) == {"left_grasped", "right_grasped", "both_grasped", "lifted"}


def test_obs_transform_moves_and_maps_back_both_arms_consistently():
    cfg = ev.EvalConfig(task="two_arm_handover", obs_yaw_deg=70.0, obs_translate=0.2)
    tr = ev._obs_transform(cfg, np.random.default_rng(0))
    assert tr.schema == TWO_ARM.schema and np.abs(tr.t).max() > 0
    env = SimEnv("two_arm_handover", point_cloud=False)
    try:
        world = env.reset(4)
        moved = tr.observation(world)
        pos, rot, grip = TWO_ARM.arm_poses(world)
        mpos, mrot, mgrip = TWO_ARM.arm_poses(moved)
        np.testing.assert_allclose(mpos, pos @ tr.R.T + tr.t, atol=1e-9)  # both arms in one moved frame
        np.testing.assert_allclose(mrot, tr.R @ rot, atol=1e-9)
        np.testing.assert_array_equal(mgrip, grip)
        # an action written in the moved frame (each arm: 3 cm above its moved pose, its moved
        # orientation, its own opening) maps back to the same poses in the world frame, per arm
        up = np.array([0.0, 0.0, 0.03])
        a_moved = np.concatenate([pose_action(mpos[i] + tr.R @ up, mrot[i], [0.25, 0.75][i]) for i in range(2)])
        back = TWO_ARM.arm_poses(TWO_ARM.observation(*_poses_of(tr.action_back(a_moved))))
        np.testing.assert_allclose(back[0], pos + up, atol=1e-9)
        np.testing.assert_allclose(back[1], rot, atol=1e-9)
        np.testing.assert_allclose(tr.action_back(a_moved)[[9, 19]], [0.25, 0.75])
        # the expert planning from moved observations acts as in the world frame (both arms)
        e_world, e_moved = make_expert("two_arm_handover"), make_expert("two_arm_handover")
        obs = world
        for _ in range(60):
            a = e_world.act(obs)
            np.testing.assert_allclose(tr.action_back(e_moved.act(tr.observation(obs))), a, atol=1e-7)
            obs = env.step(a)
    finally:
        env.close()


def _poses_of(action: np.ndarray) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]:
    """A ``(20,)`` policy-layout action → the (poses, grippers) arguments of ``ArmLayout.observation``."""
    from equiform.model.processor import actions_to_poses

    p, r, g = actions_to_poses(TWO_ARM.schema, torch.from_numpy(action))
    return [(p[i].numpy(), r[i].numpy()) for i in range(2)], [g[i].numpy() for i in range(2)]


def test_two_arm_policy_is_equivariant_on_a_simulated_observation(lift_store):
    """One frame for both arms: policy(T obs) = T policy(obs) for both arms' actions, < 1e-4 m (float32)."""
    g = zarr.open_group(str(lift_store), mode="r")
    obs = {k: torch.from_numpy(g["data"][k][20:22]) for k in ("point_cloud", "left_endpose", "right_endpose",
                                                              "left_gripper", "right_gripper")}
    vn = {"class_path": "equiform.stages.VNCanonicalEncoder", "init_args": {"channels": 24, "frame_hidden": [48, 24]}}
    torch.manual_seed(0)
    policy = _tiny_two_arm_policy(vn)
    err = assert_equivariant(policy, obs, n=6)
    assert err.position_m < 1e-4
    mlp = _tiny_two_arm_policy()  # the MLP encoder has no frame: the check must fail for it
    with pytest.raises(AssertionError, match="not SO3-equivariant"):
        assert_equivariant(mlp, obs, n=6)


def test_unknown_expert_lists_single_and_two_arm_experts():
    with pytest.raises(KeyError, match=r"no scripted expert for task 'nope'; experts exist for: .*lift.*two_arm_handover, two_arm_lift"):
        make_expert("nope")
