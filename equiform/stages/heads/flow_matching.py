"""Flow-matching action head (Lipman et al. 2023; rectified flow, Liu et al. 2023)."""

from __future__ import annotations

from typing import Literal

import torch

from equiform.stages.heads.base import ActionHead, LossType
from equiform.stages.unet import ConditionalUnet1D

Integrator = Literal["euler", "midpoint"]
FlowPrediction = Literal["velocity", "sample"]


class FlowMatchingHead(ActionHead):
    """Velocity-field head on the linear (rectified-flow) probability path.

    Time runs from ``t = 0`` (noise ``x_0 ~ N(0, I)``) to ``t = 1`` (data ``x_1``):
    ``x_t = (1 - t) x_0 + t x_1``, whose velocity is ``x_1 - x_0``. Training regresses the network
    output at ``(x_t, t)``, ``t ~ U[0, 1)``, onto that velocity. Sampling integrates
    ``dx/dt = v(x, t)`` from ``t = 0`` to ``1`` in ``num_inference_steps`` equal steps, drawing only
    the initial noise from the generator (the sampler is deterministic after that).

    ``prediction_type="sample"`` has the network predict the data end ``x̂_1`` instead (the
    parametrization of the DDIM head's ``"sample"``): training regresses ``x̂_1`` onto ``x_1``, and
    the sampler follows the straight path through ``x_t`` and ``x̂_1``, velocity
    ``(x̂_1 - x_t) / (1 - t)``, with ``x̂_1`` clamped to ``[-1, 1]`` at every step under
    ``clip_sample`` (as DDIM clamps its ``x̂_0``), so no step can leave the action range; the last
    Euler step lands on ``x̂_1`` itself.

    The network is fed ``t · time_scale``: the U-Net's sinusoidal step embedding was made for
    integer steps ``0 … T-1`` (its fastest frequency is 1 rad per unit), so ``t ∈ [0, 1]`` unscaled
    would barely move it. ``time_scale = 100`` gives the same input range as the 100-step diffusion heads.

    Args:
        noise_net: the ``ConditionalUnet1D`` that predicts the velocity from ``(x_t, t · time_scale, cond)``.
        num_inference_steps: integration steps (1 = one-step sampling); network calls per chunk are
            ``num_inference_steps`` for Euler and ``2 · num_inference_steps`` for midpoint.
        integrator: ``"euler"`` or ``"midpoint"`` (second order: the velocity at the half step).
        time_scale: factor applied to ``t`` before the network's time embedding.
        clip_sample: clamp the final sample to ``[-1, 1]`` (the normalized action range); on by
            default for parity with the diffusion heads, which clamp their ``x_0`` estimate.
        loss_type: ``"mse"`` (default) or ``"l1"``. MSE is the default here because the sampler needs
            the conditional *mean* velocity ``E[x_1 - x_0 | x_t]``, which MSE estimates; L1 estimates
            the conditional median, a different field where the velocity distribution is skewed.
        prediction_type: ``"velocity"`` (default) or ``"sample"`` (see above).
    """

    def __init__(
        self,
        noise_net: ConditionalUnet1D,
        num_inference_steps: int = 10,
        integrator: Integrator = "euler",
        time_scale: float = 100.0,
        clip_sample: bool = True,
        loss_type: LossType = "mse",
        prediction_type: FlowPrediction = "velocity",
    ) -> None:
        super().__init__(noise_net, loss_type)
        if prediction_type not in ("velocity", "sample"):
            raise ValueError(f"unknown prediction_type {prediction_type!r}; expected 'velocity' or 'sample'")
        if num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {num_inference_steps}")
        if integrator not in ("euler", "midpoint"):
            raise ValueError(f"unknown integrator {integrator!r}; expected 'euler' or 'midpoint'")
        if time_scale <= 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.num_inference_steps = num_inference_steps
        self.integrator = integrator
        self.time_scale = time_scale
        self.clip_sample = clip_sample
        self.prediction_type = prediction_type

    def network(self, x: torch.Tensor, t: torch.Tensor | float, cond: torch.Tensor) -> torch.Tensor:
        """The network's output at ``x (B, H, D)`` and time ``t`` (``(B,)`` or a float in ``[0, 1]``):
        the velocity or ``x̂_1``, as ``prediction_type`` says."""
        if not isinstance(t, torch.Tensor):
            t = torch.full((x.shape[0],), t, device=x.device, dtype=torch.float32)
        return self.noise_net(x, t * self.time_scale, cond)

    def velocity(self, x: torch.Tensor, t: float, cond: torch.Tensor) -> torch.Tensor:
        """The sampler's velocity at ``x (B, H, D)`` and time ``t in [0, 1)``."""
        out = self.network(x, t, cond)
        if self.prediction_type == "velocity":
            return out
        x1 = out.clamp(-1, 1) if self.clip_sample else out
        return (x1 - x) / (1.0 - t)

    def loss(self, actions: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Flow-matching loss for normalized actions ``(B, H, D)`` and condition ``(B, C)``; a scalar."""
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0], device=actions.device)
        tb = t.to(actions.dtype).view(-1, *([1] * (actions.dim() - 1)))
        x_t = (1 - tb) * noise + tb * actions
        target = actions - noise if self.prediction_type == "velocity" else actions
        return self.regression_loss(self.network(x_t, t, cond), target)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Condition ``(B, C)`` → normalized action chunk ``(B, H, D)``."""
        x = self.initial_noise(cond, generator)
        cond = self.sampling_condition(cond)
        dt = 1.0 / self.num_inference_steps
        for i in range(self.num_inference_steps):
            t = i * dt
            v = self.velocity(x, t, cond)
            if self.integrator == "midpoint":
                v = self.velocity(x + 0.5 * dt * v, t + 0.5 * dt, cond)
            x = x + dt * v
        return x.clamp(-1, 1) if self.clip_sample else x
