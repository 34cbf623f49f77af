"""`equiform eval`: rollouts, the obs-frame perturbation and its mapping back, bad checkpoints."""

from __future__ import annotations

import json
import subprocess
import sys

import lightning as L
import numpy as np
import pytest
import torch

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from policy_helpers import (
    box_samples,  # noqa: E402
    small_model_config,  # noqa: E402
)

from equiform import EquiFormPolicy  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.evaluation import evaluate as ev  # noqa: E402


def _eval(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "equiform.cli", "eval", *args], capture_output=True, text=True, cwd=cwd, timeout=900)


@pytest.mark.slow
def test_eval_of_the_scripted_expert_on_stack_d1(tmp_path):
    r = _eval("--checkpoint", "expert", "--task", "stack_d1", "--episodes", "10", "--workers", "2",
              "--out", str(tmp_path / "r.json"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp_path / "r.json").read_text())
    assert [x["seed"] for x in result["results"]] == list(range(100000, 100010))
    assert result["success_rate"] >= 0.9, result
    assert "stack_d1: success" in r.stdout


@pytest.mark.slow
def test_expert_planning_from_transformed_observations_keeps_success_under_obs_rotation(tmp_path):
    r = _eval("--checkpoint", "expert", "--task", "stack_d1", "--episodes", "10", "--workers", "2",
              "--obs-rotate-deg", "180", "--out", str(tmp_path / "r.json"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["success_rate"] >= 0.9, result
    assert result["config"]["obs_rotate_deg"] == 180


def test_obs_transform_round_trips_actions_and_moves_observations():
    rng = np.random.default_rng(0)
    cfg = ev.EvalConfig(task="stack_d1", obs_rotate_deg=180)
    tr = ev._obs_transform(cfg, rng)
    from equiform.sim.actions import pose_action, split_pose_action
    from equiform.sim.geometry_np import yaw_matrix_np

    R, p = yaw_matrix_np(0.7), np.array([0.1, 0.2, 1.0])
    obs = {"robot0_eef_pos": p, "robot0_eef_quat": np.array([0, 0, np.sin(0.35), np.cos(0.35)]),
           "object_pos": np.zeros((2, 3)), "object_rot": np.stack([np.eye(3)] * 2),
           "point_cloud": rng.normal(size=(16, 3)).astype(np.float32)}
    moved = tr.observation(obs)
    # an action expressed in the moved frame (the eef pose there) maps back to the world pose
    a_moved = pose_action(moved["robot0_eef_pos"], tr.R @ R, 1.0)
    pos, rot, _ = split_pose_action(tr.action_back(a_moved))
    np.testing.assert_allclose(pos, p, atol=1e-9)
    np.testing.assert_allclose(rot, R, atol=1e-9)
    np.testing.assert_allclose(moved["point_cloud"], obs["point_cloud"] @ tr.R.T + tr.t, atol=1e-5)


def test_without_mapping_actions_back_the_expert_fails(monkeypatch):
    """Negative control: the rotation test above is only meaningful if a wrong mapping breaks it."""
    monkeypatch.setattr(ev.ObsTransform, "action_back", lambda self, a: a)
    cfg = ev.EvalConfig(task="stack_d1", episodes=3, obs_rotate_deg=180, max_steps=150, seed=1)
    result = ev.evaluate(cfg, progress=False)
    assert result["successes"] == 0, result


def test_partial_and_noise_keep_cloud_size():
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(1024, 3)).astype(np.float32)
    out = ev.corrupt_cloud(pc, 0.01, 0.3, rng)
    assert out.shape == pc.shape and np.isfinite(out).all()
    assert not np.allclose(np.sort(out[:, 0]), np.sort(pc[:, 0]))


def _checkpoint(tmp_path, schema: str):
    policy = EquiFormPolicy.from_config({**small_model_config(), "schema": schema})
    if schema == "mimicgen":  # an untrained policy with a plausible normalizer (world-frame ranges)
        policy.fit_normalizer(box_samples(policy, centre=(0.0, 0.0, 1.0), size=0.5, seed=0))
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, accelerator="cpu")
    trainer.strategy.connect(policy)
    path = tmp_path / f"{schema}.ckpt"
    trainer.save_checkpoint(path)
    return path


def test_checkpoint_with_a_two_arm_action_layout_is_rejected(tmp_path):
    ckpt = _checkpoint(tmp_path, "robotwin")
    with pytest.raises(UserInputError, match=r"action layout does not match task 'stack_d1'.*action_dim 20.*needs 1 arm and action_dim 10"):
        ev.load_policy(str(ckpt), "stack_d1")
    r = _eval("--checkpoint", str(ckpt), "--task", "stack_d1", "--episodes", "1", cwd=tmp_path)
    assert r.returncode == 2 and "action layout does not match" in r.stderr and "Traceback" not in r.stderr


