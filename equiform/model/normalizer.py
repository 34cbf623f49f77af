"""Normalization that commutes with the encoder's symmetry group.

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

import torch
from torch import nn

from equiform.errors import DatasetError
from equiform.stages.encoders import PositionMode

POSITION_ROLES = ("points", "eef", "action")
_EPS = 1e-6
# Which samples each statistic comes from, for the message of a refused (non-finite) fit.
_SOURCES = {
    "pos_center": "the (denoised) point clouds",
    "points_scale": "the (denoised) point clouds",
    "eef_scale": "the end-effector positions (and the clouds' centroids)",
    "action_scale": "the action positions (and the clouds' centroids)",
    "state_gripper_low": "the gripper state",
    "state_gripper_high": "the gripper state",
    "action_gripper_low": "the action's gripper channels",
    "action_gripper_high": "the action's gripper channels",
}


def _describe(value: torch.Tensor) -> str:
    """``"value nan"`` for a scalar; the counts of NaN and inf entries otherwise."""
    if value.numel() == 1:
        return f"value {float(value):g}"
    return f"{int(torch.isnan(value).sum())} NaN and {int(torch.isinf(value).sum())} inf of {value.numel()} entries"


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
        every_frame: dict[str, torch.Tensor] | None = None,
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
                frames outside the sampled windows; the DDIM head clips its samples to [-1, 1]).
            every_frame: samples of every training frame that must be finite although the scales
                come from sampled windows (``{"eef_pos": (T, A, 3), ...}``); named in a refusal.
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
        stats: dict[str, torch.Tensor] = {"pos_center": center}
        for role, x in zip(POSITION_ROLES, (points, eef_pos, action_pos)):
            scale = torch.linalg.vector_norm(x - origin[:, None], dim=-1).amax() * (1.0 + margin)
            stats[f"{role}_scale"] = scale if not bool(torch.isfinite(scale)) else scale.clamp_min(_EPS)
        for name, x in (("state_gripper", state_gripper), ("action_gripper", action_gripper)):
            expected = tuple(getattr(self, f"{name}_low").shape)
            if tuple(x.shape[1:]) != expected:
                raise ValueError(f"normalizer: {name} samples have per-step shape {tuple(x.shape[1:])}, expected {expected}")
            if x.shape[0] == 0:
                raise ValueError(f"normalizer: no {name} samples to fit on (empty training split?)")
            stats[f"{name}_low"], stats[f"{name}_high"] = x.amin(0), x.amax(0)
        # Checked before any buffer is written: a refused fit leaves the normalizer as it was.
        for name, value in (every_frame or {}).items():
            if not bool(torch.isfinite(value).all()):
                raise DatasetError(
                    f"normalizer: the training frames' {name} hold NaN or inf ({_describe(value)}). Locate the bad rows "
                    "with --data.validate_finite=true (names key, episode and step), then fix or drop that episode"
                )
        for name, value in stats.items():
            if not bool(torch.isfinite(value).all()):
                raise DatasetError(
                    f"normalizer: statistic {name} is not finite ({_describe(value)}); the training samples "
                    f"it is computed from hold NaN or inf ({_SOURCES[name]}). Locate the bad rows with "
                    "--data.validate_finite=true (names key, episode and step), then fix or drop that episode"
                )
        for name, value in stats.items():
            getattr(self, name).copy_(value)
        self.fitted.fill_(True)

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
