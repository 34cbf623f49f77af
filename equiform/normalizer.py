"""Normalization that commutes with the encoder's symmetry group (DESIGN rule 3).

Positions (points, end-effector positions, action positions) share one centre and one isotropic
scale, so a rotation of the canonical frame commutes with normalization. Rotations travel as 6D
(the first two columns of the matrix) and are left untouched. Grippers are min–max scaled to
[-1, 1]; they are invariant quantities.

Two position modes, chosen by the encoder's frame:

- ``"centroid"`` (equivariant encoders): inputs arrive already centred on the cloud centroid, so
  the centre is 0 and only the scale is fitted. The scale is the diagonal of the training data's
  bounding box, which bounds ``|R^T (p - c)|`` for every position ``p`` and centroid ``c`` in the
  box and every rotation ``R`` — normalized positions stay in [-1, 1] under any frame.
- ``"dataset"`` (DP3's identity frame): the centre is fixed to the bounding-box centre of the
  training data and the scale is its largest half-extent, so the baseline stays as sensitive to
  translation as the original.

All statistics live in buffers, so a checkpoint is self-contained.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from equiform.errors import DatasetError

PositionMode = Literal["centroid", "dataset"]
_EPS = 1e-6
# Which samples each statistic comes from, for the message of a refused (non-finite) fit.
_SOURCES = {
    "pos_center": "point clouds, end-effector positions and action positions",
    "pos_scale": "point clouds, end-effector positions and action positions",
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
        self.register_buffer("pos_scale", torch.ones(()))
        self.register_buffer("state_gripper_low", -torch.ones(num_arms, state_gripper_dim))
        self.register_buffer("state_gripper_high", torch.ones(num_arms, state_gripper_dim))
        self.register_buffer("action_gripper_low", -torch.ones(num_arms, action_gripper_dim))
        self.register_buffer("action_gripper_high", torch.ones(num_arms, action_gripper_dim))

    @torch.no_grad()
    def fit(
        self,
        positions: torch.Tensor,
        state_gripper: torch.Tensor,
        action_gripper: torch.Tensor,
        mode: PositionMode,
    ) -> None:
        """Fit from world-frame samples of the training split.

        Args:
            positions: ``(K, 3)`` every position sample (cloud points, eef and action positions).
            state_gripper: ``(K', A, G)`` gripper states.
            action_gripper: ``(K'', A, Ga)`` gripper actions.
            mode: see the module docstring.
        """
        positions = positions.reshape(-1, 3).double()
        if positions.numel() == 0:
            raise ValueError("normalizer: no position samples to fit on (empty training split?)")
        low, high = positions.amin(0), positions.amax(0)
        if mode == "dataset":
            center = (low + high) / 2
            scale = ((high - low) / 2).amax()
        elif mode == "centroid":
            center = torch.zeros(3, dtype=torch.float64)
            scale = torch.linalg.vector_norm(high - low)
        else:
            raise ValueError(f"normalizer: unknown position mode {mode!r}; expected 'centroid' or 'dataset'")
        stats: dict[str, torch.Tensor] = {"pos_center": center, "pos_scale": scale.clamp_min(_EPS)}
        for name, x in (("state_gripper", state_gripper), ("action_gripper", action_gripper)):
            expected = tuple(getattr(self, f"{name}_low").shape)
            if tuple(x.shape[1:]) != expected:
                raise ValueError(f"normalizer: {name} samples have per-step shape {tuple(x.shape[1:])}, expected {expected}")
            if x.shape[0] == 0:
                raise ValueError(f"normalizer: no {name} samples to fit on (empty training split?)")
            stats[f"{name}_low"], stats[f"{name}_high"] = x.amin(0), x.amax(0)
        # Checked before any buffer is written: a refused fit leaves the normalizer as it was.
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

    def normalize_position(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` metres in the encoder frame → normalized units."""
        self._require_fitted()
        return (x - self.pos_center.to(x.dtype)) / self.pos_scale.to(x.dtype)

    def unnormalize_position(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.pos_scale.to(x.dtype) + self.pos_center.to(x.dtype)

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
