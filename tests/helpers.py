"""Shared test helpers: synthetic episode stores (also used by benchmarks), the ``equiform``
command in a subprocess, and the repository's paths. Fixtures built from them are in conftest.py."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import zarr

from datamodules.store_writer import EpisodeStoreWriter
from equiform.geometry.rotations import (
    axis_angle_from_matrix,
    encode_matrix,
    matrix_from_axis_angle,
    quat_xyzw_from_matrix,
    yaw_rotation,
)
from equiform.model.schema import ROTATION_ENCODINGS_ATTR

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO / "zoo" / "stack_d1.yaml"  # the main config (the README's main command)


def run_equiform(*args: str, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """``equiform ARGS`` as a user runs it (a subprocess, one thread, warnings off)."""
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "equiform.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


CUBE_HALF = 0.02  # a 4 cm cube
CUBE_Z = 0.82  # its centre: resting on a (not sampled) table top at z = 0.8
APPROACH_RATE = 0.15  # fraction of the remaining pose error the controller closes per step
CLOSE_DISTANCE = 0.01  # the gripper closes once the end-effector is within 1 cm of the grasp
FINGER_OPEN = 0.04


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _yaw(angle: float) -> np.ndarray:
    return yaw_rotation(torch.tensor(angle, dtype=torch.float64)).numpy()


def _log(R: np.ndarray) -> np.ndarray:
    return axis_angle_from_matrix(torch.from_numpy(R)).numpy()


def _exp(v: np.ndarray) -> np.ndarray:
    return matrix_from_axis_angle(torch.from_numpy(v)).numpy()


def cube_points(rng: np.random.Generator, n_frames: int, n_points: int, center: np.ndarray, yaw: float) -> np.ndarray:
    """Points uniform on the surface of the cube, resampled each frame, with rgb: ``(T, Np, 6)``."""
    face = rng.integers(0, 6, size=(n_frames, n_points))
    local = rng.uniform(-CUBE_HALF, CUBE_HALF, size=(n_frames, n_points, 3))
    axis = face // 2
    sign = np.where(face % 2 == 0, 1.0, -1.0)
    np.put_along_axis(local, axis[..., None], (sign * CUBE_HALF)[..., None], axis=-1)
    xyz = local @ _yaw(yaw).T + center
    rgb = np.clip(np.array([0.8, 0.1, 0.1]) + rng.normal(0.0, 0.02, size=(n_frames, n_points, 3)), 0.0, 1.0)
    return np.concatenate([xyz, rgb], axis=-1)


def synthetic_episode(
    rng: np.random.Generator,
    length: int,
    n_points: int,
    action_encoding: Literal["rot6d_rows", "rot6d_columns", "axis_angle"] = "rot6d_rows",
) -> dict[str, np.ndarray]:
    """One episode of an end-effector approaching a cube and closing its gripper.

    The controller is Markov in what the policy observes: each step moves the end-effector a fixed
    fraction of the way to the grasp pose (the cube centre, at an orientation set by the cube's
    yaw), and the action is that next target pose. So the action is a function of the observation
    (cube points + current end-effector state), i.e. learnable. Orientations stay below ~1.6 rad
    so float32 axis-angle actions round-trip to rot6d to ~1e-7.
    """
    center = np.array([*rng.uniform(-0.2, 0.2, size=2), CUBE_Z])
    # The cube's 90-degree symmetry makes its yaw observable only modulo pi/2: keep it in one period.
    yaw = float(rng.uniform(-math.pi / 4, math.pi / 4))
    tilt = 0.4
    goal_rot = _yaw(yaw) @ _rot_y(tilt)
    pos = np.array([*rng.uniform(-0.2, 0.2, size=2), rng.uniform(0.95, 1.05)])
    rot = _yaw(yaw + rng.uniform(-0.6, 0.6)) @ _rot_y(tilt + rng.uniform(-0.3, 0.3))
    finger = FINGER_OPEN
    cloud = cube_points(rng, length, n_points, center, yaw)

    eef_pos, eef_rot, qpos, act_pos, act_rot, act_grip = [], [], [], [], [], []
    for _ in range(length):
        eef_pos.append(pos)
        eef_rot.append(rot)
        qpos.append([finger, -finger])
        close = np.linalg.norm(center - pos) < CLOSE_DISTANCE
        target_pos = pos + APPROACH_RATE * (center - pos)
        target_rot = rot @ _exp(APPROACH_RATE * _log(rot.T @ goal_rot))
        act_pos.append(target_pos)
        act_rot.append(target_rot)
        act_grip.append(1.0 if close else -1.0)  # robosuite convention: +1 closes
        # The robot tracks its target exactly; the fingers follow the command with a lag.
        pos, rot = target_pos, target_rot
        finger = finger + 0.5 * ((0.0 if close else FINGER_OPEN) - finger)

    rot_t = torch.from_numpy(np.stack(act_rot))
    rot_enc = encode_matrix(rot_t, action_encoding)
    action = np.concatenate([np.stack(act_pos), rot_enc.numpy(), np.array(act_grip)[:, None]], axis=-1)
    quat = quat_xyzw_from_matrix(torch.from_numpy(np.stack(eef_rot))).numpy()
    return {
        "point_cloud": cloud.astype(np.float32),
        "robot0_eef_pos": np.stack(eef_pos).astype(np.float32),
        "robot0_eef_quat": quat.astype(np.float32),
        "robot0_gripper_qpos": np.array(qpos, dtype=np.float32),
        "action": action.astype(np.float32),
    }


def write_synthetic_store(
    path: str | Path,
    n_episodes: int = 6,
    episode_length: int = 40,
    n_points: int = 256,
    zarr_format: int = 2,
    seed: int = 0,
    action_encoding: Literal["rot6d_rows", "rot6d_columns", "axis_angle"] = "rot6d_rows",
    chunk_steps: int = 100,
    record_encodings: bool = True,
) -> Path:
    """Write a learnable mimicgen-schema store (see :func:`synthetic_episode`); deterministic in ``seed``.

    Keys: ``point_cloud (T, Np, 6)`` xyz+rgb, ``robot0_eef_pos (T, 3)``, ``robot0_eef_quat (T, 4)``
    (xyzw), ``robot0_gripper_qpos (T, 2)``, ``action (T, 10)`` (pos, rot6d rows or columns, gripper)
    or ``(T, 7)`` (pos, axis-angle, gripper) for ``action_encoding="axis_angle"``; float32.
    With ``record_encodings`` the store's ``rotation_encodings`` attribute records the encodings
    (as our writers do); without, a reader relies on the declared schema.
    The same seed gives the same episodes in every format and action encoding.
    """
    if action_encoding not in ("rot6d_rows", "rot6d_columns", "axis_angle"):
        raise ValueError(f"action_encoding must be rot6d_rows, rot6d_columns or axis_angle, got {action_encoding!r}")
    path = Path(path)
    writer = EpisodeStoreWriter(path, zarr_format=zarr_format, chunk_steps=chunk_steps, overwrite=True)
    for episode in range(n_episodes):
        rng = np.random.default_rng([seed, episode])
        writer.append(synthetic_episode(rng, episode_length, n_points, action_encoding))
    if record_encodings:
        group = zarr.open_group(str(path), mode="r+")
        group.attrs[ROTATION_ENCODINGS_ATTR] = {"action": action_encoding, "robot0_eef_quat": "quat_xyzw"}
    return path
