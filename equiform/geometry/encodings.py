"""Rotation encoding names and their flat widths; no torch, so that :mod:`equiform.model.schema` (and
``equiform data info``) stay light. The conversions are in :mod:`equiform.geometry.rotations`."""

from __future__ import annotations

from typing import Literal, get_args

RotationEncoding = Literal["quat_xyzw", "quat_wxyz", "rot6d", "rot6d_columns", "rot6d_rows", "axis_angle", "matrix"]

ROTATION_DIMS: dict[str, int] = {
    "quat_xyzw": 4, "quat_wxyz": 4, "rot6d": 6, "rot6d_columns": 6, "rot6d_rows": 6, "axis_angle": 3, "matrix": 9,
}


def check_encoding(encoding: str) -> None:
    """Raise ``ValueError`` naming the known encodings when ``encoding`` is not one of them."""
    if encoding not in ROTATION_DIMS:
        raise ValueError(f"unknown rotation encoding {encoding!r}; expected one of {get_args(RotationEncoding)}")


def rotation_dim(encoding: RotationEncoding) -> int:
    """Flat width of an encoding: 4 (quaternions), 6 (rot6d), 3 (axis-angle), 9 (matrix)."""
    check_encoding(encoding)
    return ROTATION_DIMS[encoding]
