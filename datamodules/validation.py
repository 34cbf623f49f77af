"""Setup-time checks of the data a schema reads, so bad rows are found before the first step.

``EpisodeDataModule.setup`` runs, over the episodes in use:

- :func:`check_finite_keys`: NaN/inf in EVERY key the schema reads (low-dim keys first: they are
  in RAM; then the streamed point cloud), naming key, episode and step (``validate_finite``).
- :func:`validate_rotations`: every row of every orientation (the end-effector orientations and
  the action's rotation) is a rotation in its declared encoding: finite, unit quaternions,
  unit and orthogonal rot6d vectors, orthonormal matrices with det +1. Always on: these keys are
  in RAM, and a bad row mid-episode otherwise fails (or trains on garbage) at an arbitrary step.
- :func:`warn_if_not_metres`: a warning (never a refusal: a large workspace is legal) when
  positions look like millimetres or integer units.

All errors are :class:`~equiform.errors.DatasetError` (the CLI prints them as one line).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from lightning.pytorch.utilities.rank_zero import rank_zero_warn

from datamodules.memory_store import InMemoryEpisodeStore
from datamodules.store import merge_ranges
from equiform.errors import DatasetError, EquiFormError
from equiform.geometry.rotations import rotation_dim
from equiform.model.schema import Field, Schema

# A rotation row whose quaternion norm, rot6d vector norms or dot product, or matrix entries of
# R^T R - I are off by more than this is corrupt, not rounding: float32 stores are off by ~1e-7,
# and rotation converters renormalize small errors anyway.
ROTATION_TOLERANCE = 0.1
# A bounding-box diagonal above this many metres is not a table-top scene (about 1 m): likely
# millimetres or centimetres. Only a warning: mobile manipulation may span more.
METRIC_EXTENT_LIMIT_M = 5.0
# Point-cloud frames read for the units check (clouds stream from disk; a few frames suffice).
UNITS_CLOUD_FRAMES = 8


class PositionUnitsWarning(UserWarning):
    """Positions of a store look like they are not metres (EquiForm expects metres, world frame)."""


def _rows(reader: InMemoryEpisodeStore, episodes: Sequence[int]) -> list[tuple[int, int]]:
    return merge_ranges([reader.episode_range(int(e)) for e in episodes])


def _where(reader: InMemoryEpisodeStore, row: int) -> str:
    """``"episode E at step S (global row R)"`` for a global row."""
    episode = int(np.searchsorted(reader.episode_ends, row, side="right"))
    start, _ = reader.episode_range(episode)
    return f"episode {episode} at step {row - start} (global row {row})"


def _read_field(reader: InMemoryEpisodeStore, f: Field, lo: int, hi: int) -> np.ndarray:
    """Rows ``[lo, hi)`` of a field as float64 ``(R, width)``."""
    return np.asarray(reader.read(f.key, lo, hi)[..., f.start : f.stop], dtype=np.float64)


def check_finite_keys(reader: InMemoryEpisodeStore, schema: Schema, episodes: Sequence[int]) -> None:
    """Raise DatasetError at the first NaN/inf of any key the schema reads, naming key, episode, step.

    Low-dim keys (in RAM, cheap) are scanned before the point cloud (streamed chunk by chunk).
    """
    pc_key = schema.point_cloud.key
    keys = [*dict.fromkeys(k for k in schema.keys() if k != pc_key), pc_key]
    try:
        reader.check_finite(keys, episodes=episodes)
    except EquiFormError:
        raise
    except ValueError as err:  # the store's scan raises a plain ValueError with the full message
        raise DatasetError(str(err)) from err


def rotation_fields(schema: Schema, action_width: int) -> list[tuple[str, Field, str]]:
    """``(role, field, encoding)`` of every orientation the schema reads: each arm's end-effector
    orientation and the rotation part of each arm's stored action (width ``action_width``)."""
    out: list[tuple[str, Field, str]] = [
        (f"arm {i} eef_rot", arm.eef_rot, arm.eef_rot_encoding) for i, arm in enumerate(schema.arms) if arm.eef_rot is not None
    ]
    encoding = schema.action_rot_encoding
    if encoding is None:  # actions without orientation (a planar pusher)
        return out
    per_arm = action_width // schema.num_arms
    width = rotation_dim(encoding)
    for i in range(schema.num_arms):
        base = i * per_arm + schema.position_dim  # per arm: [position, rotation, gripper]
        out.append((f"arm {i} action rotation", Field(schema.action.key, base, base + width), encoding))
    return out


def _rotation_measures(x: np.ndarray, encoding: str) -> dict[str, np.ndarray]:
    """What is checked per row ``(R, width)`` of one encoding: ``{name: (R,) deviation}``; a row is
    bad when any deviation exceeds ``ROTATION_TOLERANCE`` (NaN rows are handled by the caller)."""
    if encoding.startswith("quat"):
        return {"|norm - 1|": np.abs(np.linalg.norm(x, axis=-1) - 1)}
    if encoding in ("rot6d", "rot6d_columns", "rot6d_rows"):  # two unit, orthogonal vectors either way
        a, b = x[:, :3], x[:, 3:6]
        return {
            "|norm of first vector - 1|": np.abs(np.linalg.norm(a, axis=-1) - 1),
            "|norm of second vector - 1|": np.abs(np.linalg.norm(b, axis=-1) - 1),
            "|dot product|": np.abs((a * b).sum(-1)),
        }
    if encoding == "matrix":
        R = x.reshape(-1, 3, 3)
        return {
            "max |R^T R - I|": np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2)),
            "|det - 1|": np.abs(np.linalg.det(R) - 1),
        }
    return {}  # axis_angle: every finite vector is a rotation


