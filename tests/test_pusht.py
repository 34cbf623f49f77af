"""3D Push-T: gym-pusht observed as a 9-point cloud on z = 0, planar actions, the planning expert."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

from datamodules.store import ZarrEpisodeStore  # noqa: E402
from equiform import EquiFormPolicy  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.evaluation.evaluate import CheckpointPolicy, EvalConfig, evaluate  # noqa: E402
from equiform.geometry.rotations import yaw_rotation  # noqa: E402
from equiform.model.processor import (  # noqa: E402
    action_from_raw,
    join_action,
    split_action,
    transform_action,
    transform_observation,
)
from equiform.model.schema import PoseLayout, get_schema  # noqa: E402
from equiform.sim.generate import generate  # noqa: E402
from equiform.sim.pusht import (  # noqa: E402
    GOAL_Z,
    METRES_PER_UNIT,
    PushTSimEnv,
    goal_keypoints,
    import_gym_pusht,
)
from equiform.sim.pusht_expert import PushTExpert  # noqa: E402
from equiform.testing import assert_equivariant, box_normalizer_samples  # noqa: E402

EXPERT_EPISODES = 10  # ~6-10 s each on a shared 2-core CPU; 20/20 on seeds 100000.. measured with `equiform eval`


def pusht_policy_config(group: str = "SO2", k: int = 10) -> dict:
    return {
        "schema": "pusht",
        "encoder": {"class_path": "equiform.stages.VNCanonicalEncoder",
                    "init_args": {"group": group, "channels": 24, "frame_hidden": [48, 24], "k": k,
                                  "point_encoder": {"class_path": "equiform.stages.LocalAggregationEncoder",
                                                    "init_args": {"stages": [[k, k, 64], [k, k, 128]]}}}},
        "contrastive": {"class_path": "equiform.stages.EquivariantContrastive", "init_args": {"jitter_std": 0.005}},
        "head": {"class_path": "equiform.stages.DDIMHead",
                 "init_args": {"noise_net": {"class_path": "equiform.stages.ConditionalUnet1D",
                                             "init_args": {"down_dims": [32, 64, 128]}}}},
    }


def test_planar_layout_splits_and_joins():
    schema = get_schema("pusht")
    layout = schema.action_layout
    assert layout == PoseLayout(num_arms=1, position_dim=2, rotation=False, gripper_dim=0)
    assert (schema.action_dim, schema.raw_action_dim, schema.state_layout.width) == (2, 2, 2)
    assert get_schema("mimicgen").action_layout.width == 10 and get_schema("robotwin").action_layout.width == 20
    a = torch.tensor([[0.25, 0.125]], dtype=torch.float64)
    pos, cols, grip = split_action(a, layout)
    assert pos.tolist() == [[[0.25, 0.125, 0.0]]] and cols.shape == (1, 1, 0, 3) and grip.shape == (1, 1, 0)
    assert torch.equal(join_action(pos, cols, grip, layout), a)
    # a yaw of 90 degrees and an in-plane shift move (x, y) to (-y + tx, x + ty)
    moved = transform_action(schema, a[0], yaw_rotation(torch.tensor(np.pi / 2, dtype=torch.float64)),
                             torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(moved, torch.tensor([0.5 - 0.125, 0.25], dtype=torch.float64))
    with pytest.raises(UserInputError, match="planar"):
        transform_action(schema, a[0], torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64))


def test_expert_solves_seeded_episodes():
    env, expert = PushTSimEnv(), PushTExpert()
    solved, lengths = 0, []
    for seed in range(EXPERT_EPISODES):
        obs = env.reset(seed)
        expert.reset()
        for step in range(env.max_steps):
            obs = env.step(expert.act(obs))
            if env.success():
                break
        solved += env.success()
        lengths.append(step + 1)
        assert env.success() == (env.coverage() > 0.95)  # gym_pusht's own criterion
    assert solved >= 0.8 * EXPERT_EPISODES, (solved, lengths)


def test_stored_episode_holds_gym_pusht_keypoints_in_metres(tmp_path):
    path = tmp_path / "pusht.zarr"
    assert generate("pusht", 1, path, seed=3, progress=False) == 1
    store = ZarrEpisodeStore(path)
    cloud, agent, action = store.read("point_cloud", 0, store.num_steps), store.read("agent_pos", 0, store.num_steps), \
        store.read("action", 0, store.num_steps)
    steps = store.num_steps
    assert cloud.shape == (steps, 9, 3) and agent.shape == (steps, 2) and action.shape == (steps, 2)
    assert np.all(cloud[..., 2] == 0)
    # replay the stored actions in gym_pusht itself: the cloud is its keypoints (and the pusher), in mm -> m
    raw = import_gym_pusht().PushTEnv(obs_type="environment_state_agent_pos")
    obs, _ = raw.reset(seed=3)
    for t in range(steps):
        kp = obs["environment_state"].reshape(8, 2)
        np.testing.assert_allclose(cloud[t, :8, :2], kp * METRES_PER_UNIT, atol=1e-6)
        np.testing.assert_allclose(cloud[t, 8, :2], obs["agent_pos"] * METRES_PER_UNIT, atol=1e-6)
        np.testing.assert_allclose(agent[t], obs["agent_pos"] * METRES_PER_UNIT, atol=1e-6)
        obs, _, terminated, _, info = raw.step(action[t].astype(np.float64) / METRES_PER_UNIT)
    assert terminated and info["coverage"] > 0.95  # the episode was written because it succeeded


def test_the_goal_task_adds_the_goal_keypoints_above_the_plane():
    plain, goal = PushTSimEnv("pusht"), PushTSimEnv("pusht_goal")
    a, b = plain.reset(5), goal.reset(5)
    assert a["point_cloud"].shape == (9, 3) and b["point_cloud"].shape == (17, 3)
    assert np.array_equal(b["point_cloud"][:9], a["point_cloud"]) and np.all(b["point_cloud"][9:, 2] == np.float32(GOAL_Z))
    # the goal rows are the block's keypoints (gym_pusht's get_keypoints) once the block sits on the goal pose
    env = goal.env
    env.block.angle = env.goal_pose[2]  # angle first: pymunk turns a body about its centre of gravity
    env.block.position = tuple(env.goal_pose[:2])
    assert env._get_coverage() > 0.999
    np.testing.assert_allclose(env.get_keypoints(env._block_shapes), goal_keypoints(env), atol=1e-9)
    np.testing.assert_allclose(goal.observation()["point_cloud"][9:, :2], goal.observation()["point_cloud"][:8, :2], atol=1e-6)


@pytest.mark.parametrize("task, n_points", [("pusht", 9), ("pusht_goal", 17)])
def test_pusht_policy_is_planar_equivariant(task, n_points):
    torch.manual_seed(0)
    # k covers the cloud: the T's keypoints have equal pairwise distances, and a k-nearest graph or a
    # farthest-point subset that must break those ties flips between rotated copies (float rounding)
    policy = EquiFormPolicy.from_config(pusht_policy_config("SO2", k=n_points))
    policy.fit_normalizer(box_normalizer_samples(policy, n_points=n_points, centre=(0.25, 0.25, 0.0), size=0.5))
    env = PushTSimEnv(task)
    first = env.reset(7)
    second = env.step(first["agent_pos"] + np.array([0.02, -0.01]))
    obs = {k: torch.from_numpy(np.stack([first[k], second[k]])) for k in ("point_cloud", "agent_pos")}
    err = assert_equivariant(policy, obs, group="SO2", n=16)  # float32, < 1e-4 m
    assert err.position_m < 1e-4
    # the check can fail: actions that ignore the motion are off by the translation (up to 0.5 m)
    moved = transform_observation(policy.schema, obs, yaw_rotation(torch.tensor(1.0, dtype=torch.float64)),
                                  torch.tensor([0.1, 0.05, 0.0], dtype=torch.float64))
    gen = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    base = policy.predict_action(obs, generator=gen())
    assert float((policy.predict_action(moved, generator=gen()) - base).abs().max()) > 1e-2


def test_planar_schema_refuses_an_so3_encoder():
    with pytest.raises(UserInputError, match="group=SO2"):
        EquiFormPolicy.from_config(pusht_policy_config("SO3"))


def test_eval_runs_a_short_episode_with_coverage_progress():
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(pusht_policy_config("SO2"))
    policy.fit_normalizer(box_normalizer_samples(policy, n_points=9, centre=(0.25, 0.25, 0.0), size=0.5))
    cfg = EvalConfig(task="pusht", checkpoint="in-memory", episodes=1, max_steps=8, obs_rotate_deg=90.0)
    result = evaluate(cfg, policy=CheckpointPolicy(policy, "pusht"), progress=False)
    r = result["results"][0]
    assert r["seed"] == 100000 and r["steps"] == 8 and not r["success"]
    assert set(r["progress"]) == {"coverage_25", "coverage_50", "coverage_75", "coverage_90"}
    assert 0.0 <= r["max_coverage"] < 0.95
    assert r["progress"]["coverage_25"] == (r["max_coverage"] >= 0.25)
    # the policy's actions are (x, y) pusher targets in metres, as the simulator executes them
    obs = PushTSimEnv().reset(100000)
    raw = policy.predict_action({k: np.stack([obs[k]] * 2) for k in ("point_cloud", "agent_pos")})
    assert action_from_raw(policy.schema, raw).shape == (policy.n_action_steps, 2)
