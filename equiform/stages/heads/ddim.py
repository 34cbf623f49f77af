"""DDIM action head (Song et al.): DDPM training, few-step deterministic or stochastic sampling."""

from __future__ import annotations

from typing import Literal

import torch

from equiform.stages.heads.base import ActionHead, LossType
from equiform.stages.heads.schedules import BetaSchedule, betas_for
from equiform.stages.unet import ConditionalUnet1D

PredictionType = Literal["epsilon", "sample"]


class DDIMHead(ActionHead):
    """Diffusion head sampled with DDIM.

    Training: ``x_t = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps`` for ``t`` uniform in ``[0, T)``; the
    network predicts ``x_0`` (``"sample"``, the authors' choice) or ``eps``.
    Sampling: ``num_inference_steps`` evenly spaced steps (``t = (n-1)·T/n, …, 0``), ``eta = 0``
    deterministic; the final step goes to ``alpha_bar = 1`` when ``set_alpha_to_one``.
    """

    def __init__(
        self,
        noise_net: ConditionalUnet1D,
        num_train_timesteps: int = 100,
        beta_schedule: BetaSchedule = "squaredcos_cap_v2",
        prediction_type: PredictionType = "sample",
        num_inference_steps: int = 10,
        eta: float = 0.0,
        clip_sample: bool = True,
        set_alpha_to_one: bool = True,
        loss_type: LossType = "l1",
    ) -> None:
        super().__init__(noise_net, loss_type)
        if not 1 <= num_inference_steps <= num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, num_train_timesteps={num_train_timesteps}], got {num_inference_steps}"
            )
        if prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"unknown prediction_type {prediction_type!r}; expected 'epsilon' or 'sample'")
        self.num_train_timesteps = num_train_timesteps
        self.prediction_type = prediction_type
        self.num_inference_steps = num_inference_steps
        self.eta = eta
        self.clip_sample = clip_sample
        betas = betas_for(beta_schedule, num_train_timesteps)
        self.register_buffer("alphas_cumprod", torch.cumprod(1 - betas, 0), persistent=False)
        self.final_alpha_cumprod = 1.0 if set_alpha_to_one else float(self.alphas_cumprod[0])

    def _alpha_bar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return self.alphas_cumprod.to(like.device)[t].to(like.dtype).view(-1, *([1] * (like.dim() - 1)))

    def loss(self, actions: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        b = actions.shape[0]
        t = torch.randint(0, self.num_train_timesteps, (b,), device=actions.device)
        noise = torch.randn_like(actions)
        ab = self._alpha_bar(t, actions)
        noisy = ab.sqrt() * actions + (1 - ab).sqrt() * noise
        pred = self.noise_net(noisy, t, cond)
        return self.regression_loss(pred, actions if self.prediction_type == "sample" else noise)

    def timesteps(self) -> list[int]:
        ratio = self.num_train_timesteps // self.num_inference_steps
        return [i * ratio for i in reversed(range(self.num_inference_steps))]

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        x = self.initial_noise(cond, generator)
        ratio = self.num_train_timesteps // self.num_inference_steps
        ab_all = self.alphas_cumprod.to(device=x.device)
        for t in self.timesteps():
            ab = ab_all[t].to(x.dtype)
            ab_prev = ab_all[t - ratio].to(x.dtype) if t - ratio >= 0 else torch.tensor(self.final_alpha_cumprod, dtype=x.dtype, device=x.device)
            out = self.noise_net(x, torch.full((x.shape[0],), t, device=x.device, dtype=torch.long), cond)
            if self.prediction_type == "sample":
                x0 = out
                eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
            else:
                eps = out
                x0 = (x - (1 - ab).sqrt() * eps) / ab.sqrt()
            if self.clip_sample:
                x0 = x0.clamp(-1, 1)
                eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
            sigma = self.eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp_min(0).sqrt()
            x = ab_prev.sqrt() * x0 + (1 - ab_prev - sigma**2).clamp_min(0).sqrt() * eps
            if self.eta > 0:
                z = torch.randn(x.shape, generator=generator, device=generator.device if generator is not None else x.device, dtype=x.dtype)
                x = x + sigma * z.to(x.device)
        return x