def validate_rotations(reader: InMemoryEpisodeStore, schema: Schema, episodes: Sequence[int]) -> None:
    """Raise DatasetError at the first row of any orientation that is not a rotation (see module
    docstring), naming key, role, encoding, episode, step and the offending values.

    Reads every row of the used episodes; orientation keys are low-dim (in RAM).
    """
    action_width = reader.shape(schema.action.key)[1]
    for role, f, encoding in rotation_fields(schema, action_width):
        for lo, hi in _rows(reader, episodes):
            x = _read_field(reader, f, lo, hi)
            finite = np.isfinite(x).all(axis=-1)
            # NaN rows are zeroed for the measures (they are reported as NaN/inf below)
            measures = _rotation_measures(np.where(finite[:, None], x, 0.0), encoding)
            bad = ~finite
            for deviation in measures.values():
                bad |= deviation > ROTATION_TOLERANCE
            if not bad.any():
                continue
            r = int(np.argmax(bad))
            if not finite[r]:
                reason = "NaN or inf"
            else:
                reason = ", ".join(f"{name} = {float(d[r]):.4g}" for name, d in measures.items())
                reason += f" (each must be <= {ROTATION_TOLERANCE})"
            values = np.array2string(x[r], precision=4, separator=", ")
            raise DatasetError(
                f"{str(reader.path)!r}: {f.label('data/')} ({role}, {encoding}) is not a valid rotation in "
                f"{_where(reader, lo + r)}: {reason}; values {values}. Fix or drop that episode "
                f"({int(bad.sum())} such rows in rows {lo}..{hi - 1})"
            )


def _position_samples(reader: InMemoryEpisodeStore, schema: Schema, episodes: Sequence[int]) -> list[tuple[str, str, np.ndarray]]:
    """``(role, field name, (K, 3) finite positions)`` for every position role: each arm's
    end-effector and action positions (every used row) and the cloud (a few evenly spaced frames)."""
    ranges = _rows(reader, episodes)
    fields = [(f"arm {i} eef_pos", arm.eef_pos) for i, arm in enumerate(schema.arms)]
    per_arm = reader.shape(schema.action.key)[1] // schema.num_arms
    p = schema.position_dim
    fields += [(f"arm {i} action position", Field(schema.action.key, i * per_arm, i * per_arm + p)) for i in range(schema.num_arms)]
    out = []
    for role, f in fields:
        x = np.concatenate([_read_field(reader, f, lo, hi) for lo, hi in ranges])
        out.append((role, f.label('data/'), x))
    rows = np.concatenate([np.arange(lo, hi) for lo, hi in ranges])
    picked = rows[np.unique(np.linspace(0, rows.size - 1, min(UNITS_CLOUD_FRAMES, rows.size)).round().astype(np.int64))]
    pc = schema.point_cloud
    cloud = np.asarray(reader.read_rows(pc.key, picked)[..., :3], dtype=np.float64).reshape(-1, 3)
    out.append(("point cloud", pc.label('data/'), cloud))
    return [(role, name, x[np.isfinite(x).all(axis=-1)]) for role, name, x in out]


def warn_if_not_metres(reader: InMemoryEpisodeStore, schema: Schema, episodes: Sequence[int]) -> list[str]:
    """Warn (``PositionUnitsWarning``, once, on rank zero) when positions look like they are not
    metres: a bounding-box diagonal above ``METRIC_EXTENT_LIMIT_M`` or only integer values.

    Returns the findings (one line per position role; empty when everything looks metric).
    """
    findings = []
    for role, name, x in _position_samples(reader, schema, episodes):
        if x.shape[0] == 0:
            continue
        extent = float(np.linalg.norm(x.max(axis=0) - x.min(axis=0)))
        integral = extent > 0 and bool(np.all(x == np.round(x)))
        if extent > METRIC_EXTENT_LIMIT_M or integral:
            findings.append(f"{role} {name} spans {extent:.4g} (bounding-box diagonal){', all values integers' if integral else ''}")
    if findings:
        rank_zero_warn(
            f"{str(reader.path)!r}: positions look like they are not metres: {'; '.join(findings)}. EquiForm "
            f"expects positions in metres in the world frame (a table-top scene spans about 1 m; warned above "
            f"{METRIC_EXTENT_LIMIT_M:g} m or for integer values); a store in millimetres gives a normalizer scale "
            "about 1000x too large and distances in the wrong unit. Convert the store to metres (e.g. divide "
            "the positions by 1000); training continues as it is.",
            category=PositionUnitsWarning,
        )
    return findings
