"""Declarative mapping from dataset keys to the roles the policy understands.

A store holds arrays under arbitrary keys (``robot0_eef_pos``, ``endpose`` ...). The schema says
which key (and which slice of its last axis) plays which role, and how orientations are encoded.
Both the datamodule (training) and ``EquiFormPolicy.predict_action`` (inference on raw
observations) go through :meth:`Schema.observation_roles` / :meth:`Schema.action_vector`, so
training and deployment read observations the same way.

Roles, after extraction (torch, leading dims ``...`` = batch and/or time):

- ``point_cloud``: ``(..., N, 3)`` xyz in metres (extra channels such as rgb are dropped),
- ``eef_pos``: ``(..., A, 3)`` per-arm end-effector position,
- ``eef_rot``: ``(..., A, 3, 3)`` per-arm end-effector orientation as a rotation matrix,
- ``gripper``: ``(..., A, G)`` per-arm gripper state,
- action: ``(..., A * (3 + 6 + Ga))``: per arm ``[position, rot6d, gripper]`` (absolute, world frame).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from equiform.geometry.rotations import RotationEncoding, matrix_from, rot6d_from_matrix, rotation_dim

ActionRotationEncoding = Literal["rot6d", "axis_angle", "auto"]


@dataclass(frozen=True)
class Field:
    """A key of the store, optionally a slice ``[start:stop]`` of its last axis."""

    key: str
    start: int | None = None
    stop: int | None = None

    def width(self, full_width: int) -> int:
        return len(range(full_width)[slice(self.start, self.stop)])


@dataclass(frozen=True)
class ArmSchema:
    """Where one arm's end-effector state lives."""

    eef_pos: Field
    eef_rot: Field
    eef_rot_encoding: RotationEncoding
    gripper: Field
    gripper_dim: int = 2


