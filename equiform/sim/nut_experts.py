"""Scripted expert for the nut tasks: grasp a nut by its handle, carry it over its peg with the hole
turned to the peg's yaw, lower it onto the peg, release.

Like :class:`~equiform.sim.experts.WaypointExpert` it plans only from the observation it is given
(``robot0_eef_pos``, ``robot0_eef_quat``, ``object_pos (K, 3)``, ``object_rot (K, 3, 3)``: the nuts,
then the pegs) with relative geometry and the +z direction, so it is equivariant to yaw rotations
and translations of its input. Everything is closed-loop: at every step the nut's measured pose
relative to the gripper says where the gripper must go to put the nut where it should be.

Geometry (robosuite's square-nut.xml, round-nut.xml, PegsArena): the handle is a box on the nut's
+x axis, centred 0.054 m (square) / 0.06 m (round) from the hole's centre; the fingers close
across it (the grip site's x axis is the fingers' closing axis), a few millimetres outboard of the
handle's centre so the fingers clear the nut's wall. The square nut's hole (45.5 mm) fits the
32 mm square peg with 6.75 mm per side when their yaws agree modulo 90°; the round nut fits the
round peg at any yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from equiform.sim.actions import EEF_POS_KEY, EEF_QUAT_KEY, pose_action
from equiform.sim.experts import CLOSE, OPEN, step_towards
from equiform.sim.geometry_np import matrix_from_quat_xyzw_np, yaw_matrix_np, yaw_of
from equiform.sim.nut_tasks import (
    NUT_HALF_HEIGHT,
    PEG_CENTRE_ABOVE_TABLE,
    PEG_HALF_HEIGHT,
)

UP = np.array([0.0, 0.0, 1.0])
# The gripper's yaw at the middle of the Panda's last joint (range ±2.90 rad), relative to its yaw at
# reset: robosuite starts that joint at π/4, and the gripper's yaw turns opposite to it (measured).
# Grasps within ±90° of it keep the joint inside ±1.6 rad, and turns while carrying are chosen to
# keep it inside ±WRIST_LIMIT.
WRIST_MID_YAW = np.pi / 4
WRIST_LIMIT = np.deg2rad(150.0)
GRASP_WRIST_MAX = np.deg2rad(130.0)
# The arm's base lies this far behind the grip site at reset, along the gripper's y axis (the robot's
# forward direction): 0.46 m for robosuite's Panda at the table (measured). The expert estimates
# its reach from it: a top-down grasp reaches about 0.80 m from the base at table height.
BASE_BEHIND_HOME = 0.46
REACH_EASY = 0.72  # beyond this distance from the base the gripper leans out to grasp (m) ...
REACH_SPAN = 0.12  # ... reaching the full lean this much further
MAX_LEAN = np.deg2rad(30.0)  # lean about the fingers' axis: the fingertips reach out, the wrist stays nearer
MAX_CARRY_TURN = np.deg2rad(225.0)
MAX_TURN_AHEAD = np.deg2rad(60.0)
REACH_MAX = 0.75  # placing with the gripper beyond this over-extends the arm (m) ...
REACH_COST = 8.0  # rad of extra wrist turn worth one metre less reach beyond REACH_EASY when placing
BEYOND_REACH_COST = 100.0  # ... and beyond REACH_MAX


@dataclass(frozen=True)
class NutPlace:
    """Put nut ``nut`` (an index into ``object_pos``) on peg ``peg``.

    Attributes:
        handle: distance of the grasp point from the nut's centre along its +x axis (m).
        symmetry: the yaw period of the nut on its peg (π/2 for the square one), ``None``: any yaw.
    """

    nut: int
    peg: int
    handle: float
    symmetry: float | None


NUT_PLANS: dict[str, list[NutPlace]] = {
    "nut_assembly_d0": [NutPlace(0, 2, 0.066, np.pi / 2), NutPlace(1, 3, 0.072, None)],
    "square_d2": [NutPlace(0, 1, 0.066, np.pi / 2)],
}

PHASES = ("above", "descend", "close", "lift", "carry", "align", "lower", "open", "retreat")
GRIPPER = {"above": OPEN, "descend": OPEN, "close": CLOSE, "lift": CLOSE, "carry": CLOSE, "align": CLOSE,
           "lower": CLOSE, "open": OPEN, "retreat": OPEN}


def _wrap_half_turn(angle: float) -> float:
    """Angle modulo 180° into [-90°, 90°) (a two-finger grasp is the same after a half turn)."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def _wrap(angle: float) -> float:
    """Angle into [-180°, 180°)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _about_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class NutExpert:
    """Closed-loop scripted expert for ``nut_assembly_d0`` and ``square_d2``.

    Per nut: above the handle → descend → close → lift (the nut's bottom above the peg's top) →
    carry over the peg, turning the nut onto the peg's yaw → align (hole on the peg's axis within
    2 mm and 2°) → lower until the nut is well down the peg → open (the nut drops to the table) →
    retreat. Far grasps lean the gripper out about its fingers' axis (the reach of a top-down grasp
    ends about 0.80 m from the arm's base; MimicGen's Square D2 places nuts up to 0.85 m away); on a
    far peg, of the nut's equivalent yaws the one that keeps the gripper nearer the base is taken.

    Args:
        task: a key of :data:`NUT_PLANS`.
        max_speed: commanded-position change per step (m) while moving freely.
        fine_speed: the same while aligning and lowering onto the peg.
        max_turn: commanded-orientation change per step (rad).
    """

    above = 0.08  # approach height above the grasp point (m)
    grasp_height = 0.004  # grip site above the handle's centre: the fingertips (9 mm below the site) clear the table
    carry_clearance = 0.03  # the nut's bottom this far above the peg's top while carried (m)
    align_clearance = 0.01  # ... and while it is aligned over the peg
    release_above_peg = 0.025  # release with the grip site this far below the peg's top (the hand 6 mm above it)
    retreat = 0.10  # rise after release (m)
    tolerance = 0.006  # eef within this of a motion phase's target ends it (m)
    align_xy = 0.002  # nut axis within this of the peg axis ends the alignment (m)
    align_yaw = np.deg2rad(2.0)  # ... and the nut's yaw within this of the peg's
    gripper_steps = 10  # steps to hold a gripper command before moving on
    phase_timeout = 80  # steps after which a phase advances anyway

    def __init__(self, task: str, max_speed: float = 0.015, fine_speed: float = 0.006, max_turn: float = 0.08) -> None:
        if task not in NUT_PLANS:
            raise KeyError(f"no nut expert for task {task!r}; it exists for: {', '.join(sorted(NUT_PLANS))}")
        self.task = task
        self.plan = NUT_PLANS[task]
        self.max_speed = max_speed
        self.fine_speed = fine_speed
        self.max_turn = max_turn
        self.reset()

    def reset(self) -> None:
        self._subtask = 0
        self._phase = 0
        self._phase_steps = 0
        self._cmd_pos: np.ndarray | None = None
        self._cmd_rot: np.ndarray | None = None
        self._home_rot: np.ndarray | None = None
        self._base_xy: np.ndarray | None = None
        self._start_subtask()
        self._gripper = OPEN

    def _start_subtask(self) -> None:
        self._grasp_rot: np.ndarray | None = None  # gripper orientation of this nut's grasp
        self._lean = 0.0
        self._anchor: np.ndarray | None = None  # eef position where lift / retreat began
        self._lift_dz = 0.0
        self._nut_goal_yaw: float | None = None  # the nut's yaw on the peg (chosen with the grasp)
        self._turn_direction = 0.0  # +1 / -1: the way a large planned turn goes

    @property
    def done(self) -> bool:
        return self._subtask >= len(self.plan)

    # -- geometry ---------------------------------------------------------------------------------
    def _reach(self, xy: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(xy)[:2] - self._base_xy))

    def _choose_grasp(self, st: NutPlace, obs: dict[str, np.ndarray]) -> None:
        """Plan the grasp and the nut's yaw on the peg together.

        The fingers (grip-site x) close across the handle (nut y), in one of two ways a half turn
        apart; the nut goes onto the peg at one of the yaws the peg accepts (the round nut: any, tried
        in steps of 45°). Of these pairs: the wrist (the gripper's yaw from its mid-range) within
        ±WRIST_LIMIT at the grasp and after the turn, the gripper within reach at the peg, and the
        smallest turns. A far handle is grasped leaning out about the fingers' axis."""
        nut, R_nut = obs["object_pos"][st.nut], obs["object_rot"][st.nut]
        peg = obs["object_pos"][st.peg]
        nut_yaw = yaw_of(R_nut)
        mid = yaw_matrix_np(WRIST_MID_YAW) @ self._home_rot
        first = _wrap_half_turn(nut_yaw + np.pi / 2 - yaw_of(mid))
        grasps = [first, first - np.copysign(np.pi, first)]
        if st.symmetry is None:
            period, nearest = np.pi / 4, 0.0
        else:
            period = st.symmetry
            delta = yaw_of(obs["object_rot"][st.peg]) - nut_yaw
            nearest = float((delta + period / 2) % period - period / 2)
        turns = [nearest + k * period for k in range(-8, 9) if abs(nearest + k * period) <= MAX_CARRY_TURN]
        handle = R_nut[:, 0] * st.handle  # the grip site relative to the nut's centre, once grasped

        def cost(pair: tuple[float, float]) -> float:
            wrist, turn = pair
            reach = self._reach(peg[:2] + (yaw_matrix_np(turn) @ handle)[:2])
            # the wrist's range, and grasps reached from the reset pose (45° below mid) by less than a half turn
            over = max(0.0, abs(wrist + turn) - WRIST_LIMIT) + max(0.0, -wrist - WRIST_LIMIT) + max(0.0, wrist - GRASP_WRIST_MAX)
            return (abs(wrist) * 0.1 + abs(turn) + REACH_COST * max(0.0, reach - REACH_EASY)
                    + BEYOND_REACH_COST * (max(0.0, reach - REACH_MAX) + over))

        wrist, turn = min(((w, t) for w in grasps for t in turns), key=cost)
        self._nut_goal_yaw = nut_yaw + turn
        self._turn_direction = float(np.sign(turn)) if abs(turn) > np.pi / 2 else 0.0
        rot = yaw_matrix_np(wrist) @ mid
        grasp = nut + handle
        radial = np.append(grasp[:2] - self._base_xy, 0.0)
        radial /= np.linalg.norm(radial)
        along = abs(float(R_nut[:, 0] @ radial))  # leaning about the fingers' axis helps when the handle points outwards
        self._lean = MAX_LEAN * float(np.clip((self._reach(grasp) - REACH_EASY) / REACH_SPAN, 0.0, 1.0)) * along
        leaned = [rot @ _about_x(sign * self._lean) for sign in (1.0, -1.0)]
        # the sign that tips the fingertips (the site's z axis, pointing down) outwards
        self._grasp_rot = max(leaned, key=lambda R: float(R[:, 2] @ radial))

    def _turn_left(self, st: NutPlace, obs: dict[str, np.ndarray]) -> float:
        """How far the gripper must still turn about +z to bring the nut onto its goal yaw (rad)."""
        if self._nut_goal_yaw is None:
            return 0.0
        left = _wrap(self._nut_goal_yaw - yaw_of(obs["object_rot"][st.nut]))
        # a planned turn of more than a half turn's worth keeps its direction once wrapped past ±180°
        if self._turn_direction * left < -np.pi / 2:
            left += self._turn_direction * 2 * np.pi
        return left

    def _place(self, st: NutPlace, obs: dict[str, np.ndarray], eef: np.ndarray, eef_rot: np.ndarray,
               nut_z: float) -> tuple[np.ndarray, np.ndarray]:
        """Gripper pose that puts the nut's centre on the peg's axis at height ``nut_z`` with its goal
        yaw: the nut turns with the gripper about the grip site, so its offset turns too."""
        nut = obs["object_pos"][st.nut]
        peg = obs["object_pos"][st.peg]
        # a large turn is commanded a part at a time: the shortest way to a target a half turn away is ambiguous
        turn = float(np.clip(self._turn_left(st, obs), -MAX_TURN_AHEAD, MAX_TURN_AHEAD))
        goal = np.array([peg[0], peg[1], nut_z])
        pos = goal - yaw_matrix_np(turn) @ (nut - eef)
        rot = yaw_matrix_np(yaw_of(eef_rot) + turn - yaw_of(self._grasp_rot)) @ self._grasp_rot
        return pos, rot

    def _target(self, obs: dict[str, np.ndarray], eef: np.ndarray, eef_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        st = self.plan[self._subtask]
        phase = PHASES[self._phase]
        nut, R_nut = obs["object_pos"][st.nut], obs["object_rot"][st.nut]
        peg = obs["object_pos"][st.peg]
        if self._grasp_rot is None:
            self._choose_grasp(st, obs)
        peg_top = peg[2] + PEG_HALF_HEIGHT
        if phase in ("above", "descend", "close"):
            # a leaned finger's lower corner (1 cm along the handle from its centre) dips by 1 cm x sin(lean)
            height = self.grasp_height + 0.0105 * np.sin(self._lean)
            handle = nut + R_nut[:, 0] * st.handle + height * UP
            return handle + (self.above * UP if phase == "above" else 0.0), self._grasp_rot
        if phase == "lift":
            return self._anchor + self._lift_dz * UP, self._grasp_rot
        if phase == "carry":
            return self._place(st, obs, eef, eef_rot, peg_top + NUT_HALF_HEIGHT + self.carry_clearance)
        if phase == "align":
            return self._place(st, obs, eef, eef_rot, peg_top + NUT_HALF_HEIGHT + self.align_clearance)
        if phase in ("lower", "open"):
            # the hand's lower edge is 3.1 cm above the grip site (3.2 cm half-thick: leaning dips one side)
            grip_z = peg_top - self.release_above_peg + 0.032 * np.sin(self._lean)
            rest = peg[2] - PEG_CENTRE_ABOVE_TABLE + NUT_HALF_HEIGHT  # the nut's centre resting on the table
            return self._place(st, obs, eef, eef_rot, max(rest, nut[2] + grip_z - eef[2]))
        return self._anchor + self.retreat * UP, self._grasp_rot  # retreat

    # -- control ----------------------------------------------------------------------------------
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One ``(10,)`` absolute action for the last observation (dict of per-step arrays)."""
        eef = np.asarray(obs[EEF_POS_KEY], dtype=np.float64)
        eef_rot = matrix_from_quat_xyzw_np(obs[EEF_QUAT_KEY])
        if self._cmd_pos is None:
            self._cmd_pos, self._cmd_rot, self._home_rot = eef.copy(), eef_rot.copy(), eef_rot.copy()
            forward = eef_rot[:2, 1] / np.linalg.norm(eef_rot[:2, 1])
            self._base_xy = eef[:2] - BASE_BEHIND_HOME * forward
        if self.done:
            return pose_action(self._cmd_pos, self._cmd_rot, self._gripper)
        st = self.plan[self._subtask]
        phase = PHASES[self._phase]
        if phase in ("lift", "retreat") and self._anchor is None:
            self._anchor = eef.copy()
            carry_z = obs["object_pos"][st.peg][2] + PEG_HALF_HEIGHT + NUT_HALF_HEIGHT + self.carry_clearance
            self._lift_dz = carry_z - obs["object_pos"][st.nut][2]
        target_pos, target_rot = self._target(obs, eef, eef_rot)
        speed = self.fine_speed if phase in ("align", "lower") else self.max_speed
        self._cmd_pos, self._cmd_rot, arrived = step_towards(self._cmd_pos, self._cmd_rot, target_pos, target_rot,
                                                             speed, self.max_turn)
        self._gripper = GRIPPER[phase]
        action = pose_action(self._cmd_pos, self._cmd_rot, self._gripper)
        self._advance(phase, obs, eef, target_pos, arrived)
        return action

    def _advance(self, phase: str, obs: dict[str, np.ndarray], eef: np.ndarray, target: np.ndarray, arrived: bool) -> None:
        self._phase_steps += 1
        st = self.plan[self._subtask]
        if phase in ("close", "open"):
            finished = self._phase_steps >= self.gripper_steps
        elif phase == "align":
            off = float(np.linalg.norm(obs["object_pos"][st.nut][:2] - obs["object_pos"][st.peg][:2]))
            finished = off < self.align_xy and abs(self._turn_left(st, obs)) < self.align_yaw
        else:
            finished = arrived and float(np.linalg.norm(eef - target)) < self.tolerance
        if not (finished or self._phase_steps >= self.phase_timeout):
            return
        self._phase_steps = 0
        self._phase += 1
        if phase in ("lift", "retreat"):
            self._anchor = None
        if self._phase == len(PHASES):  # this nut is done
            self._subtask += 1
            self._phase = 0
            self._start_subtask()
