"""Declarative mapping from dataset keys to the roles the policy understands.

A store holds arrays under arbitrary keys (``robot0_eef_pos``, ``left_endpose`` ...). The schema says
which key (and which slice of its last axis) plays which role, and how orientations are encoded,
for the observations and for the action. :mod:`equiform.model.processor` turns raw arrays into roles
with it (the same code for training and deployment).

Rotation encodings are explicit: a 10-D action's 6D rotation is either the first two **rows** of
the matrix (``"rot6d_rows"``, what Diffusion Policy, EquiDiff, Canonical Policy and the EquiForm
authors store: pytorch3d's ``matrix_to_rotation_6d``) or the first two **columns**
(``"rot6d_columns"``). A store written by this project records its encodings in the root
attribute ``rotation_encodings`` (``{"action": ..., "<key>": ...}``), which takes precedence over
the declared schema (:meth:`Schema.with_encodings`).

The policy's own action and state vectors follow one per-arm layout, :class:`PoseLayout`
(``Schema.action_layout`` / ``Schema.state_layout``): ``[position (3, or 2 on a planar task),
rot6d columns (6, or none), gripper (G, possibly 0)]``. A planar task (``position_dim=2``, the
``pusht`` preset) keeps its positions as ``(x, y)`` on the plane ``z = 0`` of the world frame; they
are lifted to ``z = 0`` wherever a frame acts on them, and such a task needs an encoder whose
frames keep that plane (``VNCanonicalEncoder(group="SO2")`` or the identity frame).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from equiform.errors import DatasetError, DatasetKeyError
from equiform.geometry.encodings import RotationEncoding, rotation_dim

ROTATION_ENCODINGS_ATTR = "rotation_encodings"  # root attribute of a store: {"action" | key: encoding}
#: root attribute of a store: the workspace box its clouds were cropped to ({"low": [x, y, z], "high": [...]}, metres, world frame)
CLOUD_CROP_ATTR = "cloud_crop"
#: keys of a joint-space store (RoboTwin's DP3 export writes `state`; robot-learning stores `qpos` ...)
JOINT_SPACE_KEYS = ("state", "joint_action", "joint_state", "qpos")
CARTESIAN_CONVERT_HINT = (
    "`equiform data convert --format robotwin2 data/TASK/CONFIG OUT.zarr` (RoboTwin 2.0 episode*.hdf5), "
    "`--format robotwin1 data/TASK_CAMERA_pkl OUT.zarr` (RoboTwin 1.0), or `equiform data convert SRC.hdf5 OUT.zarr` "
    "(robomimic/MimicGen)"
)


@dataclass(frozen=True)
class Field:
    """A key of the store, optionally a slice ``[start:stop]`` of its last axis."""

    key: str
    start: int | None = None
    stop: int | None = None

    def width(self, full_width: int) -> int:
        return len(range(full_width)[slice(self.start, self.stop)])

    def label(self, prefix: str = "") -> str:
        """``'key'`` or ``'key'[a:b]`` for messages (``prefix="data/"`` names the store array)."""
        name = f"'{prefix}{self.key}'"
        if self.start is None and self.stop is None:
            return name
        return f"{name}[{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}]"


@dataclass(frozen=True)
class PoseLayout:
    """Per-arm layout of the policy's action (and encoder state) vectors, the one place it is decided:
    ``num_arms`` x ``[position (position_dim), rot6d columns (6 when rotation, else none), gripper (gripper_dim)]``.

    ``position_dim`` 3 is a point in space; 2 is ``(x, y)`` on the plane ``z = 0`` (a planar task).
    :func:`equiform.model.processor.split_action` / :func:`~equiform.model.processor.join_action` read and write it.
    """

    num_arms: int
    position_dim: int = 3
    rotation: bool = True
    gripper_dim: int = 1

    def __post_init__(self) -> None:
        if self.position_dim not in (2, 3):
            raise ValueError(f"layout: position_dim must be 3 (x, y, z) or 2 (planar x, y), got {self.position_dim}")
        if self.num_arms < 1 or self.gripper_dim < 0:
            raise ValueError(f"layout: need num_arms >= 1 and gripper_dim >= 0, got {self.num_arms}, {self.gripper_dim}")

    @property
    def rotation_width(self) -> int:
        return 6 if self.rotation else 0

    @property
    def per_arm(self) -> int:
        return self.position_dim + self.rotation_width + self.gripper_dim

    @property
    def width(self) -> int:
        return self.num_arms * self.per_arm

    def describe(self) -> str:
        """``"1 arm(s) x [position 3, rot6d 6, gripper 1]"`` for messages."""
        parts = [f"position {self.position_dim}"] + (["rot6d 6"] if self.rotation else []) + (
            [f"gripper {self.gripper_dim}"] if self.gripper_dim else [])
        return f"{self.num_arms} arm(s) x [{', '.join(parts)}]"


@dataclass(frozen=True)
class ArmSchema:
    """Where one arm's end-effector state lives. ``eef_rot=None``: the state has no orientation (a
    planar pusher); ``gripper=None`` with ``gripper_dim=0``: no gripper."""

    eef_pos: Field
    eef_rot: Field | None
    eef_rot_encoding: RotationEncoding
    gripper: Field | None
    gripper_dim: int = 2

    def __post_init__(self) -> None:
        if (self.gripper is None) != (self.gripper_dim == 0):
            raise DatasetError(f"schema: an arm without a gripper key needs gripper_dim=0 and one with a key gripper_dim > 0; "
                               f"got gripper={self.gripper}, gripper_dim={self.gripper_dim}")


@dataclass(frozen=True)
class Schema:
    """Roles → keys. The stored action holds, per arm, ``[position (position_dim), rotation
    (action_rot_encoding; none when it is None), gripper (action_gripper_dim, may be 0)]``, absolute,
    world frame; it is converted to the policy's :attr:`action_layout` by
    :func:`equiform.model.processor.action_from_raw`. ``position_dim=2``: a planar task, every position
    (end effector and action) is ``(x, y)`` on the world plane ``z = 0``."""

    point_cloud: Field
    arms: tuple[ArmSchema, ...]
    action: Field = field(default_factory=lambda: Field("action"))
    action_rot_encoding: RotationEncoding | None = "rot6d_rows"
    action_gripper_dim: int = 1
    position_dim: int = 3

    def __post_init__(self) -> None:
        if self.action_rot_encoding is not None:
            rotation_dim(self.action_rot_encoding)  # an unknown encoding fails here, naming the known ones
        if self.action_rot_encoding == "matrix":
            raise DatasetError("schema: action_rot_encoding 'matrix' is not supported for actions; use rot6d_rows, "
                               "rot6d_columns, axis_angle or a quaternion")
        for arm in self.arms:
            rotation_dim(arm.eef_rot_encoding)
        if len({arm.eef_rot is None for arm in self.arms}) > 1:
            raise DatasetError("schema: either every arm has an orientation key (eef_rot) or none has")
        self.action_layout  # validates position_dim and the widths  # noqa: B018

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
    def planar(self) -> bool:
        """Positions are ``(x, y)`` on the plane ``z = 0`` (``position_dim == 2``)."""
        return self.position_dim == 2

    @property
    def action_layout(self) -> PoseLayout:
        """The policy's action vector: per arm ``[position, rot6d columns (if the action has a rotation), gripper]``."""
        return PoseLayout(self.num_arms, self.position_dim, self.action_rot_encoding is not None, self.action_gripper_dim)

    @property
    def state_layout(self) -> PoseLayout:
        """The encoder's per-step state: per arm ``[position, rot6d columns (if eef_rot), gripper]`` in the frame."""
        return PoseLayout(self.num_arms, self.position_dim, self.arms[0].eef_rot is not None, self.state_gripper_dim)

    @property
    def action_dim(self) -> int:
        """Width of the policy's action vector (``action_layout.width``; ``A * (3 + 6 + Ga)`` for a 6-DoF arm)."""
        return self.action_layout.width

    def observation_fields(self) -> dict[str, Field]:
        """Every observation field by a unique role name (``point_cloud``, ``arm0.eef_pos`` ...)."""
        out = {"point_cloud": self.point_cloud}
        for i, arm in enumerate(self.arms):
            out[f"arm{i}.eef_pos"] = arm.eef_pos
            if arm.eef_rot is not None:
                out[f"arm{i}.eef_rot"] = arm.eef_rot
            if arm.gripper is not None:
                out[f"arm{i}.gripper"] = arm.gripper
        return out

    def observation_keys(self) -> list[str]:
        """The store keys holding observations (deduplicated, in role order)."""
        return list(dict.fromkeys(f.key for f in self.observation_fields().values()))

    def keys(self) -> list[str]:
        return [*self.observation_keys(), self.action.key]

    @property
    def raw_action_dim(self) -> int:
        """Width of the STORED action vector: ``A * (position_dim + rotation_dim + Ga)``."""
        return self.num_arms * (self.position_dim + self.raw_action_rotation_dim + self.action_gripper_dim)

    @property
    def raw_action_rotation_dim(self) -> int:
        """Width of one arm's stored action rotation (0 without one)."""
        return 0 if self.action_rot_encoding is None else rotation_dim(self.action_rot_encoding)

    def rotation_encodings(self) -> dict[str, str]:
        """``{"action": encoding, <orientation key>: encoding}`` (what a store records in its attributes;
        only the orientations the schema has)."""
        out = {} if self.action_rot_encoding is None else {"action": str(self.action_rot_encoding)}
        for arm in self.arms:
            if arm.eef_rot is not None:
                out[arm.eef_rot.key] = str(arm.eef_rot_encoding)
        return out

    def with_encodings(self, encodings: Mapping[str, str], source: str = "store") -> Schema:
        """This schema with the rotation encodings a store records (``{"action" | key: encoding}``).

        Keys the schema does not read are ignored; an unknown encoding name is an error.
        """
        for name, enc in encodings.items():
            try:
                rotation_dim(enc)  # type: ignore[arg-type]
            except ValueError as err:
                raise DatasetError(f"{source}: attribute {ROTATION_ENCODINGS_ATTR}[{name!r}] = {enc!r}: {err}") from None
        arms = tuple(
            arm if arm.eef_rot is None else
            dataclasses.replace(arm, eef_rot_encoding=encodings.get(arm.eef_rot.key, arm.eef_rot_encoding))
            for arm in self.arms
        )
        return dataclasses.replace(self, arms=arms, action_rot_encoding=encodings.get("action", self.action_rot_encoding))

    def joint_space_refusal(self, available: Sequence[str], source: str = "store") -> DatasetKeyError | None:
        """The error for a store without this schema's end-effector keys that holds joint-space
        data instead (a key of :data:`JOINT_SPACE_KEYS`, e.g. RoboTwin's DP3 export: ``state`` and
        ``action`` 14-D joint vectors); ``None`` when the store has the keys or is not such a store."""
        missing = [k for k in self.observation_keys() if k != self.point_cloud.key and k not in available]
        joints = [k for k in available if k in JOINT_SPACE_KEYS]
        if not missing or not joints:
            return None
        return DatasetKeyError(
            f"{source}: holds joint-space data ({', '.join(repr(k) for k in joints)}; keys {sorted(available)}) but no "
            f"end-effector poses (missing {', '.join(repr(k) for k in missing)}). EquiForm needs Cartesian end-effector "
            "poses (position and orientation per arm, world frame) and absolute pose actions: its canonical frame moves "
            "poses and actions with the point cloud, which joint angles do not follow. Convert the recorded episodes "
            f"instead: {CARTESIAN_CONVERT_HINT}"
        )

    def validate_shapes(self, shapes: Mapping[str, tuple[int, ...]], source: str = "store") -> None:
        """Check per-step shapes (without the time axis) of a store against the schema."""
        for key in self.keys():
            if key not in shapes:
                raise DatasetKeyError(f"{source}: missing key {key!r} required by the schema (has {sorted(shapes)})")
        pc = shapes[self.point_cloud.key]
        if len(pc) != 2 or pc[-1] < 3:
            raise ValueError(
                f"{source}: key {self.point_cloud.key!r} must hold per-step point clouds of shape "
                f"(N, 3|6), i.e. (T, N, C>=3) in the store; got per-step shape {tuple(pc)}"
            )
        for i, arm in enumerate(self.arms):
            checks = [("eef_pos", arm.eef_pos, self.position_dim)]
            if arm.eef_rot is not None:
                checks.append(("eef_rot", arm.eef_rot, rotation_dim(arm.eef_rot_encoding)))
            for name, f, want in checks:
                s = shapes[f.key]
                if len(s) != 1 or f.width(s[0]) != want:
                    raise ValueError(
                        f"{source}: arm {i} {name} from key {f.key!r}[{f.start}:{f.stop}] must have width "
                        f"{want}; the key has per-step shape {tuple(s)}"
                    )
            if arm.gripper is None:
                continue
            s = shapes[arm.gripper.key]
            if len(s) != 1 or arm.gripper.width(s[0]) != arm.gripper_dim:
                raise ValueError(
                    f"{source}: arm {i} gripper from key {arm.gripper.key!r}[{arm.gripper.start}:{arm.gripper.stop}] "
                    f"must have width {arm.gripper_dim}; the key has per-step shape {tuple(s)}"
                )
        a = shapes[self.action.key]
        if len(a) != 1:
            raise DatasetError(f"{source}: action key {self.action.key!r} must be (T, D); got per-step shape {tuple(a)}")
        if a[0] != self.raw_action_dim:
            hint = ""
            p = self.position_dim
            if self.action_rot_encoding is not None and self.num_arms * (p + 3 + self.action_gripper_dim) == a[0]:
                hint = "; it fits axis-angle actions: declare data.schema.action_rot_encoding=axis_angle"
            elif self.action_rot_encoding is not None and self.num_arms * (p + 6 + self.action_gripper_dim) == a[0]:
                hint = "; it fits 6D rotations: declare data.schema.action_rot_encoding=rot6d_rows or rot6d_columns"
            rot = "" if self.action_rot_encoding is None else f"{self.action_rot_encoding} {self.raw_action_rotation_dim}, "
            raise DatasetError(
                f"{source}: action key {self.action.key!r} must have width {self.raw_action_dim} "
                f"({self.num_arms} arm(s) x [position {p}, {rot}gripper {self.action_gripper_dim}]), got {a[0]}{hint}"
            )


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
    # Two arms (0 = left, 1 = right), what `equiform data convert --format robotwin2|robotwin1`
    # (equiform/data/robotwin.py) and the two-arm simulator write: `<side>_endpose` (T, 7) world-frame
    # position + quaternion (w, x, y, z), `<side>_gripper` (T, 1) opening in [0, 1] (1 = open),
    # `action` (T, 20) absolute per arm [position, rot6d rows, gripper]. A joint-space store
    # (RoboTwin's DP3 export: `state`/`action` 14-D joints) is refused by `joint_space_refusal`.
    arms = tuple(
        ArmSchema(
            eef_pos=Field(f"{side}_endpose", 0, 3),
            eef_rot=Field(f"{side}_endpose", 3, 7),
            eef_rot_encoding="quat_wxyz",
            gripper=Field(f"{side}_gripper"),
            gripper_dim=1,
        )
        for side in ("left", "right")
    )
    return Schema(point_cloud=Field("point_cloud"), arms=arms, action=Field("action"), action_rot_encoding="rot6d_rows",
                  action_gripper_dim=1)


