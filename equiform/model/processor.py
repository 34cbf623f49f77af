"""The observation/action path, in one place: raw arrays → roles → model inputs → world actions.
(Over 600 lines on purpose: being the one place is the point, see below.)

Everything between a store (or a robot) and the networks goes through this module, so training,
deployment, evaluation perturbations and the tests read observations and write actions the same
way:

1. :func:`raw_to_roles` / :func:`action_from_raw`: raw arrays under the schema's keys (numpy or
   torch, any leading dims) → validated role tensors. Orientations are always converted in
   float64, then cast, so the training path (float32) and ``predict_action`` (any dtype) agree
   bit for bit on the same input.
2. :class:`Processor`: roles + a canonical frame ``(R, c)`` → canonical, normalized model inputs;
   world actions ↔ normalized canonical model actions.
3. :func:`action_to_raw`, :func:`actions_to_poses`: policy actions → the store's own action
   layout and rotation convention, or explicit ``(position, rotation matrix, gripper)`` per arm.
4. :func:`transform_observation` / :func:`transform_action`: a rigid motion ``x ↦ R x + t``
   applied to raw observations and actions (evaluation perturbations, equivariance tests).

Roles (torch, leading dims ``...``): ``point_cloud (..., N, 3)`` metres, ``eef_pos (..., A, 3)``,
``eef_rot (..., A, 3, 3)`` (absent when the schema has no orientation), ``gripper (..., A, G)``
(``G`` may be 0). The policy's action layout is :class:`~equiform.model.schema.PoseLayout`
(``Schema.action_layout``): per arm ``[position (3), rot6d (6) = first two COLUMNS of R, gripper
(Ga)]``, absolute, world frame, or on a planar task ``[x, y]`` (+ whatever rotation and gripper
it has); stores may hold another rotation convention (``Schema.action_rot_encoding``), converted at
the boundary. Planar positions are lifted to ``z = 0`` in the roles and by :func:`split_action`,
so every frame map works on 3-vectors; :func:`join_action` drops ``z`` again.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from equiform.errors import DatasetError, UserInputError
from equiform.geometry.rotations import (
    axis_angle_from_matrix,
    encode_matrix,
    matrix_from,
    rot6d_from_matrix,
    rotation_dim,
)
from equiform.geometry.transforms import invert_rigid
from equiform.model.canonical import (
    points_from_frame,
    points_to_frame,
    rotations_to_frame,
    vectors_from_frame,
    vectors_to_frame,
)
from equiform.model.normalizer import Normalizer, PositionMode
from equiform.model.schema import ROTATION_ENCODINGS_ATTR, Field, PoseLayout, Schema

ArrayLike = torch.Tensor | np.ndarray
# obs roles a datamodule may serve in place of decoding the raw cloud (its denoiser cache):
DENOISED_KEY = "denoised_point_cloud"  # the denoiser's output (B, To, M, 3)
AUGMENTED_KEY = "augmented_denoised_point_cloud"  # a training window's augmented-then-denoised variants (B, To, V, M, 3)


# ------------------------------------------------------------------------------------ window
class WindowError(UserInputError):
    """An invalid :class:`Window`; ``field`` names the setting to change."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Window:
    """Sequence window: ``horizon`` predicted actions, ``n_obs_steps`` observations, of which the
    last is the first executed step, ``n_action_steps`` executed actions (DP semantics).

    Validated once here; the sampler, the datamodule and the policy all take it from here.
    """

    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1:
            raise WindowError("n_obs_steps", f"must be >= 1 (observation frames per window), got {self.n_obs_steps}")
        if self.horizon < self.n_obs_steps:
            raise WindowError("horizon", f"is too short: horizon ({self.horizon}) must be >= n_obs_steps ({self.n_obs_steps})")
        if not 1 <= self.n_action_steps <= self.horizon - self.n_obs_steps + 1:
            raise WindowError(
                "n_action_steps",
                f"is out of range: n_action_steps ({self.n_action_steps}) must be in [1, horizon - n_obs_steps + 1] = "
                f"[1, {self.horizon - self.n_obs_steps + 1}]: the executed actions start at the last observation "
                "and must fit in the predicted horizon",
            )

    @property
    def first_executed(self) -> int:
        """Index in the chunk of the first executed action (the last observation step)."""
        return self.n_obs_steps - 1

    def executed(self, chunk: torch.Tensor) -> torch.Tensor:
        """``(..., H, D)`` → the executed steps ``(..., n_action_steps, D)``."""
        if chunk.ndim < 2 or chunk.shape[-2] != self.horizon:
            raise ValueError(f"window: expected a chunk (..., {self.horizon}, D), got shape {tuple(chunk.shape)}")
        start = self.first_executed
        return chunk[..., start : start + self.n_action_steps, :]