def test_eval_bad_inputs_are_clear_errors(tmp_path):
    r = _eval("--checkpoint", "expert", "--task", "stack_d5", "--episodes", "1", cwd=tmp_path)
    assert r.returncode == 2 and "unknown task 'stack_d5'; known tasks" in r.stderr
    r = _eval("--checkpoint", str(tmp_path / "missing.ckpt"), "--task", "lift", "--episodes", "1", cwd=tmp_path)
    assert r.returncode == 2 and "no such file" in r.stderr


@pytest.mark.slow
def test_eval_runs_a_real_checkpoint(tmp_path):
    ckpt = _checkpoint(tmp_path, "mimicgen")
    r = _eval("--checkpoint", str(ckpt), "--task", "lift", "--episodes", "1", "--max-steps", "16",
              "--noise-std", "0.01", "--partial", "0.1", "--out", str(tmp_path / "r.json"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["episodes"] == 1 and result["results"][0]["steps"] == 16


@pytest.mark.slow
def test_sim_eval_callback_rolls_out_the_live_module(tmp_path):
    from equiform.evaluation.callback import SimEvalCallback

    ckpt = _checkpoint(tmp_path, "mimicgen")
    from equiform.model.policy import EquiFormPolicy

    policy = EquiFormPolicy.load_from_checkpoint(str(ckpt), map_location="cpu", weights_only=True)
    policy.train()
    cb = SimEvalCallback("lift", every_n_epochs=1, episodes=1, max_steps=8)
    result = cb.run(policy)
    assert result["episodes"] == 1 and result["results"][0]["steps"] == 8
    assert policy.training  # restored
    with pytest.raises(KeyError, match="unknown task"):
        SimEvalCallback("nope")


@pytest.mark.slow
def test_episode_results_do_not_depend_on_the_number_of_workers(tmp_path):
    # each episode's sampling noise comes from (seed, episode index): two workers that each start
    # from the same generator state would otherwise give episode 1 the noise of episode 0
    ckpt = _checkpoint(tmp_path, "mimicgen")
    runs = {}
    for workers in (1, 2):
        cfg = ev.EvalConfig(task="lift", checkpoint=str(ckpt), episodes=2, workers=workers, max_steps=12)
        runs[workers] = ev.evaluate(cfg, progress=False)["results"]
    assert runs[1] == runs[2]
    policy = ev.load_policy(str(ckpt), "lift", 0)
    env = ev._make_env(ev.EvalConfig(task="lift", checkpoint=str(ckpt)))
    history = {k: np.stack([v, v]) for k, v in env.reset(100000).items()}
    env.close()
    policy.reset(1)
    first = policy.act(history)
    policy.reset(0)
    policy.act(history)
    policy.reset(1)
    assert np.array_equal(policy.act(history), first)  # reseeded per episode, whatever ran before


def test_the_policy_runs_on_a_fixed_thread_count_during_rollouts(tmp_path, monkeypatch):
    # matmul results depend on the thread count; a fixed count keeps eval reproducible across settings
    ckpt = _checkpoint(tmp_path, "mimicgen")
    policy = ev.load_policy(str(ckpt), "lift", 0)
    seen = []
    real = policy.policy.predict_action
    monkeypatch.setattr(policy.policy, "predict_action", lambda *a, **k: (seen.append(torch.get_num_threads()), real(*a, **k))[1])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        env = ev._make_env(ev.EvalConfig(task="lift", checkpoint=str(ckpt)))
        frame = env.reset(100000)
        env.close()
        policy.act({k: np.stack([v, v]) for k, v in frame.items()})
        assert seen == [ev.EVAL_THREADS] and torch.get_num_threads() == 2  # restored afterwards
    finally:
        torch.set_num_threads(before)


# --- fresh initial states and camera-like partial visibility ------------------------------------
class _FakeEnv:
    """A task environment whose observation does not depend on the reset seed (only records it)."""

    max_steps = 6

    def __init__(self) -> None:
        self.seeds: list[int] = []
        self.clouds: list[bool] = []  # with_cloud of every step
        rng = np.random.default_rng(0)
        self.obs = {"point_cloud": rng.normal(size=(256, 3)).astype(np.float32), "robot0_eef_pos": np.zeros(3),
                    "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]), "robot0_gripper_qpos": np.zeros(2)}

    def progress(self) -> dict[str, bool]:
        return {"grasped": False}

    def reset(self, seed: int) -> dict:
        self.seeds.append(seed)
        return {k: v.copy() for k, v in self.obs.items()}

    def step(self, action, with_cloud: bool = True) -> dict:
        self.clouds.append(with_cloud)
        return {k: v.copy() for k, v in self.obs.items() if with_cloud or k != "point_cloud"}

    def success(self) -> bool:
        return False


class _RecordingPolicy:
    n_obs_steps = 2

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []
        self.resets: list[int] = []

    def reset(self, episode: int = 0) -> None:
        self.resets.append(episode)

    def act(self, history: dict) -> np.ndarray:
        self.seen.append(history["point_cloud"].copy())
        return np.zeros((3, 10))


def test_first_seed_changes_the_initial_states_and_nothing_else():
    runs = {}
    for first in (100_000, 7):
        env, policy = _FakeEnv(), _RecordingPolicy()
        cfg = ev.EvalConfig(task="stack_d1", partial=0.2, noise_std=0.01, obs_rotate_deg=90, first_seed=first)
        results = [ev.run_episode(env, policy, cfg, i) for i in range(3)]
        runs[first] = (env.seeds, policy.resets, policy.seen, [r["seed"] for r in results])
    assert runs[100_000][0] == [100_000, 100_001, 100_002] and runs[7][0] == [7, 8, 9]
    assert runs[7][3] == [7, 8, 9]
    assert runs[100_000][1] == runs[7][1]  # the policy's sampling noise: seeded by the episode index
    assert len(runs[7][2]) == len(runs[100_000][2])
    assert all(np.array_equal(a, b) for a, b in zip(runs[100_000][2], runs[7][2]))  # the same perturbations
    with pytest.raises(UserInputError, match="--first-seed must be >= 0"):
        ev.EvalConfig(task="stack_d1", first_seed=-1).check()


def test_rollout_renders_only_the_clouds_the_policy_reads():
    # chunks of 3 actions, 2 observation steps: the first step of each chunk skips its cloud, the
    # last two (the next prediction's history) have one; every prediction sees full clouds
    env, policy = _FakeEnv(), _RecordingPolicy()
    ev.run_episode(env, policy, ev.EvalConfig(task="stack_d1", obs_rotate_deg=90), 0)
    assert env.clouds == [False, True, True, False, True, True]
    assert all(h.shape == (2, 256, 3) for h in policy.seen)
    # a per-frame corruption draws from every cloud: all are rendered (the draws stay those of before)
    env = _FakeEnv()
    ev.run_episode(env, _RecordingPolicy(), ev.EvalConfig(task="stack_d1", noise_std=0.01), 0)
    assert env.clouds == [True] * 6


def test_first_seed_range_overlapping_the_training_seeds_is_reported(tmp_path):
    import yaml
    import zarr

    store = tmp_path / "train.zarr"
    root = zarr.open_group(str(store), mode="w", zarr_format=2)
    root.create_group("data").create_array("episode_seed", data=np.repeat(np.arange(10, 20), 3))
    entry = tmp_path / "entry"
    entry.mkdir()
    (entry / "config.yaml").write_text(yaml.safe_dump({"data": {"path": str(store)}}))
    cfg = ev.EvalConfig(task="stack_d1", checkpoint=str(entry), episodes=5, first_seed=0)
    assert ev.training_seed_overlap(cfg) is None  # seeds 0..4: none of 10..19
    cfg.first_seed = 8
    message = ev.training_seed_overlap(cfg)
    assert message is not None and "3 of the initial states (seeds 8..12)" in message and "10..19" in message
    cfg.first_seed = 100_000
    assert ev.training_seed_overlap(cfg) is None
    (entry / "config.yaml").write_text(yaml.safe_dump({"data": {"path": str(tmp_path / "gone.zarr")}}))
    cfg.first_seed = 8
    assert ev.training_seed_overlap(cfg) is None  # the store is not here: nothing to compare


def test_a_dropped_camera_leaves_its_view_out_of_the_cloud():
    from equiform.sim.env import SimEnv

    env = SimEnv("lift", point_cloud=True, cloud_backend="raycast")
    try:
        env.reset(100_000)
        data = env.env.sim.data._data
        source = env.cloud
        full = source.raw_points(data)
        per_camera = {}
        for cam in source.cameras:
            source.drop_camera(cam)
            per_camera[cam] = source.raw_points(data).shape[0]
        source.drop_camera(None)
        assert source.raw_points(data).shape == full.shape
        assert all(0 < n < full.shape[0] for n in per_camera.values())
        assert sum(full.shape[0] - n for n in per_camera.values()) == full.shape[0]  # each point is one camera's
        source.drop_camera("agentview")
        assert source(data).shape == (1024, 3)  # still the policy's cloud size
        with pytest.raises(UserInputError, match="not a camera of this task's cloud"):
            source.drop_camera("frontview_typo")
    finally:
        env.close()
    with pytest.raises(UserInputError, match="--drop-camera 'nope': not a camera of lift"):
        ev.EvalConfig(task="lift", drop_camera="nope").check()
    cfg = ev.EvalConfig(task="lift", drop_camera="random")
    cfg.check()
    picks = {ev.dropped_camera(cfg, i) for i in range(40)}
    assert picks == set(ev.task_cameras("lift"))  # every camera gets dropped in some episode
    assert ev.dropped_camera(cfg, 3) == ev.dropped_camera(cfg, 3)
