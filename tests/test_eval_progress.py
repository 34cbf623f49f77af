"""Per-episode task progress in the evaluation results: how far a policy got, not only
whether it succeeded. Real robosuite episodes: the scripted expert must reach every stage, a random
policy none of the manipulation stages."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from equiform.evaluation import evaluate as ev  # noqa: E402
from equiform.sim.actions import pose_action  # noqa: E402
from equiform.sim.tasks import progress_stages  # noqa: E402


class RandomPolicy:
    """Uniform random absolute poses in a box above the table, random gripper commands."""

    n_obs_steps = 1

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, episode: int = 0) -> None:
        pass

    def act(self, history: dict[str, np.ndarray]) -> np.ndarray:
        pos = self.rng.uniform([-0.25, -0.25, 0.95], [0.25, 0.25, 1.15])
        yaw = self.rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0]])  # pointing down
        return pose_action(pos, R, float(self.rng.choice([-1.0, 1.0])))[None]


def test_the_scripted_expert_reaches_every_stack_stage_in_order():
    result = ev.evaluate(ev.EvalConfig(task="stack_d1", episodes=1, max_steps=250), ev.ExpertPolicy("stack_d1"), progress=False)
    episode = result["results"][0]
    assert episode["success"] is True
    assert list(episode["progress"]) == ["grasped", "lifted", "above_target", "stacked"] == list(progress_stages("stack_d1"))
    assert episode["progress"] == {"grasped": True, "lifted": True, "above_target": True, "stacked": True}
    assert result["progress"] == {"grasped": 1.0, "lifted": 1.0, "above_target": 1.0, "stacked": 1.0}
    json.dumps(result)  # the eval JSON carries it as plain data


def test_a_random_policy_reaches_no_stack_stage_and_the_summary_is_a_fraction():
    result = ev.evaluate(ev.EvalConfig(task="stack_d1", episodes=2, max_steps=40), RandomPolicy(0), progress=False)
    assert result["successes"] == 0
    for episode in result["results"]:
        assert episode["steps"] == 40
        assert episode["progress"] == {"grasped": False, "lifted": False, "above_target": False, "stacked": False}
    assert result["progress"] == {"grasped": 0.0, "lifted": 0.0, "above_target": 0.0, "stacked": 0.0}


def test_lift_progress_for_expert_and_random_policy_mixed_fraction():
    expert = ev.evaluate(ev.EvalConfig(task="lift", episodes=1, max_steps=150), ev.ExpertPolicy("lift"), progress=False)
    assert expert["results"][0]["progress"] == {"grasped": True, "lifted": True}
    assert expert["results"][0]["success"] is True
    rand = ev.evaluate(ev.EvalConfig(task="lift", episodes=1, max_steps=30), RandomPolicy(1), progress=False)
    assert rand["results"][0]["progress"] == {"grasped": False, "lifted": False}
    # the summary is the fraction of episodes per stage: one expert + one random episode = 0.5
    assert ev.progress_summary(expert["results"] + rand["results"]) == {"grasped": 0.5, "lifted": 0.5}


def test_progress_is_the_maximum_over_the_episode_not_the_last_state():
    """The expert lifts the cube and holds it; cut the episode while it is still carrying: lifted
    and grasped are recorded; a cube put down again would still count (max over steps)."""
    full = ev.evaluate(ev.EvalConfig(task="stack_d1", episodes=1, max_steps=250), ev.ExpertPolicy("stack_d1"), progress=False)
    steps = full["results"][0]["steps"]
    # at the end of a successful stack the cube is released: grasped is False *now*, yet recorded True
    from equiform.sim.env import SimEnv
    from equiform.sim.tasks import progress

    env = SimEnv("stack_d1", point_cloud=False)
    try:
        policy = ev.ExpertPolicy("stack_d1")
        obs = env.reset(ev.EVAL_SEED_BASE)
        for _ in range(steps):
            obs = env.step(policy.act({k: v[None] for k, v in obs.items()})[0])
        now = progress(env)
    finally:
        env.close()
    assert now["stacked"] is True and now["grasped"] is False
    assert full["results"][0]["progress"]["grasped"] is True


def test_eval_cli_json_has_per_episode_progress(tmp_path):
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "eval", "--checkpoint", "expert", "--task", "lift",
                        "--episodes", "1", "--max-steps", "150", "--out", str(tmp_path / "r.json")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["results"][0]["progress"] == {"grasped": True, "lifted": True}
    assert result["progress"] == {"grasped": 1.0, "lifted": 1.0}
    assert result["config"]["cloud_backend"] == "raycast"  # the backend the evaluation used is on record
    assert "reached: grasped 100%, lifted 100%" in r.stdout
