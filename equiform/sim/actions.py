"""Conversions between the policy's 10-D actions and robosuite's 7-D OSC_POSE commands.

- policy / dataset action (10,): ``[position (3), rot6d (6) = first two columns of R, gripper (1)]``,
  absolute, world frame, orientation of the grip site;
- absolute OSC command (7,): ``[position, axis-angle of R, gripper]`` (what the env executes);
- delta OSC command (7,) as in robomimic/MimicGen files: ``[Δp / 0.05, axis-angle(R_goal R_eefᵀ) / 0.5, gripper]``,
  the defaults of robosuite's OSC_POSE (``output_max`` 0.05 m and 0.5 rad per unit action), with
  the rotation delta applied on the left in the world (= Panda base) frame.
"""

from __future__ import annotations

import numpy as np
import torch

from equiform.geometry.rotations import (
    axis_angle_from_matrix,
    matrix_from_axis_angle,
    matrix_from_quat_xyzw,
    rot6d_from_matrix,
)
from equiform.model.processor import actions_to_poses, join_action
from equiform.model.schema import get_schema
from equiform.sim.arms import SINGLE_ARM

# The simulated tasks' schema: observation keys, encodings and the stores' rotation convention
# (rot6d rows); actions inside the simulator are in the processor's (10,) layout (columns).
SIM_SCHEMA = get_schema("mimicgen")
# The observation keys of the simulator, the experts and the stores, derived from SIM_SCHEMA.
CLOUD_KEY = SIM_SCHEMA.point_cloud.key
EEF_POS_KEY = SIM_SCHEMA.arms[0].eef_pos.key
EEF_QUAT_KEY = SIM_SCHEMA.arms[0].eef_rot.key  # quaternion xyzw (SIM_SCHEMA.arms[0].eef_rot_encoding)
EPISODE_KEYS = tuple(SIM_SCHEMA.observation_keys())  # what a recorded episode stores, besides the action
DELTA_POS_SCALE = 0.05  # metres per unit delta action (robosuite OSC_POSE output_max)
DELTA_ROT_SCALE = 0.5  # radians per unit delta action


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(x, dtype=np.float64))


def pose_action(pos: np.ndarray, rot: np.ndarray, gripper: float) -> np.ndarray:
    """``pos (3,)``, ``rot (3, 3)``, gripper → ``(10,)`` float64 policy action (the processor's layout)."""
    one = torch.from_numpy(np.asarray([gripper], dtype=np.float64))
    return join_action(_t(pos)[None], rot6d_from_matrix(_t(rot)).reshape(1, 2, 3), one[None], SIM_SCHEMA.action_layout).numpy()


def split_pose_action(action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(10,)`` → ``pos (3,)``, ``rot (3, 3)`` (Gram–Schmidt of the 6D part), gripper."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (10,):
        raise ValueError(f"expected a (10,) [pos, rot6d, gripper] action, got shape {a.shape}")
    pos, rot, grip = actions_to_poses(SIM_SCHEMA, _t(a))
    return pos[0].numpy(), rot[0].numpy(), float(grip[0, 0])


def osc_from_pose_action(action: np.ndarray) -> np.ndarray:
    """``(10,)`` policy action → ``(7,)`` absolute OSC command ``[pos, axis-angle, gripper]``
    (the single-arm case of :meth:`equiform.sim.arms.ArmLayout.osc_command`)."""

    return SINGLE_ARM.osc_command(action)


def pose_action_from_delta(delta: np.ndarray, eef_pos: np.ndarray, eef_quat_xyzw: np.ndarray) -> np.ndarray:
    """Delta OSC command ``(7,)`` at eef pose → absolute ``(10,)`` policy action.

    Inputs are clipped to [-1, 1] first, as robosuite's controller does.
    """
    d = np.clip(np.asarray(delta, dtype=np.float64), -1.0, 1.0)
    R_eef = matrix_from_quat_xyzw(_t(eef_quat_xyzw)).numpy()
    pos = np.asarray(eef_pos, dtype=np.float64) + DELTA_POS_SCALE * d[:3]
    rot = matrix_from_axis_angle(_t(DELTA_ROT_SCALE * d[3:6])).numpy() @ R_eef
    return pose_action(pos, rot, d[6])


def delta_from_pose_action(action: np.ndarray, eef_pos: np.ndarray, eef_quat_xyzw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_action_from_delta` (unclipped): ``(10,)`` → ``(7,)`` delta command."""
    pos, rot, grip = split_pose_action(action)
    R_eef = matrix_from_quat_xyzw(_t(eef_quat_xyzw)).numpy()
    dpos = (pos - np.asarray(eef_pos, dtype=np.float64)) / DELTA_POS_SCALE
    drot = axis_angle_from_matrix(_t(rot @ R_eef.T)).numpy() / DELTA_ROT_SCALE
    return np.concatenate([dpos, drot, [grip]])
