"""What the DDPM and DDIM heads share: the forward process, the training loss, the ``x0``/``eps`` estimate.

Both heads train identically (so a network trained with one samples with the other); they differ
only in the reverse update. Conventions common to both:

* ``t`` is an integer step in ``[0, T)``; ``x_t = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps`` with
  ``ab_t = alphas_cumprod[t]`` and ``ab_{-1} = 1`` (the clean sample).
* The network is fed the integer ``t`` (its sinusoidal embedding resolves ``0 … T-1``).
* With ``clip_sample`` the ``x_0`` estimate is clamped to ``[-1, 1]`` (actions are normalized to
  that range). DDPM recomputes ``eps`` from the clamped ``x_0``; DDIM does so only with
  ``use_clipped_model_output=True`` (the authors' sampler, diffusers' default ``False``, keeps the
  network's unclipped ``eps``).
* Noise order for a fixed ``generator``: the initial ``x_T`` draw, then one ``(B, H, D)`` draw
  for each step whose noise standard deviation is > 0, and none for steps where it is 0 (the last
  DDPM step; every DDIM step with ``eta = 0``; the last DDIM step with ``set_alpha_to_one``).
  This is what makes DDIM with ``eta = 1`` over all ``T`` steps reproduce DDPM draw for draw.
"""

from __future__ import annotations

from typing import Literal

import torch

from equiform.stages.heads.base import ActionHead, LossType
from equiform.stages.heads.schedules import BetaSchedule, betas_for
from equiform.stages.unet import ConditionalUnet1D

PredictionType = Literal["epsilon", "sample"]


class DiffusionHead(ActionHead):
    """Base of the discrete-time diffusion heads (DDPM, DDIM); subclasses implement ``sample``.

    Args:
        noise_net: the ``ConditionalUnet1D`` that predicts ``x_0`` or ``eps`` from ``(x_t, t, cond)``.
        num_train_timesteps: ``T``, the number of diffusion steps.
        beta_schedule: ``"linear"`` (DDPM, 1e-4 … 2e-2) or ``"squaredcos_cap_v2"`` (cosine).
        prediction_type: the network's target, ``"sample"`` (``x_0``, the authors' choice) or ``"epsilon"``.
        clip_sample: clamp the ``x_0`` estimate to ``[-1, 1]`` while sampling.
        loss_type: ``"l1"`` (the authors') or ``"mse"`` between prediction and target.
    """

    def __init__(
        self,
        noise_net: ConditionalUnet1D,
        num_train_timesteps: int = 100,
        beta_schedule: BetaSchedule = "squaredcos_cap_v2",
        prediction_type: PredictionType = "sample",
        clip_sample: bool = True,
        loss_type: LossType = "l1",
    ) -> None:
        super().__init__(noise_net, loss_type)
        if num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
        if prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"unknown prediction_type {prediction_type!r}; expected 'epsilon' or 'sample'")
        self.num_train_timesteps = num_train_timesteps
        self.beta_schedule = beta_schedule
        self.prediction_type = prediction_type
        self.clip_sample = clip_sample
        betas = betas_for(beta_schedule, num_train_timesteps)
        alphas_cumprod = torch.cumprod(1 - betas, 0)
        # float64 buffer for training (indexed by a batch of random steps on the model's device);
        # not persistent because it follows from the config.
        self.register_buffer("alphas_cumprod", alphas_cumprod, persistent=False)
        # the samplers walk the steps one at a time: Python floats avoid a device sync per step
        self.betas_list: list[float] = betas.tolist()
        self.alphas_cumprod_list: list[float] = alphas_cumprod.tolist()

    def _alpha_bar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``ab_t`` for steps ``t (B,)``, shaped ``(B, 1, 1)`` to broadcast over ``like (B, H, D)``."""
        return self.alphas_cumprod.to(like.device)[t].to(like.dtype).view(-1, *([1] * (like.dim() - 1)))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The forward process: clean ``x0 (B, H, D)``, ``noise (B, H, D)``, steps ``t (B,)`` → ``x_t``."""
        ab = self._alpha_bar(t, x0)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def loss(self, actions: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Denoising loss for normalized actions ``(B, H, D)`` and condition ``(B, C)``; a scalar."""
        t = torch.randint(0, self.num_train_timesteps, (actions.shape[0],), device=actions.device)
        noise = torch.randn_like(actions)
        pred = self.noise_net(self.add_noise(actions, noise, t), t, cond)
        return self.regression_loss(pred, actions if self.prediction_type == "sample" else noise)

    def predict_x0_eps(self, x: torch.Tensor, t: int, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One network call at step ``t``: ``x_t (B, H, D)`` → the ``(x_0, eps)`` estimates, each ``(B, H, D)``.

        Whichever of the two the network predicts, the other follows from
        ``x_t = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps``; with ``clip_sample`` ``x_0`` is clamped and
        ``eps`` recomputed so the pair stays consistent with ``x_t``.
        """
        ab = self.alphas_cumprod_list[t]
        steps = torch.full((x.shape[0],), t, device=x.device, dtype=torch.long)
        out = self.noise_net(x, steps, cond)
        if self.prediction_type == "sample":
            x0 = out
        else:
            x0 = (x - (1 - ab) ** 0.5 * out) / ab**0.5
        if self.clip_sample:
            x0 = x0.clamp(-1, 1)
        if self.prediction_type == "epsilon" and not self.clip_sample:
            return x0, out
        return x0, (x - ab**0.5 * x0) / (1 - ab) ** 0.5
