"""Scripted waypoint experts that plan only from poses in the observation they are given.

An expert reads ``robot0_eef_pos``, ``robot0_eef_quat`` (grip site, xyzw), ``object_pos (K, 3)``
and ``object_rot (K, 3, 3)`` from the observation and returns an absolute ``(10,)``
``[pos, rot6d, gripper]`` action in the *same frame as that observation*. It only uses relative
geometry and the +z direction ("above"), so it is equivariant to yaw rotations and translations
of its input: evaluated on rigidly transformed observations, with its actions mapped back, it
must behave exactly as in the world frame (the consistency check of ``--obs-rotate-deg``).

A plan is a list of pick-and-place (or pick-and-lift) subtasks; each subtask is a sequence of
phases (above → descend → close → lift → carry → lower → open → retreat). The commanded pose
moves towards each phase target at a bounded speed so absolute OSC goals never jump.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from equiform.geometry.rotations import axis_angle_from_matrix, matrix_from_axis_angle
from equiform.sim.actions import EEF_POS_KEY, EEF_QUAT_KEY, _t, pose_action
from equiform.sim.geometry_np import matrix_from_quat_xyzw_np, yaw_matrix_np, yaw_of

OPEN, CLOSE = -1.0, 1.0


class Expert(Protocol):
    """What a scripted expert offers: ``reset()`` before an episode, ``act(obs)`` → ``(10 * arms,)`` absolute
    action in the observation's frame, ``done`` once its plan is finished."""

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...

    @property
    def done(self) -> bool: ...


@dataclass(frozen=True)
class PickPlace:
    """Pick object ``pick`` and put it on object ``place`` (``None``: lift by ``lift`` metres and hold)."""

    pick: int
    pick_half: float
    place: int | None = None
    place_half: float = 0.0
    lift: float = 0.10


EXPERT_PLANS: dict[str, list[PickPlace]] = {
    "stack_d0": [PickPlace(0, 0.02, 1, 0.025)],
    "stack_d1": [PickPlace(0, 0.02, 1, 0.025)],
    "stack_three_d1": [PickPlace(0, 0.02, 1, 0.025), PickPlace(2, 0.02, 0, 0.02)],
    "lift": [PickPlace(0, 0.02, None, lift=0.15)],
}

# phase name -> gripper command; targets are computed in WaypointExpert._target
PHASES = ("above", "descend", "close", "lift", "carry", "lower", "open", "retreat")
GRIPPER = {"above": OPEN, "descend": OPEN, "close": CLOSE, "lift": CLOSE, "carry": CLOSE, "lower": CLOSE,
           "open": OPEN, "retreat": OPEN}