@dataclass(frozen=True)
class Schema:
    """Roles → keys. ``action_rot_encoding="auto"`` accepts per-arm widths 3+6+Ga (rot6d) and
    3+3+Ga (axis-angle); both are converted to the policy's ``[pos, rot6d, gripper]`` layout."""

    point_cloud: Field
    arms: tuple[ArmSchema, ...]
    action: Field = field(default_factory=lambda: Field("action"))
    action_rot_encoding: ActionRotationEncoding = "auto"
    action_gripper_dim: int = 1

    @property
    def num_arms(self) -> int:
        return len(self.arms)

    @property
    def state_gripper_dim(self) -> int:
        """Gripper state width per arm (the same for every arm)."""
        widths = {arm.gripper_dim for arm in self.arms}
        if len(widths) != 1:
            raise ValueError(f"schema: every arm must have the same gripper_dim, got {sorted(widths)}")
        return widths.pop()

    @property
    def action_dim(self) -> int:
        """Width of the policy's action vector (``A * (3 + 6 + Ga)``)."""
        return self.num_arms * (9 + self.action_gripper_dim)

    def observation_fields(self) -> dict[str, Field]:
        """Every observation field by a unique role name (``point_cloud``, ``arm0.eef_pos`` ...)."""
        out = {"point_cloud": self.point_cloud}
        for i, arm in enumerate(self.arms):
            out[f"arm{i}.eef_pos"] = arm.eef_pos
            out[f"arm{i}.eef_rot"] = arm.eef_rot
            out[f"arm{i}.gripper"] = arm.gripper
        return out

    def observation_keys(self) -> list[str]:
        """The store keys holding observations (deduplicated, in role order)."""
        return list(dict.fromkeys(f.key for f in self.observation_fields().values()))

    def keys(self) -> list[str]:
        return [*self.observation_keys(), self.action.key]

    def raw_action_rot_encoding(self, raw_width: int) -> Literal["rot6d", "axis_angle"]:
        """Resolve the stored action's rotation encoding from its width; error if it fits none."""
        per_arm, rem = divmod(raw_width, self.num_arms)
        g = self.action_gripper_dim
        widths = {"rot6d": 3 + 6 + g, "axis_angle": 3 + 3 + g}
        if rem == 0:
            if self.action_rot_encoding == "auto":
                for enc, w in widths.items():
                    if per_arm == w:
                        return enc  # type: ignore[return-value]
            elif per_arm == widths[self.action_rot_encoding]:
                return self.action_rot_encoding
        allowed = (
            widths if self.action_rot_encoding == "auto" else {self.action_rot_encoding: widths[self.action_rot_encoding]}
        )
        expected = " or ".join(f"{w * self.num_arms} ({enc})" for enc, w in allowed.items())
        raise ValueError(
            f"action key {self.action.key!r}: expected last-axis width {expected} for "
            f"{self.num_arms} arm(s) with gripper width {g}, got {raw_width}"
        )

    def validate_shapes(self, shapes: Mapping[str, tuple[int, ...]], source: str = "store") -> None:
        """Check per-step shapes (without the time axis) of a store against the schema."""
        for key in self.keys():
            if key not in shapes:
                raise KeyError(f"{source}: missing key {key!r} required by the schema (has {sorted(shapes)})")
        pc = shapes[self.point_cloud.key]
        if len(pc) != 2 or pc[-1] < 3:
            raise ValueError(
                f"{source}: key {self.point_cloud.key!r} must hold per-step point clouds of shape "
                f"(N, 3|6), i.e. (T, N, C>=3) in the store; got per-step shape {tuple(pc)}"
            )
        for i, arm in enumerate(self.arms):
            for name, f, want in (
                ("eef_pos", arm.eef_pos, 3),
                ("eef_rot", arm.eef_rot, rotation_dim(arm.eef_rot_encoding)),
            ):
                s = shapes[f.key]
                if len(s) != 1 or f.width(s[0]) != want:
                    raise ValueError(
                        f"{source}: arm {i} {name} from key {f.key!r}[{f.start}:{f.stop}] must have width "
                        f"{want}; the key has per-step shape {tuple(s)}"
                    )
            s = shapes[arm.gripper.key]
            if len(s) != 1 or arm.gripper.width(s[0]) != arm.gripper_dim:
                raise ValueError(
                    f"{source}: arm {i} gripper from key {arm.gripper.key!r}[{arm.gripper.start}:{arm.gripper.stop}] "
                    f"must have width {arm.gripper_dim}; the key has per-step shape {tuple(s)}"
                )
        a = shapes[self.action.key]
        if len(a) != 1:
            raise ValueError(f"{source}: action key {self.action.key!r} must be (T, D); got per-step shape {tuple(a)}")
        self.raw_action_rot_encoding(a[0])

    def observation_roles(self, raw: Mapping[str, torch.Tensor | np.ndarray]) -> dict[str, torch.Tensor]:
        """Raw arrays (any leading dims) → role tensors (see module docstring)."""
        cloud = _take(raw, self.point_cloud)[..., :3]
        pos, rot, grip = [], [], []
        for arm in self.arms:
            pos.append(_take(raw, arm.eef_pos))
            enc = _take(raw, arm.eef_rot)
            if arm.eef_rot_encoding.startswith("quat") and enc.numel() and bool((enc.norm(dim=-1) < 0.5).any()):
                # a zero (padding) quaternion would silently become the identity rotation
                raise ValueError(
                    f"observation key {arm.eef_rot.key!r}: quaternion with norm "
                    f"{float(enc.norm(dim=-1).min()):.3g}; expected unit quaternions ({arm.eef_rot_encoding})"
                )
            rot.append(matrix_from(enc, arm.eef_rot_encoding))
            grip.append(_take(raw, arm.gripper))
        return {
            "point_cloud": cloud,
            "eef_pos": torch.stack(pos, dim=-2),
            "eef_rot": torch.stack(rot, dim=-3),
            "gripper": torch.stack(grip, dim=-2),
        }

    def action_vector(self, raw_action: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Stored action ``(..., D)`` → policy layout ``(..., A * (3 + 6 + Ga))``."""
        a = _as_tensor(raw_action, self.action.key)
        enc = self.raw_action_rot_encoding(a.shape[-1])
        if enc == "rot6d":
            return a
        g = self.action_gripper_dim
        parts = []
        for arm in a.reshape(*a.shape[:-1], self.num_arms, 3 + 3 + g).unbind(-2):
            rot = matrix_from(arm[..., 3:6], "axis_angle")
            parts += [arm[..., :3], rot6d_from_matrix(rot), arm[..., 6:]]
        return torch.cat(parts, dim=-1)


def _as_tensor(x: torch.Tensor | np.ndarray, key: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"observation key {key!r}: expected a tensor or numpy array, got {type(x).__name__}")
    if not x.is_floating_point():
        x = x.float()
    return x


def _take(raw: Mapping[str, torch.Tensor | np.ndarray], f: Field) -> torch.Tensor:
    if f.key not in raw:
        raise KeyError(f"observation is missing key {f.key!r} (has {sorted(raw)})")
    x = _as_tensor(raw[f.key], f.key)
    if f.start is None and f.stop is None:
        return x
    return x[..., f.start : f.stop]


def _mimicgen() -> Schema:
    return Schema(
        point_cloud=Field("point_cloud"),
        arms=(
            ArmSchema(
                eef_pos=Field("robot0_eef_pos"),
                eef_rot=Field("robot0_eef_quat"),
                eef_rot_encoding="quat_xyzw",
                gripper=Field("robot0_gripper_qpos"),
            ),
        ),
    )


def _robotwin() -> Schema:
    # Two arms. `endpose` packs, per arm, xyz, quaternion (w, x, y, z) and gripper (16 values);
    # actions are absolute end-effector poses per arm [pos, rot6d, gripper] (20 values). Stores
    # with joint-space actions (RoboTwin's DP3 export: 14-D) must be converted first; the explicit
    # rot6d encoding makes them fail with a width error instead of being misread as axis-angle.
    arms = tuple(
        ArmSchema(
            eef_pos=Field("endpose", 8 * i, 8 * i + 3),
            eef_rot=Field("endpose", 8 * i + 3, 8 * i + 7),
            eef_rot_encoding="quat_wxyz",
            gripper=Field("endpose", 8 * i + 7, 8 * i + 8),
            gripper_dim=1,
        )
        for i in range(2)
    )
    return Schema(point_cloud=Field("point_cloud"), arms=arms, action=Field("action"), action_rot_encoding="rot6d")


SCHEMA_PRESETS = {"mimicgen": _mimicgen, "robotwin": _robotwin}


def schema_from_dict(d: Mapping) -> Schema:
    """Inverse of ``dataclasses.asdict`` for :class:`Schema` (as stored in checkpoint hparams)."""
    arms = tuple(
        ArmSchema(**{**a, "eef_pos": Field(**a["eef_pos"]), "eef_rot": Field(**a["eef_rot"]), "gripper": Field(**a["gripper"])})
        for a in d["arms"]
    )
    extra = {k: v for k, v in d.items() if k not in ("point_cloud", "arms", "action")}
    return Schema(point_cloud=Field(**d["point_cloud"]), arms=arms, action=Field(**d.get("action", {"key": "action"})), **extra)


def get_schema(schema: str | Schema | Mapping) -> Schema:
    """A preset by name, a schema, or a schema as a plain dict."""
    if isinstance(schema, Schema):
        return schema
    if isinstance(schema, Mapping):
        return schema_from_dict(schema)
    if schema not in SCHEMA_PRESETS:
        raise ValueError(f"unknown schema preset {schema!r}; known presets: {sorted(SCHEMA_PRESETS)}")
    return SCHEMA_PRESETS[schema]()
