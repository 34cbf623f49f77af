"""Normalization that commutes with the encoder's symmetry group (DESIGN rule 3).

Each position role — cloud points, end-effector positions, action positions — has its own
isotropic scale, fitted on the training split from a rotation-invariant statistic: the largest
distance ``|p - c|`` of that role's positions from the frame origin ``c`` over the training
windows (times ``1 + margin``). Because the statistic is a Euclidean norm, ``R^T (p - c) / scale``
stays inside ``[-1, 1]`` for every rotation ``R``, so normalization never breaks equivariance and
the head sees each role at a resolution sized to the role (1 cm of action error is ~1 cm / the
action reach, not 1 cm / the whole workspace).

Two position modes, the same rule in both, so an ablation compares encoders, not scales:

- ``"centroid"`` (equivariant encoders): positions arrive in the canonical frame, centred on the
  cloud centroid of the reference step; the centre is 0 and ``c`` is that centroid per window.
- ``"dataset"`` (DP3's identity frame): positions are world-frame; the centre is fixed to the
  training clouds' bounding-box centre, and ``c`` is that centre.

Rotations travel as 6D (the first two columns of the matrix) and are left untouched. Grippers
are min–max scaled to [-1, 1]; they are invariant. All statistics live in buffers, so a
checkpoint is self-contained.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from equiform.errors import DatasetError

PositionMode = Literal["centroid", "dataset"]
POSITION_ROLES = ("points", "eef", "action")
_EPS = 1e-6


class Normalizer(nn.Module):
    """Fitted statistics for ``A`` arms, state gripper width ``G``, action gripper width ``Ga``."""

    def __init__(self, num_arms: int, state_gripper_dim: int, action_gripper_dim: int) -> None:
        super().__init__()
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        self.register_buffer("pos_center", torch.zeros(3))
        for role in POSITION_ROLES:
            self.register_buffer(f"{role}_scale", torch.ones(()))
        self.register_buffer("state_gripper_low", -torch.ones(num_arms, state_gripper_dim))
        self.register_buffer("state_gripper_high", torch.ones(num_arms, state_gripper_dim))
        self.register_buffer("action_gripper_low", -torch.ones(num_arms, action_gripper_dim))
        self.register_buffer("action_gripper_high", torch.ones(num_arms, action_gripper_dim))

    @torch.no_grad()
    def fit(
        self,
        points: torch.Tensor,
        eef_pos: torch.Tensor,
        action_pos: torch.Tensor,
        origins: torch.Tensor | None,
        state_gripper: torch.Tensor,
        action_gripper: torch.Tensor,
        mode: PositionMode,
        margin: float = 0.05,
    ) -> None:
        """Fit from world-frame samples of ``F`` training windows.

        Args:
            points: ``(F, K, 3)`` the (denoised) cloud points each window's encoder sees.
            eef_pos: ``(F, K', 3)`` end-effector positions of each window's observation steps.
            action_pos: ``(F, K'', 3)`` action positions of each window's horizon.
            origins: ``(F, 3)`` each window's frame origin (``"centroid"`` mode: the reference
                cloud's centroid); ignored in ``"dataset"`` mode.
            state_gripper: ``(T, A, G)`` gripper states; ``action_gripper``: ``(T', A, Ga)``.
            mode: see the module docstring.
            margin: each scale is the largest observed distance times ``1 + margin`` (room for
                unseen frames; the DDIM head clips its samples to [-1, 1]).
        """
        if mode not in ("centroid", "dataset"):
            raise ValueError(f"normalizer: unknown position mode {mode!r}; expected 'centroid' or 'dataset'")
        if points.numel() == 0:
            raise DatasetError("normalizer: no position samples to fit on (empty training split?)")
        points, eef_pos, action_pos = (x.double() for x in (points, eef_pos, action_pos))
        if mode == "dataset":
            flat = points.reshape(-1, 3)
            center = (flat.amin(0) + flat.amax(0)) / 2
            origin = center.expand(points.shape[0], 3)
        else:
            if origins is None or origins.shape != (points.shape[0], 3):
                raise ValueError(f"normalizer: centroid mode needs origins (F, 3) = ({points.shape[0]}, 3), got "
                                 f"{None if origins is None else tuple(origins.shape)}")
            center = torch.zeros(3, dtype=torch.float64)
            origin = origins.double()
        for role, x in zip(POSITION_ROLES, (points, eef_pos, action_pos)):
            scale = torch.linalg.vector_norm(x - origin[:, None], dim=-1).amax() * (1.0 + margin)
            self._check_finite(f"{role}_scale", scale)
            getattr(self, f"{role}_scale").copy_(scale.clamp_min(_EPS))
        self._check_finite("pos_center", center)
        self.pos_center.copy_(center)
        for name, x in (("state_gripper", state_gripper), ("action_gripper", action_gripper)):
            lo, hi = getattr(self, f"{name}_low"), getattr(self, f"{name}_high")
            if x.shape[1:] != lo.shape:
                raise ValueError(f"normalizer: {name} samples have per-step shape {tuple(x.shape[1:])}, expected {tuple(lo.shape)}")
            x_lo, x_hi = x.amin(0), x.amax(0)
            self._check_finite(f"{name}_low", x_lo)
            self._check_finite(f"{name}_high", x_hi)
            lo.copy_(x_lo)
            hi.copy_(x_hi)
        self.fitted.fill_(True)

    @staticmethod
    def _check_finite(name: str, value: torch.Tensor) -> None:
        if not bool(torch.isfinite(value).all()):
            raise DatasetError(
                f"normalizer: statistic {name} = {value.tolist()} is not finite: the training data holds NaN/inf "
                "(set data.validate_finite=true to find the key, episode and step)"
            )

    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise RuntimeError("the policy's normalizer is not fitted: train it (equiform fit) or load a checkpoint")

    def _normalize(self, x: torch.Tensor, role: str) -> torch.Tensor:
        self._require_fitted()
        return (x - self.pos_center.to(x.dtype)) / getattr(self, f"{role}_scale").to(x.dtype)

    def normalize_points(self, x: torch.Tensor) -> torch.Tensor:
        """Cloud points ``(..., 3)``, metres in the encoder frame → normalized units."""
        return self._normalize(x, "points")

    def normalize_eef(self, x: torch.Tensor) -> torch.Tensor:
        """End-effector positions ``(..., 3)``, metres in the encoder frame → normalized units."""
        return self._normalize(x, "eef")

    def normalize_action_position(self, x: torch.Tensor) -> torch.Tensor:
        """Action positions ``(..., 3)``, metres in the encoder frame → normalized units."""
        return self._normalize(x, "action")

    def unnormalize_action_position(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.action_scale.to(x.dtype) + self.pos_center.to(x.dtype)

    @staticmethod
    def _span_and_low(lo: torch.Tensor, hi: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-channel span and lower end; a constant channel gets span 1 centred on its value (maps to 0)."""
        lo, hi = lo.to(dtype), hi.to(dtype)
        span = hi - lo
        ok = span > _EPS
        safe = torch.where(ok, span, torch.ones_like(span))
        return safe, torch.where(ok, lo, lo - safe / 2)

    def _minmax(self, x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        span, low = self._span_and_low(lo, hi, x.dtype)
        return 2 * (x - low) / span - 1

    def _unminmax(self, x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        span, low = self._span_and_low(lo, hi, x.dtype)
        return (x + 1) / 2 * span + low

    def normalize_state_gripper(self, g: torch.Tensor) -> torch.Tensor:
        """``(..., A, G)``."""
        self._require_fitted()
        return self._minmax(g, self.state_gripper_low, self.state_gripper_high)

    def normalize_action_gripper(self, g: torch.Tensor) -> torch.Tensor:
        """``(..., A, Ga)``."""
        self._require_fitted()
        return self._minmax(g, self.action_gripper_low, self.action_gripper_high)

    def unnormalize_action_gripper(self, g: torch.Tensor) -> torch.Tensor:
        return self._unminmax(g, self.action_gripper_low, self.action_gripper_high)
