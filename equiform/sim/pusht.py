"""3D Push-T: the 2-D Push-T task of ``gym-pusht``, observed as a 9-point cloud on the plane z = 0.

The paper (Sec. V) lifts the task's keypoints into R^3 with z = 0. ``gym_pusht`` exposes eight
keypoints of the T block (``PushTEnv.get_keypoints``: the corners of its two rectangles) and the
pusher position; the cloud is those eight corners and the pusher, so it holds the whole scene.

Units and frame: ``gym_pusht`` works in workspace units (its 512 x 512 arena, the T's bar 120 x 30).
Here one unit is one millimetre (:data:`METRES_PER_UNIT`), so every stored or observed position is
in metres in gym_pusht's own axes: world ``x = 0.001 * gym x``, ``y = 0.001 * gym y``, ``z = 0``.
The cloud, the pusher state and the action share that frame; a yaw about +z turns +x towards +y.

Store layout (the ``pusht`` schema preset), one row per control step (10 Hz), float32::

    point_cloud   (T, 9, 3)   rows 0-7: gym_pusht's T keypoints, row 8: the pusher; z = 0; metres
    agent_pos     (T, 2)      the pusher (x, y), metres
    action        (T, 2)      absolute pusher target (x, y), metres (gym_pusht's PD target)
    block_pose    (T, 3)      the block's body origin (x, y) in metres and its angle (rad), for reference
    episode_seed  (T,) int64  the reset seed

Success is gym_pusht's own: the block covers more than 95 % of the goal region (``coverage``,
``PushTEnv.success_threshold``), checked after every step. The goal pose is fixed in the world
(gym_pusht's ``goal_pose``) and is not part of the ``pusht`` observation, as in Diffusion Policy's
keypoint task: a policy that is equivariant to planar motions of the observation cannot see where
the goal is (see the README's Push-T section). The ``pusht_goal`` task is the same simulator with
the goal in the cloud: rows 9-16 are the T's eight keypoints at the goal pose, lifted to
z = :data:`GOAL_Z` so that the two T shapes stay distinguishable (a yaw about +z and a shift in the
plane keep z, so the task stays planar-equivariant)::

    point_cloud   (T, 17, 3)  rows 0-8 as above (z = 0), rows 9-16: the goal T's keypoints, z = GOAL_Z
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from equiform.errors import MissingExtraError, UserInputError
from equiform.model.schema import Schema, get_schema

METRES_PER_UNIT = 0.001  # one gym_pusht workspace unit = 1 mm: the arena is 0.512 m wide
PUSHT_TASKS = ("pusht", "pusht_goal")  # pusht_goal: the goal T's keypoints in the cloud too
GOAL_TASKS = ("pusht_goal",)
GOAL_Z = 0.05  # metres: the height of the goal keypoints (the pusher and the block lie on z = 0)
SCHEMA: Schema = get_schema("pusht")
CLOUD_KEY = SCHEMA.point_cloud.key
AGENT_KEY = SCHEMA.arms[0].eef_pos.key
BLOCK_POSE_KEY = "block_pose"
EPISODE_KEYS = (CLOUD_KEY, AGENT_KEY, BLOCK_POSE_KEY)  # what a recorded episode stores, besides the action
MAX_STEPS = 300  # gym_pusht's registered episode limit (and Diffusion Policy's evaluation length)
#: coverage levels reported as task progress (each a bool per episode: reached at any step)
PROGRESS_LEVELS = (0.25, 0.5, 0.75, 0.9)


def is_pusht(task: str) -> bool:
    """Whether ``task`` is a Push-T task (simulated by gym_pusht, no robosuite)."""
    return task in PUSHT_TASKS


def import_gym_pusht() -> Any:
    """The ``gym_pusht.envs.pusht`` module, or a MissingExtraError naming the ``pusht`` extra."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame prints a banner on import
    try:
        from gym_pusht.envs import (
            pusht,  # deferred: optional dependency of the pusht extra
        )
    except ImportError as err:
        raise MissingExtraError("pusht", getattr(err, "name", "gym_pusht"), "the Push-T task") from err
    return pusht


@dataclass(frozen=True)
class PushTSpec:
    """What generation and evaluation read from a task spec."""

    name: str = "pusht"
    max_steps: int = MAX_STEPS
    cameras: tuple[str, ...] = ()  # the cloud is keypoints, not camera depth


def to_units(xy_m: np.ndarray) -> np.ndarray:
    """Metres → gym_pusht workspace units."""
    return np.asarray(xy_m, dtype=np.float64) / METRES_PER_UNIT


def to_metres(xy_units: np.ndarray) -> np.ndarray:
    """gym_pusht workspace units → metres."""
    return np.asarray(xy_units, dtype=np.float64) * METRES_PER_UNIT


def lift(xy: np.ndarray) -> np.ndarray:
    """``(..., 2)`` → ``(..., 3)`` with z = 0."""
    return np.concatenate([xy, np.zeros((*xy.shape[:-1], 1), dtype=xy.dtype)], axis=-1)


def keypoint_cloud(keypoints_units: np.ndarray, agent_units: np.ndarray) -> np.ndarray:
    """gym_pusht's ``(8, 2)`` T keypoints and the pusher ``(2,)`` (workspace units) → the ``(9, 3)`` cloud (metres, z = 0)."""
    points = np.concatenate([np.asarray(keypoints_units, np.float64).reshape(8, 2), np.asarray(agent_units, np.float64)[None]])
    return lift(to_metres(points)).astype(np.float32)