def _pusht() -> Schema:
    # 3D Push-T (equiform/sim/pusht.py writes it): `point_cloud` (T, 9, 3) the T block's eight
    # keypoints and the pusher, lifted to z = 0, metres (task pusht_goal: (T, 17, 3), + the goal T's keypoints at z = 0.05); `agent_pos` (T, 2) the pusher (x, y);
    # `action` (T, 2) the absolute pusher target (x, y), same frame. No orientation, no gripper.
    arm = ArmSchema(eef_pos=Field("agent_pos"), eef_rot=None, eef_rot_encoding="quat_xyzw", gripper=None, gripper_dim=0)
    return Schema(point_cloud=Field("point_cloud"), arms=(arm,), action=Field("action"), action_rot_encoding=None,
                  action_gripper_dim=0, position_dim=2)


SCHEMA_PRESETS = {"mimicgen": _mimicgen, "robotwin": _robotwin, "pusht": _pusht}


def _field_or_none(d: Mapping | None) -> Field | None:
    return None if d is None else Field(**d)


def schema_from_dict(d: Mapping) -> Schema:
    """Inverse of ``dataclasses.asdict`` for :class:`Schema` (as stored in checkpoint hparams)."""
    arms = tuple(
        ArmSchema(**{**a, "eef_pos": Field(**a["eef_pos"]), "eef_rot": _field_or_none(a["eef_rot"]),
                     "gripper": _field_or_none(a["gripper"])})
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
