"""Rotation representations and conversions, pure torch.

All functions are batched over arbitrary leading dims ``...``, work in float32 and float64 on any
device, and are differentiable (no NaN gradients on degenerate inputs). Rotation matrices act on
column vectors: ``x' = R @ x``.

Encodings (flat widths, see :func:`rotation_dim`):

- ``"quat_xyzw"`` / ``"quat_wxyz"``: unit quaternion, scalar last / first, ``(..., 4)``,
- ``"rot6d"`` (alias ``"rot6d_columns"``): first two columns of ``R``, ``[R[:, 0], R[:, 1]]`` ->
  ``(..., 6)``; the model's internal encoding (a rotation ``R'`` acts on each column as a vector),
- ``"rot6d_rows"``: first two rows of ``R``, ``[R[0, :], R[1, :]]`` -> ``(..., 6)``; what the
  Diffusion Policy family stores on disk (pytorch3d's ``matrix_to_rotation_6d``),
- ``"axis_angle"``: rotation vector ``angle * axis``, ``(..., 3)``,
- ``"matrix"``: ``(..., 3, 3)`` in tensors, 9 row-major numbers in a flat column.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from equiform.geometry.encodings import RotationEncoding, rotation_dim  # noqa: F401 (re-exported; defined without torch)
from equiform.geometry.encodings import check_encoding as _check_encoding

# Below this angle (radians) the axis-angle maps use Taylor series instead of sin(x)/x.
_SMALL_ANGLE = 1e-3


def _check_last_dim(x: Tensor, width: int, name: str) -> None:
    if x.ndim < 1 or x.shape[-1] != width:
        raise ValueError(f"{name}: expected shape (..., {width}), got {tuple(x.shape)}")


def _check_matrix(R: Tensor, name: str) -> None:
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {tuple(R.shape)}")


# ----------------------------------------------------------------------------------------------
# Quaternions
# ----------------------------------------------------------------------------------------------


def _normalize_quat_xyzw(q: Tensor) -> Tensor:
    """Unit quaternion ``(..., 4)``; zero quaternions map to the identity ``(0, 0, 0, 1)``."""
    # Divide by the largest |component| first so tiny (but nonzero) quaternions do not underflow.
    scale = q.abs().amax(dim=-1, keepdim=True)
    valid = scale > 0
    q = q / torch.where(valid, scale, torch.ones_like(scale))
    norm = torch.sqrt((q * q).sum(dim=-1, keepdim=True).clamp_min(1.0))  # >= 1 where valid
    q = q / norm
    identity = torch.zeros_like(q)
    identity[..., 3] = 1.0
    return torch.where(valid, q, identity)


def matrix_from_quat_xyzw(q: Tensor) -> Tensor:
    """Rotation matrix from a quaternion ``(x, y, z, w)``.

    Args:
        q: ``(..., 4)``, need not be normalised; an all-zero quaternion gives the identity.

    Returns:
        ``(..., 3, 3)``.
    """
    _check_last_dim(q, 4, "matrix_from_quat_xyzw")
    q = _normalize_quat_xyzw(q)
    x, y, z, w = q.unbind(dim=-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_from_quat_wxyz(q: Tensor) -> Tensor:
    """Rotation matrix from a quaternion ``(w, x, y, z)``: ``(..., 4)`` -> ``(..., 3, 3)``."""
    _check_last_dim(q, 4, "matrix_from_quat_wxyz")
    return matrix_from_quat_xyzw(torch.roll(q, shifts=-1, dims=-1))


def quat_xyzw_from_matrix(R: Tensor) -> Tensor:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` from a rotation matrix.

    Uses Shepperd's method: of the four algebraically equivalent formulas, the one with the largest
    square root is chosen per element, so the result is accurate for every rotation including
    rotations by 180 degrees.

    Args:
        R: ``(..., 3, 3)``.

    Returns:
        ``(..., 4)``.
    """
    _check_matrix(R, "quat_xyzw_from_matrix")
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2); they sum to 4, so the largest is >= 1.
    four_sq = torch.stack(
        [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], dim=-1
    )
    # Clamping only affects the branches that are discarded below (keeps them and their grads finite).
    two_c = torch.sqrt(four_sq.clamp_min(0.1))  # 2 * |component|, (..., 4)
    tw, tx, ty, tz = two_c.unbind(dim=-1)
    # Each candidate (x, y, z, w) is the true quaternion divided by 2 * |its pivot component|.
    cand_w = torch.stack([r21 - r12, r02 - r20, r10 - r01, tw * tw], dim=-1) / (2 * tw)[..., None]
    cand_x = torch.stack([tx * tx, r01 + r10, r02 + r20, r21 - r12], dim=-1) / (2 * tx)[..., None]
    cand_y = torch.stack([r01 + r10, ty * ty, r12 + r21, r02 - r20], dim=-1) / (2 * ty)[..., None]
    cand_z = torch.stack([r02 + r20, r12 + r21, tz * tz, r10 - r01], dim=-1) / (2 * tz)[..., None]
    candidates = torch.stack([cand_w, cand_x, cand_y, cand_z], dim=-2)  # (..., 4, 4)
    best = four_sq.argmax(dim=-1)  # (...,)
    q = torch.gather(candidates, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    # Renormalise (absorbs slight non-orthonormality of R) and fix the sign convention w >= 0.
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    sign = torch.where(q[..., 3:] < 0, -torch.ones_like(q[..., 3:]), torch.ones_like(q[..., 3:]))
    return q * sign


def quat_wxyz_from_matrix(R: Tensor) -> Tensor:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0``: ``(..., 3, 3)`` -> ``(..., 4)``."""
    return torch.roll(quat_xyzw_from_matrix(R), shifts=1, dims=-1)


# ----------------------------------------------------------------------------------------------
# 6D (first two columns)
# ----------------------------------------------------------------------------------------------


def rot6d_from_matrix(R: Tensor) -> Tensor:
    """First two columns of ``R``: ``(..., 3, 3)`` -> ``(..., 6)`` = ``(r00, r10, r20, r01, r11, r21)``.

    Because the layout is ``[R[:, 0], R[:, 1]]``, ``rot6d(R' @ R)`` equals ``R'`` applied to each of
    the two 3-vectors of ``rot6d(R)``.
    """
    _check_matrix(R, "rot6d_from_matrix")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _safe_normalize(v: Tensor, eps: float) -> Tensor:
    """``v / max(|v|, eps)`` over the last dim, finite with finite gradients everywhere."""
    return v / torch.sqrt((v * v).sum(dim=-1, keepdim=True).clamp_min(eps * eps))


def _any_perpendicular(b: Tensor) -> Tensor:
    """A unit vector perpendicular to the unit vectors ``b`` ``(..., 3)``."""
    ex = torch.zeros_like(b)
    ex[..., 0] = 1.0
    ey = torch.zeros_like(b)
    ey[..., 1] = 1.0
    # Use the axis that is far from b so the projection below is well conditioned (|p| >= 0.43).
    helper = torch.where(b[..., :1].abs() < 0.9, ex, ey)
    p = helper - (b * helper).sum(dim=-1, keepdim=True) * b
    return _safe_normalize(p, 1e-6)


def matrix_from_rot6d(x: Tensor) -> Tensor:
    """Rotation matrix from the 6D representation by Gram-Schmidt.

    With ``a1 = x[..., :3]``, ``a2 = x[..., 3:]``: ``b1 = a1 / |a1|``,
    ``b2 = normalize(a2 - (b1 . a2) b1)``, ``b3 = b1 x b2``; ``R = [b1 b2 b3]`` (columns).

    Degenerate inputs never give NaN: if ``a1`` is (numerically) zero, ``b1 = e_x``; if ``a2`` is
    zero or parallel to ``b1``, ``b2`` is an arbitrary unit vector perpendicular to ``b1``. The
    result is always a proper rotation (det = +1).

    Args:
        x: ``(..., 6)``.

    Returns:
        ``(..., 3, 3)``.
    """
    _check_last_dim(x, 6, "matrix_from_rot6d")
    finfo = torch.finfo(x.dtype)
    tiny = math.sqrt(finfo.tiny) * 4  # smallest norm whose square does not underflow
    rel = 64 * finfo.eps  # a2 counts as parallel to b1 below this relative residual
    a1, a2 = x[..., :3], x[..., 3:]

    n1 = torch.linalg.vector_norm(a1.detach(), dim=-1, keepdim=True)
    ex = torch.zeros_like(a1)
    ex[..., 0] = 1.0
    b1 = torch.where(n1 > tiny, _safe_normalize(a1, tiny), ex)

    u = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    # Second projection ("twice is enough") keeps b2 orthogonal to b1 when a2 is nearly parallel.
    u = u - (b1 * u).sum(dim=-1, keepdim=True) * b1
    n2 = torch.linalg.vector_norm(a2.detach(), dim=-1, keepdim=True)
    nu = torch.linalg.vector_norm(u.detach(), dim=-1, keepdim=True)
    ok2 = (nu > rel * n2) & (nu > tiny)
    b2 = torch.where(ok2, _safe_normalize(u, tiny), _any_perpendicular(b1))
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


# ----------------------------------------------------------------------------------------------
# Axis-angle
# ----------------------------------------------------------------------------------------------


def _skew(v: Tensor) -> Tensor:
    """Cross-product matrix ``[v]_x`` with ``[v]_x @ u = v x u``: ``(..., 3)`` -> ``(..., 3, 3)``."""
    x, y, z = v.unbind(dim=-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(v.shape[:-1] + (3, 3))


def matrix_from_axis_angle(v: Tensor) -> Tensor:
    """Rodrigues' formula ``R = I + A K + B K^2`` with ``K = [v]_x``.

    ``A = sin(t)/t`` and ``B = (1 - cos t)/t^2 = 2 sin^2(t/2)/t^2`` (no cancellation), with
    Taylor series for ``t < 1e-3`` so ``v = 0`` is exact and has finite gradients.

    Args:
        v: ``(..., 3)`` rotation vector (angle times unit axis).

    Returns:
        ``(..., 3, 3)``.
    """
    _check_last_dim(v, 3, "matrix_from_axis_angle")
    theta_sq = (v * v).sum(dim=-1)
    small = theta_sq < _SMALL_ANGLE**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))  # safe for grads
    half = 0.5 * theta
    a_big = torch.sin(theta) / theta
    b_big = 0.5 * (torch.sin(half) / half) ** 2
    a_small = 1 - theta_sq / 6 + theta_sq * theta_sq / 120
    b_small = 0.5 - theta_sq / 24 + theta_sq * theta_sq / 720
    a = torch.where(small, a_small, a_big)[..., None, None]
    b = torch.where(small, b_small, b_big)[..., None, None]
    K = _skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + a * K + b * (K @ K)


def axis_angle_from_matrix(R: Tensor) -> Tensor:
    """Rotation vector ``angle * axis`` with angle in ``[0, pi]``: ``(..., 3, 3)`` -> ``(..., 3)``.

    Goes through the robust quaternion (``w >= 0``): ``angle = 2 atan2(|xyz|, w)``, which is well
    conditioned near 0 and near pi (unlike ``acos((tr - 1) / 2)``). Near 0 the factor
    ``angle / |xyz|`` uses its Taylor series. At exactly pi the sign of the axis is arbitrary.
    """
    q = quat_xyzw_from_matrix(R)
    xyz, w = q[..., :3], q[..., 3]
    s_sq = (xyz * xyz).sum(dim=-1)
    small = s_sq < _SMALL_ANGLE**2  # then w ~ 1 (w >= 0 and |q| = 1)
    s = torch.sqrt(torch.where(small, torch.ones_like(s_sq), s_sq))
    factor_big = 2 * torch.atan2(s, w) / s
    # 2 atan(s/w)/s = (2/w) (1 - (s/w)^2/3 + (s/w)^4/5 - ...)
    w_safe = torch.where(small, w, torch.ones_like(w))
    r = s_sq / (w_safe * w_safe)
    factor_small = (2 / w_safe) * (1 - r / 3 + r * r / 5)
    factor = torch.where(small, factor_small, factor_big)
    return xyz * factor[..., None]


# ----------------------------------------------------------------------------------------------
# Dispatch
# ----------------------------------------------------------------------------------------------


def matrix_from(x: Tensor, encoding: RotationEncoding) -> Tensor:
    """Decode any encoding to a rotation matrix.

    Args:
        x: ``(..., d)`` with ``d = rotation_dim(encoding)``; for ``"matrix"`` either ``(..., 9)``
            (row-major) or ``(..., 3, 3)``.
        encoding: see :data:`RotationEncoding`.

    Returns:
        ``(..., 3, 3)``.
    """
    _check_encoding(encoding)
    if encoding == "quat_xyzw":
        return matrix_from_quat_xyzw(x)
    if encoding == "quat_wxyz":
        return matrix_from_quat_wxyz(x)
    if encoding in ("rot6d", "rot6d_columns"):
        return matrix_from_rot6d(x)
    if encoding == "rot6d_rows":
        # Gram-Schmidt on the two rows gives R^T's first columns; the result is R = (that)^T.
        return matrix_from_rot6d(x).transpose(-1, -2)
    if encoding == "axis_angle":
        return matrix_from_axis_angle(x)
    # "matrix"
    if x.ndim >= 1 and x.shape[-1] == 9:
        return x.reshape(x.shape[:-1] + (3, 3))
    if x.ndim >= 2 and x.shape[-2:] == (3, 3):
        return x
    raise ValueError(f"matrix_from(..., 'matrix'): expected shape (..., 9) or (..., 3, 3), got {tuple(x.shape)}")


def encode_matrix(R: Tensor, encoding: RotationEncoding) -> Tensor:
    """Encode rotation matrices ``(..., 3, 3)`` as ``(..., d)``; ``"matrix"`` returns ``(..., 3, 3)``."""
    _check_encoding(encoding)
    _check_matrix(R, "encode_matrix")
    if encoding == "quat_xyzw":
        return quat_xyzw_from_matrix(R)
    if encoding == "quat_wxyz":
        return quat_wxyz_from_matrix(R)
    if encoding in ("rot6d", "rot6d_columns"):
        return rot6d_from_matrix(R)
    if encoding == "rot6d_rows":
        return rot6d_from_matrix(R.transpose(-1, -2))
    if encoding == "axis_angle":
        return axis_angle_from_matrix(R)
    return R


# ----------------------------------------------------------------------------------------------
# Sampling / constructors
# ----------------------------------------------------------------------------------------------


def random_rotation(
    shape: tuple[int, ...],
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Rotations uniform on SO(3) (Haar), from normalised Gaussian quaternions.

    Returns:
        ``(*shape, 3, 3)``.
    """
    q = torch.randn(tuple(shape) + (4,), generator=generator, dtype=dtype, device=device)
    return matrix_from_quat_xyzw(q)


def yaw_rotation(angle: Tensor) -> Tensor:
    """Rotation about +z by ``angle`` (radians, counter-clockwise): ``(...)`` -> ``(..., 3, 3)``."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(angle.shape + (3, 3))


def random_yaw_rotation(
    shape: tuple[int, ...],
    max_angle: float = math.pi,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Rotations about +z by an angle uniform in ``[-max_angle, max_angle]``.

    Returns:
        ``(*shape, 3, 3)``.
    """
    u = torch.rand(tuple(shape), generator=generator, dtype=dtype, device=device)
    return yaw_rotation((2 * u - 1) * max_angle)