def goal_keypoints(env: Any) -> np.ndarray:
    """The ``(8, 2)`` keypoints (workspace units) of gym_pusht's T at its goal pose, in the order of
    ``PushTEnv.get_keypoints`` (each shape's vertices, rotated by the pose's angle and moved to its position)."""
    body = env.get_goal_pose_body(env.goal_pose)
    return np.array([tuple(body.local_to_world(v)) for shape in env._block_shapes for v in shape.get_vertices()],
                    dtype=np.float64)


def goal_cloud(keypoints_units: np.ndarray) -> np.ndarray:
    """The goal's ``(8, 2)`` keypoints (units) → ``(8, 3)`` metres at z = :data:`GOAL_Z`."""
    points = lift(to_metres(np.asarray(keypoints_units, np.float64).reshape(8, 2)))
    points[:, 2] = GOAL_Z
    return points.astype(np.float32)


class PushTSimEnv:
    """gym_pusht's ``PushTEnv`` with the interface of :class:`equiform.sim.env.SimEnv`:
    ``reset(seed)`` / ``step(action)`` return observations in the ``pusht`` layout (metres),
    ``success()`` is gym_pusht's own criterion, ``progress()`` the coverage levels reached now.

    ``PushTEnv.reset(seed)`` draws the pusher in [50, 450)^2 and the block in [100, 400)^2 (units)
    with a yaw in [-pi, pi) from its seeded generator, so a seed fixes the initial state.
    """

    spec = PushTSpec()
    max_steps = MAX_STEPS

    def __init__(self, task: str = "pusht", render: bool = False) -> None:
        if not is_pusht(task):
            raise UserInputError(f"PushTSimEnv: unknown Push-T task {task!r}; known: {', '.join(PUSHT_TASKS)}")
        pusht = import_gym_pusht()
        # the keypoint observation; rendering (pygame, off-screen) only for videos
        self.env = pusht.PushTEnv(obs_type="environment_state_agent_pos", render_mode="rgb_array")
        self.spec = PushTSpec(task)
        self.goal_in_cloud = task in GOAL_TASKS
        self._goal: np.ndarray | None = None  # the goal rows of the cloud, computed at reset (the goal pose is fixed)
        self._info: dict[str, Any] = {}

    @property
    def schema(self) -> Schema:
        return SCHEMA

    def observation(self) -> dict[str, np.ndarray]:
        """The current state in the ``pusht`` layout (module docstring)."""
        env = self.env
        keypoints = env.get_keypoints(env._block_shapes)  # (8, 2): what its keypoint observation flattens
        agent = np.asarray(env.agent.position, dtype=np.float64)
        block = np.array([*to_metres(np.asarray(env.block.position)), env.block.angle])
        cloud = keypoint_cloud(keypoints, agent)
        if self.goal_in_cloud:
            if self._goal is None:
                self._goal = goal_cloud(goal_keypoints(env))
            cloud = np.concatenate([cloud, self._goal])
        return {CLOUD_KEY: cloud, AGENT_KEY: to_metres(agent).astype(np.float32),
                BLOCK_POSE_KEY: block.astype(np.float32)}

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self.env.reset(seed=int(seed))
        self._goal = None
        self._info = {"coverage": float(self.env._get_coverage()), "is_success": False}
        return self.observation()

    def step(self, action: np.ndarray, with_cloud: bool = True) -> dict[str, np.ndarray]:
        """``action (2,)``: the absolute pusher target (x, y) in metres (a longer policy action: its first two entries).
        The keypoint cloud costs nothing, so it is always included (``with_cloud`` is :class:`SimEnv`'s)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size < 2 or not np.all(np.isfinite(a[:2])):
            raise UserInputError(f"pusht: an action is a finite pusher target (x, y) in metres, got {a!r}")
        _, _, _, _, info = self.env.step(to_units(a[:2]))
        self._info = info
        return self.observation()

    def coverage(self) -> float:
        """Fraction of the goal region the block covers (gym_pusht's ``coverage``) after the last step."""
        return float(self._info.get("coverage", 0.0))

    def success(self) -> bool:
        """gym_pusht's success: coverage above its ``success_threshold`` (0.95) at the last step."""
        return bool(self._info.get("is_success", False))

    def progress(self) -> dict[str, bool]:
        """``coverage_25`` ... ``coverage_90``: the coverage levels reached now (evaluation keeps the maximum)."""
        c = self.coverage()
        return {f"coverage_{round(100 * level)}": c >= level for level in PROGRESS_LEVELS}

    def render_rgb(self) -> np.ndarray:
        """An RGB frame of the scene (gym_pusht's 680 x 680 visualization)."""
        return np.ascontiguousarray(self.env.render())

    def close(self) -> None:
        self.env.close()


def make_env(task: str) -> PushTSimEnv:
    return PushTSimEnv(task)


def store_attributes(task: str, seed: int) -> dict[str, Any]:
    """Root attributes of a generated Push-T store."""
    return {"task": task, "schema": "pusht", "seed": seed, "metres_per_unit": METRES_PER_UNIT,
            "cloud": "gym_pusht T keypoints 0-7 + pusher, z = 0"
            + (f"; rows 9-16 the goal T's keypoints, z = {GOAL_Z}" if task in GOAL_TASKS else "")}
