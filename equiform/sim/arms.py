"""How a simulated task's robots appear in observations and actions: :class:`ArmLayout`.

One layout per robot configuration, both read through a :class:`~equiform.model.schema.Schema` (so
the simulator writes exactly the keys, slices and rotation encodings the schema reads):

- :data:`SINGLE_ARM` (the ``mimicgen`` schema): ``robot0_eef_pos (3)``, ``robot0_eef_quat (4, xyzw)``,
  ``robot0_gripper_qpos (2)`` finger joint positions; the action's gripper is robosuite's command
  (-1 open, +1 close).
- :data:`TWO_ARM` (the ``robotwin`` layout): per arm ``<arm>_endpose (7)`` = grip-site position +
  quaternion wxyz, ``<arm>_gripper (1)`` = opening in [0, 1] (1 = open, RoboTwin's convention);
  the action's gripper is the commanded opening in [0, 1]. Arm 0 = left, arm 1 = right.

Actions are in the policy's layout: per arm ``[position (3), rot6d columns (6), gripper (1)]``,
absolute, world frame, grip-site orientation (:func:`equiform.sim.actions.pose_action`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from equiform.geometry.rotations import (
    axis_angle_from_matrix,
    encode_matrix,
    matrix_from,
)
from equiform.model.processor import actions_to_poses
from equiform.model.schema import Field, Schema, get_schema

GripperConvention = Literal["finger_qpos", "opening"]


@dataclass(frozen=True)
class ArmLayout:
    """The observation keys and gripper conventions of one robot configuration.

    Attributes:
        schema_name: the schema preset the stores are read with (``mimicgen``, ``robotwin``).
        schema: that schema (the keys, slices and encodings the simulator writes).
        gripper: ``"finger_qpos"`` (state: finger joint positions; action: robosuite's -1 open ..
            +1 close) or ``"opening"`` (state and action: opening in [0, 1], 1 = open).
        robots: ``robots[i]`` is the robosuite robot index (``env.robots[...]``) of the schema's arm ``i``.
    """

    schema_name: str
    schema: Schema
    gripper: GripperConvention
    robots: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.robots) != self.schema.num_arms:
            raise ValueError(f"ArmLayout {self.schema_name!r}: {len(self.robots)} robots for {self.schema.num_arms} schema arms")

    @property
    def num_arms(self) -> int:
        return self.schema.num_arms

    @property
    def action_dim(self) -> int:
        """Width of the policy-layout action the simulator executes (``10`` per arm)."""
        return self.schema.action_dim

    @property
    def episode_keys(self) -> tuple[str, ...]:
        """The observation keys a recorded episode stores (besides the action)."""
        return tuple(self.schema.observation_keys())

    # -- observations ----------------------------------------------------------------------------
    def gripper_state(self, qpos: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """Finger joint positions ``(2,)`` (with their joint ranges) → the gripper state of the schema.

        ``"opening"``: how far both fingers are from closed, as a fraction of their travel, in [0, 1]
        (a Panda's finger joints run 0 → 0.04 and -0.04 → 0; closed = the inner ends).
        """
        if self.gripper == "finger_qpos":
            return np.array(qpos, dtype=np.float64)
        if qpos.shape != (2,):
            raise ValueError(f"gripper opening needs the 2 finger joints of a parallel gripper, got qpos shape {qpos.shape}")
        travel = (high - low).sum()
        opened = (qpos[0] - low[0]) + (high[1] - qpos[1])  # finger 1 opens upwards, finger 2 downwards
        return np.array([np.clip(opened / travel, 0.0, 1.0)])

    def observation(self, poses: list[tuple[np.ndarray, np.ndarray]], grippers: list[np.ndarray]) -> dict[str, np.ndarray]:
        """Per arm (schema order) grip-site ``(position (3,), rotation (3, 3))`` and gripper state →
        the schema's observation keys (float64 numpy; a key shared by several fields is assembled
        from their slices)."""
        parts: dict[str, list[tuple[Field, np.ndarray]]] = {}
        for arm, (pos, rot), grip in zip(self.schema.arms, poses, grippers, strict=True):
            quat = encode_matrix(torch.from_numpy(np.asarray(rot, dtype=np.float64)), arm.eef_rot_encoding).numpy()
            for f, value in ((arm.eef_pos, np.asarray(pos, dtype=np.float64)), (arm.eef_rot, quat), (arm.gripper, grip)):
                parts.setdefault(f.key, []).append((f, value))
        out: dict[str, np.ndarray] = {}
        for key, fields in parts.items():
            if len(fields) == 1 and fields[0][0].start is None and fields[0][0].stop is None:
                out[key] = np.array(fields[0][1])
                continue
            width = max(f.stop if f.stop is not None else (f.start or 0) + v.shape[-1] for f, v in fields)
            whole = np.zeros(width)
            for f, v in fields:
                whole[f.start or 0 : (f.start or 0) + v.shape[-1]] = v
            out[key] = whole
        return out

    def arm_poses(self, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The inverse of :meth:`observation` on one step: ``positions (A, 3)``, ``rotations (A, 3, 3)``,
        ``grippers (A, G)`` (float64), read through the schema's fields."""

        def take(f: Field) -> np.ndarray:
            if f.key not in obs:
                raise KeyError(f"observation lacks key {f.key!r} of the {self.schema_name} layout (has {sorted(obs)})")
            return np.asarray(obs[f.key], dtype=np.float64)[..., f.start : f.stop]

        pos = np.stack([take(a.eef_pos) for a in self.schema.arms])
        rot = np.stack([matrix_from(torch.from_numpy(take(a.eef_rot)), a.eef_rot_encoding).numpy() for a in self.schema.arms])
        grip = np.stack([take(a.gripper) for a in self.schema.arms])
        return pos, rot, grip

    # -- actions ---------------------------------------------------------------------------------
    def gripper_command(self, gripper: float) -> float:
        """The action's gripper value → robosuite's command (-1 open .. +1 close)."""
        if self.gripper == "opening":
            return float(np.clip(1.0 - 2.0 * gripper, -1.0, 1.0))
        return float(np.clip(gripper, -1.0, 1.0))

    def osc_command(self, action: np.ndarray) -> np.ndarray:
        """Policy-layout action ``(A * 10,)`` → robosuite's absolute OSC command, ``7`` per robot in
        robot order ``[position, axis-angle, gripper command]``."""

        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"expected a ({self.action_dim},) action ({self.num_arms} x [pos 3, rot6d 6, gripper 1]), "
                             f"got shape {a.shape}")
        pos, rot, grip = actions_to_poses(self.schema, torch.from_numpy(a))  # (A, 3), (A, 3, 3), (A, 1)
        aa = axis_angle_from_matrix(rot).numpy()
        per_robot: dict[int, np.ndarray] = {}
        for i, robot in enumerate(self.robots):
            per_robot[robot] = np.concatenate([pos[i].numpy(), aa[i], [self.gripper_command(float(grip[i, 0]))]])
        return np.concatenate([per_robot[r] for r in sorted(per_robot)])


SINGLE_ARM = ArmLayout("mimicgen", get_schema("mimicgen"), "finger_qpos", (0,))
#: robosuite "parallel": robot 0 at y = -0.25, robot 1 at y = +0.25, both facing +x, so robot 1 is
#: the left arm (schema arm 0) and robot 0 the right arm (schema arm 1)
TWO_ARM = ArmLayout("robotwin", get_schema("robotwin"), "opening", (1, 0))


def layout_of(env_class: type) -> ArmLayout:
    """The layout a registered task's environment class declares (``arm_layout``); single arm by default."""
    return getattr(env_class, "arm_layout", SINGLE_ARM)