def _wrap_quarter_turn(angle: float) -> float:
    """Angle modulo 90° into [-45°, 45°) (a cube looks the same every quarter turn)."""
    return float((angle + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def _rotvec(R: np.ndarray) -> np.ndarray:
    return axis_angle_from_matrix(_t(R)).numpy()


def _rot_from_vec(v: np.ndarray) -> np.ndarray:
    return matrix_from_axis_angle(_t(v)).numpy()


def step_towards(pos: np.ndarray, rot: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray, max_speed: float,
                 max_turn: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """A commanded pose moved towards a target at bounded speed: at most ``max_speed`` metres and
    ``max_turn`` radians (about one axis) per step, so absolute OSC goals never jump. Returns the
    new position, rotation and whether the target was reached."""
    step = target_pos - pos
    dist = float(np.linalg.norm(step))
    new_pos = target_pos.copy() if dist <= max_speed else pos + step * (max_speed / dist)
    rel = _rotvec(target_rot @ rot.T)
    angle = float(np.linalg.norm(rel))
    new_rot = target_rot.copy() if angle <= max_turn else _rot_from_vec(rel * (max_turn / angle)) @ rot
    return new_pos, new_rot, dist <= max_speed and angle <= max_turn


class WaypointExpert:
    """Closed-loop scripted expert for a registered task.

    Args:
        task: task name (a key of :data:`EXPERT_PLANS`).
        max_speed: commanded-position change per step (m); 0.015 m at 20 Hz = 0.3 m/s.
        max_turn: commanded-orientation change per step (rad).
    """

    above = 0.08  # approach height above a grasp / place target (m)
    clearance = 0.008  # gap left under a placed cube before release (m)
    tolerance = 0.008  # measured eef within this of the phase target ends a motion phase (m)
    gripper_steps = 8  # steps to hold a gripper command before moving on
    phase_timeout = 60  # steps after which a motion phase advances anyway

    def __init__(self, task: str, max_speed: float = 0.015, max_turn: float = 0.08) -> None:
        if task not in EXPERT_PLANS:
            raise KeyError(f"no scripted expert for task {task!r}; experts exist for: {', '.join(sorted(EXPERT_PLANS))}")
        self.task = task
        self.plan = EXPERT_PLANS[task]
        self.max_speed = max_speed
        self.max_turn = max_turn
        self.reset()

    def reset(self) -> None:
        self._subtask = 0
        self._phase = 0
        self._phase_steps = 0
        self._cmd_pos: np.ndarray | None = None
        self._cmd_rot: np.ndarray | None = None
        self._home_rot: np.ndarray | None = None
        self._grasp_rot: np.ndarray | None = None
        self._lift_pos: np.ndarray | None = None
        self._release_pos: np.ndarray | None = None
        self._gripper = OPEN

    @property
    def done(self) -> bool:
        return self._subtask >= len(self.plan)

    def _target(self, obs: dict[str, np.ndarray], eef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target grip-site position and rotation of the current phase (observation frame)."""
        st = self.plan[self._subtask]
        phase = PHASES[self._phase]
        obj = obs["object_pos"][st.pick]
        if self._grasp_rot is None:
            # turn the gripper about +z by the cube's yaw relative to it, modulo a quarter turn
            R_obj = obs["object_rot"][st.pick]
            delta = _wrap_quarter_turn(yaw_of(R_obj) - yaw_of(self._home_rot))
            self._grasp_rot = yaw_matrix_np(delta) @ self._home_rot
        up = np.array([0.0, 0.0, 1.0])
        if phase == "above":
            return obj + self.above * up, self._grasp_rot
        if phase in ("descend", "close"):
            return obj, self._grasp_rot
        if phase == "lift":
            return self._lift_pos + st.lift * up, self._grasp_rot
        if st.place is None:  # pick-and-lift: hold
            return self._lift_pos + st.lift * up, self._grasp_rot
        base = obs["object_pos"][st.place]
        # grip site placed so that the carried object's centre lands over the base's centre
        offset = eef - obj
        height = st.place_half + st.pick_half + self.clearance
        if phase == "carry":
            return base + (height + self.above) * up + offset, self._grasp_rot
        if phase in ("lower", "open"):
            return base + height * up + offset, self._grasp_rot
        return self._release_pos + self.above * up, self._grasp_rot  # retreat

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One ``(10 * arms,)`` absolute action for the last observation (dict of per-step arrays)."""
        eef = np.asarray(obs[EEF_POS_KEY], dtype=np.float64)
        eef_rot = matrix_from_quat_xyzw_np(obs[EEF_QUAT_KEY])
        if self._cmd_pos is None:
            self._cmd_pos, self._cmd_rot, self._home_rot = eef.copy(), eef_rot.copy(), eef_rot.copy()
        if self.done:  # hold the last commanded pose and gripper
            return pose_action(self._cmd_pos, self._cmd_rot, self._gripper)
        phase = PHASES[self._phase]
        if phase == "lift" and self._lift_pos is None:
            self._lift_pos = eef.copy()
        if phase == "retreat" and self._release_pos is None:
            self._release_pos = eef.copy()
        target_pos, target_rot = self._target(obs, eef)
        self._cmd_pos, self._cmd_rot, arrived = step_towards(self._cmd_pos, self._cmd_rot, target_pos, target_rot,
                                                             self.max_speed, self.max_turn)
        self._gripper = GRIPPER[phase]
        action = pose_action(self._cmd_pos, self._cmd_rot, self._gripper)
        self._advance(phase, eef, target_pos, arrived)
        return action

    def _advance(self, phase: str, eef: np.ndarray, target: np.ndarray, cmd_arrived: bool) -> None:
        self._phase_steps += 1
        if phase in ("close", "open"):
            finished = self._phase_steps >= self.gripper_steps
        else:
            near = float(np.linalg.norm(eef - target)) < self.tolerance
            finished = (cmd_arrived and near) or self._phase_steps >= self.phase_timeout
        if not finished:
            return
        self._phase_steps = 0
        self._phase += 1
        st = self.plan[self._subtask]
        last = PHASES.index("lift") if st.place is None else len(PHASES) - 1
        if self._phase > last:  # subtask complete (a pick-and-lift then holds the lifted pose)
            self._subtask += 1
            self._phase = 0
            self._grasp_rot = None
            self._lift_pos = None
            self._release_pos = None