# ------------------------------------------------------------------------------------ raw → roles
def _as_tensor(x: Any, key: str, source: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        if not (np.issubdtype(x.dtype, np.number) or x.dtype == np.bool_):
            raise UserInputError(f"{source}: key {key!r} has dtype {x.dtype}; expected a numeric array")
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise UserInputError(f"{source}: key {key!r} must be a torch tensor or numpy array, got {type(x).__name__}")
    return x


def _take(raw: Mapping[str, Any], f: Field, source: str) -> torch.Tensor:
    if f.key not in raw:
        raise DatasetError(f"{source}: missing key {f.key!r} required by the schema (has {sorted(raw)})")
    x = _as_tensor(raw[f.key], f.key, source)
    return x if f.start is None and f.stop is None else x[..., f.start : f.stop]


class ObservationKeyError(UserInputError, KeyError):
    """An observation without a key the schema reads (also a ``KeyError``)."""


def validate_observation(
    schema: Schema, obs: Mapping[str, Any], n_obs_steps: int, min_points: int = 1, schema_name: str = "custom"
) -> bool:
    """Validate raw observation arrays against the schema before any computation.

    Every schema key must be a numeric numpy array or tensor of shape ``(To, *step)`` or, when
    the point cloud is batched, ``(B, To, *step)``, with the per-step shape the schema implies
    (cloud ``(N, C>=3)`` with ``N`` at least what the denoiser samples, eef position 3,
    orientation per its encoding, gripper ``G``), the same ``B`` and ``To`` for every key and
    ``To >= n_obs_steps``. Raises ``UserInputError`` (a ``ValueError``), or
    ``ObservationKeyError`` (also a ``KeyError``) for a missing key, naming key, expected and
    actual shape; returns whether the input is batched.
    """
    if not isinstance(obs, Mapping):
        raise UserInputError(f"predict_action: obs must be a mapping of key -> array, got {type(obs).__name__}")
    where = f"schema {schema_name!r}"
    for k in schema.observation_keys():
        if k not in obs:
            raise ObservationKeyError(f"predict_action: observation is missing key {k!r} ({where}; has {sorted(obs)})")
        v = obs[k]
        if not isinstance(v, (np.ndarray, torch.Tensor)):
            raise UserInputError(f"predict_action: {k!r} must be a numpy array or torch tensor, got {type(v).__name__}")
        numeric = (
            v.dtype.kind in "iuf"
            if isinstance(v, np.ndarray)
            else (v.dtype.is_floating_point or not (v.dtype.is_complex or v.dtype == torch.bool))
        )
        if not numeric:
            raise UserInputError(f"predict_action: {k!r} has dtype {v.dtype}; expected a real number type (float or int)")
    key = schema.point_cloud.key
    rank = obs[key].ndim
    if rank not in (3, 4):
        raise UserInputError(
            f"predict_action: {key!r} must be (To, N, C) or (B, To, N, C), got shape {tuple(obs[key].shape)}"
        )
    batched = rank == 4
    lead = "(B, To" if batched else "(To"
    # per-step requirements: key -> [(slice start, stop, width, role)]
    fields: dict[str, list[tuple[int | None, int | None, int, str]]] = {}
    for i, arm in enumerate(schema.arms):
        wanted = [(arm.eef_pos, schema.position_dim, f"arm {i} eef position")]
        if arm.eef_rot is not None:
            wanted.append((arm.eef_rot, rotation_dim(arm.eef_rot_encoding), f"arm {i} orientation ({arm.eef_rot_encoding})"))
        if arm.gripper is not None:
            wanted.append((arm.gripper, arm.gripper_dim, f"arm {i} gripper"))
        for f, want, role in wanted:
            fields.setdefault(f.key, []).append((f.start, f.stop, want, role))
    needed = min_points
    steps: dict[str, int] = {}
    batches: dict[str, int] = {}
    for k in schema.observation_keys():
        shape = tuple(obs[k].shape)
        step = shape[2:] if batched else shape[1:]
        if k == key:
            if step[1] < 3 or step[0] < needed:
                raise UserInputError(
                    f"predict_action: {k!r} has per-step shape {step}, expected (N, C) with C >= 3 (xyz first) "
                    f"and N >= {needed} (point cloud, {where}; the denoiser samples {needed})"
                )
        else:
            for start, stop, want, role in fields[k]:
                sliced = start is not None or stop is not None
                expected = f"({want},)" if not sliced else f"a last axis whose [{start}:{stop}] has width {want}"
                if len(shape) != rank - 1:
                    cloud = "batched (B, To, N, C)" if batched else "unbatched (To, N, C)"
                    raise UserInputError(
                        f"predict_action: {k!r} has shape {shape}, expected {lead}, {want if not sliced else 'D'}) "
                        f"since the point cloud {key!r} is {cloud} with shape {tuple(obs[key].shape)} "
                        f"({role}, {where})"
                    )
                if len(range(step[0])[slice(start, stop)]) != want:
                    raise UserInputError(
                        f"predict_action: {k!r} has per-step shape {step}, expected {expected} ({role}, {where})"
                    )
        if batched:
            batches[k] = shape[0]
        steps[k] = shape[1] if batched else shape[0]
    if batched and (len(set(batches.values())) != 1 or min(batches.values()) < 1):
        raise UserInputError(
            f"predict_action: batch sizes differ or are empty across keys: {batches}; every key needs the same B >= 1"
        )
    if len(set(steps.values())) != 1:
        raise UserInputError(
            f"predict_action: the number of observation steps differs across keys: {steps}; every key needs the "
            f"same history length To >= {n_obs_steps}"
        )
    if steps[key] < n_obs_steps:
        raise UserInputError(
            f"predict_action: the keys have {steps[key]} observation steps, the policy needs {n_obs_steps}"
        )
    return batched


def example_observation(schema: Schema, n_obs_steps: int, num_points: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A valid raw observation history of the schema's shapes (``(n_obs_steps, ...)`` float32 per
    key): a cloud of ``num_points`` points drawn in a 0.2 m cube above the origin (0.8 m up),
    grippers at zero, every arm at the origin with the identity orientation. For warming a policy up
    and for shape checks; it is no scene a task would show."""
    g = np.random.default_rng(seed)
    cloud = g.uniform(-0.1, 0.1, (n_obs_steps, num_points, 3)) + np.array([0.0, 0.0, 0.8])
    parts: dict[str, list[tuple[Field, np.ndarray]]] = {}
    for arm in schema.arms:
        parts.setdefault(arm.eef_pos.key, []).append((arm.eef_pos, np.zeros(schema.position_dim)))
        if arm.eef_rot is not None:
            identity = encode_matrix(torch.eye(3, dtype=torch.float64), arm.eef_rot_encoding).reshape(-1).numpy()
            parts.setdefault(arm.eef_rot.key, []).append((arm.eef_rot, identity))
        if arm.gripper is not None:
            parts.setdefault(arm.gripper.key, []).append((arm.gripper, np.zeros(arm.gripper_dim)))
    obs = {schema.point_cloud.key: cloud.astype(np.float32)}
    for key, fields in parts.items():
        width = max((f.start or 0) + len(value) if f.stop is None else f.stop for f, value in fields)
        row = np.zeros(width)
        for f, value in fields:
            row[slice(f.start, f.stop)][: len(value)] = value
        obs[key] = np.repeat(row[None].astype(np.float32), n_obs_steps, axis=0)
    return obs


def raw_to_roles(
    schema: Schema, raw: Mapping[str, ArrayLike], dtype: torch.dtype = torch.float32, source: str = "observation"
) -> dict[str, torch.Tensor]:
    """Raw observation arrays (any leading dims) → role tensors in ``dtype`` (module docstring).

    The cloud keeps xyz only (extra channels such as rgb are dropped). Low-dimensional keys are
    converted in float64 (quaternion → matrix ...) and cast once at the end. Planar positions are
    lifted to ``z = 0``; a schema without orientations gives no ``eef_rot``, one without a gripper
    an empty ``gripper (..., A, 0)``.
    """
    cloud = _take(raw, schema.point_cloud, source)[..., :3].to(dtype).contiguous()
    pos, rot, grip = [], [], []
    for arm in schema.arms:
        p = _take(raw, arm.eef_pos, source).to(torch.float64)
        pos.append(lift_planar(p) if schema.planar else p)
        if arm.gripper is None:
            grip.append(p.new_zeros(*p.shape[:-1], 0))
        else:
            grip.append(_take(raw, arm.gripper, source).to(torch.float64))
        if arm.eef_rot is None:
            continue
        enc = _take(raw, arm.eef_rot, source).to(torch.float64)
        if arm.eef_rot_encoding.startswith("quat") and enc.numel():
            norm = torch.linalg.vector_norm(enc, dim=-1)
            if bool((norm < 0.5).any()):
                # a zero (padding) quaternion would silently become the identity rotation
                raise DatasetError(
                    f"{source}: key {arm.eef_rot.label()} holds a quaternion of norm {float(norm.min()):.3g}; "
                    f"expected unit quaternions ({arm.eef_rot_encoding})"
                )
        rot.append(matrix_from(enc, arm.eef_rot_encoding))
    roles = {
        "point_cloud": cloud,
        "eef_pos": torch.stack(pos, dim=-2).to(dtype),
        "gripper": torch.stack(grip, dim=-2).to(dtype),
    }
    if rot:
        roles["eef_rot"] = torch.stack(rot, dim=-3).to(dtype)
    return roles


def lift_planar(xy: torch.Tensor) -> torch.Tensor:
    """Planar positions ``(..., 2)`` → ``(..., 3)`` on the plane ``z = 0``."""
    return torch.cat([xy, xy.new_zeros(*xy.shape[:-1], 1)], dim=-1)


def action_from_raw(schema: Schema, raw_action: ArrayLike, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A stored action ``(..., D_raw)`` → the policy's layout (``schema.action_layout``, per arm
    ``[position, rot6d columns, gripper]``) in ``dtype``, converting the store's rotation convention in float64."""
    a = _as_tensor(raw_action, schema.action.key, "action").to(torch.float64)
    enc = schema.action_rot_encoding
    if a.shape[-1] != schema.raw_action_dim:
        raise DatasetError(
            f"action key {schema.action.key!r}: expected last-axis width {schema.raw_action_dim} ({enc}, "
            f"{schema.num_arms} arm(s), position width {schema.position_dim}, gripper width {schema.action_gripper_dim}), "
            f"got {a.shape[-1]}"
        )
    if enc in (None, "rot6d", "rot6d_columns"):  # already the policy's layout
        return a.to(dtype)
    p, r, g = schema.position_dim, rotation_dim(enc), schema.action_gripper_dim
    parts = []
    for arm in a.reshape(*a.shape[:-1], schema.num_arms, p + r + g).unbind(-2):
        rot = matrix_from(arm[..., p : p + r], enc)
        parts += [arm[..., :p], rot6d_from_matrix(rot), arm[..., p + r :]]
    return torch.cat(parts, dim=-1).to(dtype)


def action_to_raw(schema: Schema, action: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`action_from_raw`: policy actions → the store's layout and rotation convention."""
    enc = schema.action_rot_encoding
    if enc in (None, "rot6d", "rot6d_columns"):
        return action
    pos, rot, grip = actions_to_poses(schema, action)
    pos = pos[..., : schema.position_dim]
    out = torch.cat([pos, encode_matrix(rot.to(torch.float64), enc).to(action.dtype), grip], dim=-1)
    return out.reshape(*out.shape[:-2], -1)


def split_action(action: torch.Tensor, layout: PoseLayout) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A vector in ``layout`` ``(..., D)`` → position ``(..., A, 3)`` (planar ones lifted to ``z = 0``),
    rot6d columns ``(..., A, 2, 3)`` (``(..., A, 0, 3)`` without a rotation), gripper ``(..., A, Ga)``."""
    if action.shape[-1] != layout.width:
        raise ValueError(f"action of width {action.shape[-1]} does not fit the layout {layout.describe()} "
                         f"(width {layout.width})")
    per_arm = action.reshape(*action.shape[:-1], layout.num_arms, layout.per_arm)
    p, r = layout.position_dim, layout.rotation_width
    pos, rot6d, grip = per_arm[..., :p], per_arm[..., p : p + r], per_arm[..., p + r :]
    if p == 2:
        pos = lift_planar(pos)
    return pos, rot6d.reshape(*rot6d.shape[:-1], r // 3, 3), grip


def join_action(pos: torch.Tensor, rot6d_columns: torch.Tensor, gripper: torch.Tensor, layout: PoseLayout) -> torch.Tensor:
    """Inverse of :func:`split_action` (a planar layout keeps ``x, y`` of ``pos (..., A, 3)``)."""
    rot6d = rot6d_columns.reshape(*rot6d_columns.shape[:-2], layout.rotation_width)
    per_arm = torch.cat([pos[..., : layout.position_dim], rot6d, gripper], dim=-1)
    return per_arm.reshape(*per_arm.shape[:-2], -1)


def actions_to_poses(schema: Schema, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Policy actions ``(..., D)`` → per arm position ``(..., A, 3)``, rotation matrix
    ``(..., A, 3, 3)`` (Gram–Schmidt of the 6D part, float64 inside), gripper ``(..., A, Ga)``.

    Raises:
        UserInputError: the schema's actions have no orientation (a planar pusher): the action
            itself is the target then (:func:`split_action` gives its positions).
    """
    layout = schema.action_layout
    if not layout.rotation:
        raise UserInputError(f"actions_to_poses: the actions of this schema ({layout.describe()}) have no orientation; "
                             "the action itself is the position target (split_action gives it as (..., A, 3))")
    pos, cols, grip = split_action(action, layout)
    rot = matrix_from(cols.reshape(*cols.shape[:-2], 6).to(torch.float64), "rot6d").to(action.dtype)
    return pos, rot, grip


# ------------------------------------------------------------------------------------ rigid motions
def _moved(x: ArrayLike, fn) -> ArrayLike:
    """Apply a float64 torch function to a numpy or torch array, returning the input's type and dtype."""
    t = _as_tensor(x, "", "transform")
    out = fn(t.to(torch.float64)).to(t.dtype)
    return out.numpy() if isinstance(x, np.ndarray) else out


def move_points(x: ArrayLike, R: ArrayLike, t: ArrayLike) -> ArrayLike:
    """Points ``(..., 3)`` under the rigid motion ``x ↦ R x + t`` (float64 inside; type and dtype kept)."""
    R64, t64 = _as_tensor(R, "R", "transform").to(torch.float64), _as_tensor(t, "t", "transform").to(torch.float64)
    return _moved(x, lambda p: p @ R64.T + t64)


def move_rotations(Q: ArrayLike, R: ArrayLike) -> ArrayLike:
    """Orientations ``(..., 3, 3)`` under the rotation ``R``: ``Q ↦ R Q``."""
    R64 = _as_tensor(R, "R", "transform").to(torch.float64)
    return _moved(Q, lambda q: R64 @ q)


def _set_field(raw: dict[str, ArrayLike], f: Field, value: ArrayLike) -> None:
    if f.start is None and f.stop is None:
        raw[f.key] = value
        return
    whole = raw[f.key]
    whole = whole.copy() if isinstance(whole, np.ndarray) else whole.clone()
    whole[..., f.start : f.stop] = value
    raw[f.key] = whole


def check_planar_motion(R: ArrayLike, t: ArrayLike, tol: float = 1e-9) -> None:
    """Raise UserInputError unless ``x ↦ R x + t`` keeps the plane ``z = 0`` (a yaw about +z and an
    in-plane translation): the only motions a planar task's positions can follow."""
    R64, t64 = _as_tensor(R, "R", "transform").to(torch.float64), _as_tensor(t, "t", "transform").to(torch.float64)
    off = max(float(R64[2, :2].abs().max()), float(R64[:2, 2].abs().max()), abs(float(R64[2, 2]) - 1), abs(float(t64[2])))
    if off > tol:
        raise UserInputError(f"a planar task (positions on z = 0) moves only by a yaw about +z and an in-plane "
                             f"translation; this motion leaves the plane by {off:.3g}")


def _move_position(schema: Schema, x: ArrayLike, R: ArrayLike, t: ArrayLike) -> ArrayLike:
    """A position role ``(..., position_dim)`` moved by ``x ↦ R x + t`` (planar: on the plane z = 0)."""
    if not schema.planar:
        return move_points(x, R, t)
    R64, t64 = _as_tensor(R, "R", "transform").to(torch.float64), _as_tensor(t, "t", "transform").to(torch.float64)
    return _moved(x, lambda p: p @ R64[:2, :2].T + t64[:2])


def transform_observation(schema: Schema, obs: Mapping[str, ArrayLike], R: ArrayLike, t: ArrayLike) -> dict[str, ArrayLike]:
    """Raw observation moved by ``x ↦ R x + t``: cloud xyz and end-effector positions are moved,
    orientations rotated (re-encoded in their own encoding), grippers and other keys unchanged.

    ``obs`` values are numpy or torch with any leading dims; ``R (3, 3)``, ``t (3,)``. An
    observation without the cloud (a pose-only expert's) is moved without it. A planar schema
    accepts only motions that keep its plane (:func:`check_planar_motion`).
    """
    R64 = _as_tensor(R, "R", "transform").to(torch.float64)
    if schema.planar:
        check_planar_motion(R, t)
    out = dict(obs)
    if schema.point_cloud.key in out:
        pc = out[schema.point_cloud.key]
        xyz = move_points(pc[..., :3], R, t)
        if pc.shape[-1] > 3:
            whole = pc.copy() if isinstance(pc, np.ndarray) else pc.clone()
            whole[..., :3] = xyz
            xyz = whole
        _set_field(out, schema.point_cloud, xyz)
    for arm in schema.arms:
        _set_field(out, arm.eef_pos, _move_position(schema, _take(out, arm.eef_pos, "transform"), R, t))
        if arm.eef_rot is None:
            continue
        enc = arm.eef_rot_encoding
        _set_field(out, arm.eef_rot, _moved(_take(out, arm.eef_rot, "transform"),
                                            lambda q, enc=enc: encode_matrix(R64 @ matrix_from(q, enc), enc)))
    return out


def inverse_motion(R: ArrayLike, t: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
    """``(R, t)`` of ``x ↦ R x + t`` → ``(R^T, -R^T t)``, the motion that undoes it."""
    R64, t64 = _as_tensor(R, "R", "transform").to(torch.float64), _as_tensor(t, "t", "transform").to(torch.float64)
    Ri, ti = invert_rigid(R64, t64)
    Ri = Ri.contiguous()
    if isinstance(R, np.ndarray):
        return Ri.numpy(), ti.numpy()
    return Ri.to(R.dtype), ti.to(R.dtype)


def transform_action(schema: Schema, action: ArrayLike, R: ArrayLike, t: ArrayLike) -> ArrayLike:
    """Policy-layout world actions ``(..., D)`` (``schema.action_layout``, what :func:`action_from_raw`
    returns and the simulator executes) moved by ``x ↦ R x + t``: positions moved, both rot6d
    columns rotated, grippers unchanged (a planar layout: only plane-keeping motions)."""
    R64 = _as_tensor(R, "R", "transform").to(torch.float64)
    t64 = _as_tensor(t, "t", "transform").to(torch.float64)
    layout = schema.action_layout
    if schema.planar:
        check_planar_motion(R, t)

    def move(a: torch.Tensor) -> torch.Tensor:
        pos, cols, grip = split_action(a, layout)
        return join_action(pos @ R64.T + t64, cols @ R64.T, grip, layout)

    return _moved(action, move)


# ------------------------------------------------------------------------------------ model side
class Processor(nn.Module):
    """Roles + canonical frame ↔ the networks' normalized canonical inputs and outputs.

    Holds the :class:`~equiform.model.normalizer.Normalizer` (buffers, saved with the weights).

    Args:
        schema: the dataset schema (arms, gripper widths).
        window: the sequence window.
        position_mode: the encoder's (``"centroid"`` for equivariant encoders, ``"dataset"`` for DP3).
    """

    def __init__(self, schema: Schema, window: Window, position_mode: PositionMode) -> None:
        super().__init__()
        self.schema = schema
        self.window = window
        self.position_mode = position_mode
        self.normalizer = Normalizer(schema.num_arms, schema.state_gripper_dim, schema.action_gripper_dim)

    @property
    def state_dim(self) -> int:
        """Width of the per-step state the encoder receives (``schema.state_layout``: per arm position,
        rot6d when the arm has an orientation, gripper)."""
        return self.schema.state_layout.width

    def model_inputs(
        self, rotation: torch.Tensor, translation: torch.Tensor, points: torch.Tensor, roles: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Denoised world cloud ``(B, To, M, 3)`` and roles → canonical normalized points ``(B, To, M, 3)``
        and state ``(B, To, state_dim)`` (everything in the frame ``x ↦ R^T (x - c)``, metres, then scaled)."""
        norm, layout = self.normalizer, self.schema.state_layout
        R, c = rotation, translation
        canon_points = norm.normalize_points(points_to_frame(R, c, points))
        eef_pos = norm.normalize_eef(points_to_frame(R, c, roles["eef_pos"]))
        if layout.rotation:
            cols = rot6d_from_matrix(rotations_to_frame(R, roles["eef_rot"])).unflatten(-1, (2, 3))
        else:
            cols = eef_pos.new_zeros(*eef_pos.shape[:-1], 0, 3)
        gripper = norm.normalize_state_gripper(roles["gripper"])
        state = join_action(eef_pos, cols, gripper, layout)
        return canon_points, state

    def action_to_model(self, rotation: torch.Tensor, translation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """World actions ``(B, H, D)`` → normalized canonical actions ``(B, H, D)``."""
        layout = self.schema.action_layout
        pos, cols, grip = split_action(action, layout)
        pos = self.normalizer.normalize_action_position(points_to_frame(rotation, translation, pos))
        return join_action(pos, vectors_to_frame(rotation, cols), self.normalizer.normalize_action_gripper(grip), layout)

    def action_to_world(self, rotation: torch.Tensor, translation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`action_to_model`."""
        layout = self.schema.action_layout
        pos, cols, grip = split_action(action, layout)
        pos = points_from_frame(rotation, translation, self.normalizer.unnormalize_action_position(pos))
        return join_action(pos, vectors_from_frame(rotation, cols), self.normalizer.unnormalize_action_gripper(grip), layout)

    def action_position_error(self, pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
        """Per-arm Euclidean distance (metres) between the positions of two world action tensors."""
        layout = self.schema.action_layout
        return (split_action(pred, layout)[0] - split_action(true, layout)[0]).norm(dim=-1)


# ------------------------------------------------------------------------------------ store checks
def _angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between rotation matrices ``(..., 3, 3)``."""
    return torch.linalg.vector_norm(axis_angle_from_matrix(a.transpose(-1, -2) @ b), dim=-1)


def check_action_rotation_convention(
    schema: Schema,
    raw_state: Mapping[str, np.ndarray],
    raw_action: np.ndarray,
    episode_ends: np.ndarray,
    source: str,
    max_frames: int = 2000,
    lookahead: int = 4,
) -> dict[str, float]:
    """Setup-time sanity check of an absolute-action store's declared rotation convention.

    An absolute action's orientation is where the end-effector is commanded to go, so it is close
    to the end-effector orientation a few steps later. For (up to ``max_frames``, evenly spaced)
    frames, this compares the action's orientation decoded with the declared convention, and with
    its transpose (rows ↔ columns), with the end-effector orientation 1..``lookahead`` steps later
    (the closest). Only frames whose action orientation differs from its transpose by > 10° can
    tell the two apart (a 180° rotation, e.g. a top-down gripper, is its own transpose).

    Raises:
        DatasetError: the transposed convention fits clearly better (naming both conventions and
            how to declare the right one), or neither fits (the actions are not absolute poses).

    Returns:
        ``{"declared_deg", "transposed_deg", "frames"}``: median angles over the frames that can tell.
    """
    enc = schema.action_rot_encoding
    if enc is None or schema.arms[0].eef_rot is None:  # nothing to compare (a planar pusher)
        return {"declared_deg": 0.0, "transposed_deg": 0.0, "frames": 0}
    roles = raw_to_roles(schema, {**raw_state, schema.point_cloud.key: np.zeros((len(raw_action), 0, 3), np.float32)},
                         dtype=torch.float64, source=source)
    eef = roles["eef_rot"]  # (T, A, 3, 3)
    action = action_from_raw(schema, raw_action, dtype=torch.float64)
    _, act_rot, _ = actions_to_poses(schema, action)  # (T, A, 3, 3), declared convention
    starts = np.concatenate([[0], episode_ends[:-1]])
    rows = np.concatenate([np.arange(s, e - 1) for s, e in zip(starts, episode_ends) if e - s > 1]) if len(starts) else []
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        return {"declared_deg": 0.0, "transposed_deg": 0.0, "frames": 0}
    rows = rows[np.unique(np.linspace(0, rows.size - 1, min(max_frames, rows.size)).round().astype(np.int64))]
    episode_of = np.searchsorted(episode_ends, rows, side="right")
    last_row = episode_ends[episode_of] - 1
    declared = act_rot[rows]
    transposed = declared.transpose(-1, -2)
    err_d, err_t = [], []
    for k in range(1, lookahead + 1):
        later = eef[np.minimum(rows + k, last_row)]
        err_d.append(_angle(declared, later))
        err_t.append(_angle(transposed, later))
    err_d = torch.stack(err_d).amin(0).flatten()
    err_t = torch.stack(err_t).amin(0).flatten()
    telling = _angle(declared, transposed).flatten() > np.deg2rad(10.0)
    deg = float(np.rad2deg(1.0))
    stats = {
        "declared_deg": float(err_d[telling].median()) * deg if telling.any() else float(err_d.median()) * deg,
        "transposed_deg": float(err_t[telling].median()) * deg if telling.any() else float(err_t.median()) * deg,
        "frames": int(telling.sum()),
    }
    other = {"rot6d_rows": "rot6d_columns", "rot6d_columns": "rot6d_rows", "rot6d": "rot6d_rows"}.get(enc, f"{enc} (transposed)")
    # relative, not absolute: a top-down gripper is close to a 180-degree rotation, its own transpose,
    # so the wrong convention may be off by only ~10 degrees (measured: 12.1 vs 0.65 on stack_d1)
    if stats["frames"] >= 10 and stats["declared_deg"] > max(3.0 * stats["transposed_deg"], stats["transposed_deg"] + 3.0):
        raise DatasetError(
            f"{source}: the action orientations ({schema.action.key!r}) look like {other}, not the declared {enc}: "
            f"decoded as {enc} they are a median {stats['declared_deg']:.1f} deg from the end-effector orientation a few "
            f"steps later, decoded as {other} {stats['transposed_deg']:.1f} deg. Record the store's convention in its "
            f"attributes (they take precedence over the schema): python -c \"import zarr; zarr.open_group('{source}', "
            f"mode='r+').attrs['{ROTATION_ENCODINGS_ATTR}'] = {{'action': '{other}'}}\", or declare "
            f"action_rot_encoding: {other} in the data.schema of the config"
        )
    if float(err_d.median()) * deg > 60.0 and float(err_t.median()) * deg > 60.0:
        raise DatasetError(
            f"{source}: the action orientations ({schema.action.key!r}, declared {enc}) are a median "
            f"{float(err_d.median()) * deg:.0f} deg from the end-effector orientation a few steps later: the actions "
            "do not look like absolute end-effector poses (EquiForm needs absolute world-frame pose actions; "
            "convert delta actions first, e.g. `equiform data convert`)"
        )
    return stats
