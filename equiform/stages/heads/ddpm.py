"""DDPM action head (Ho et al. 2020): ancestral sampling over every training step."""

from __future__ import annotations

import torch

from equiform.stages.heads.base import LossType, standard_normal
from equiform.stages.heads.diffusion import DiffusionHead, PredictionType
from equiform.stages.heads.schedules import BetaSchedule
from equiform.stages.unet import ConditionalUnet1D


class DDPMHead(DiffusionHead):
    """Diffusion head sampled with DDPM's ancestral sampler (``T`` network calls per chunk).

    Training is :class:`DiffusionHead`'s (identical to :class:`DDIMHead`'s). Sampling, for
    ``t = T-1, …, 0``, draws from the posterior ``q(x_{t-1} | x_t, x_0)`` at the network's ``x_0``
    estimate:

        mean = sqrt(ab_{t-1}) beta_t / (1 - ab_t) · x_0  +  sqrt(alpha_t) (1 - ab_{t-1}) / (1 - ab_t) · x_t
        var  = (1 - ab_{t-1}) / (1 - ab_t) · beta_t            (the "fixed small" posterior variance)

    with ``ab_{-1} = 1``, so the last step has variance 0 and returns the ``x_0`` estimate without a
    noise draw. This variance is the one DDIM's ``eta = 1`` uses, so :class:`DDIMHead` with
    ``eta = 1``, ``num_inference_steps = T`` and ``set_alpha_to_one`` gives the same chunks for the
    same generator (DDPM's other textbook choice, ``var = beta_t``, would break that parity).

    Args: see :class:`DiffusionHead`.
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
        super().__init__(noise_net, num_train_timesteps, beta_schedule, prediction_type, clip_sample, loss_type)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Condition ``(B, C)`` → normalized action chunk ``(B, H, D)``."""
        x = self.initial_noise(cond, generator)
        cond = self.sampling_condition(cond)
        for t in reversed(range(self.num_train_timesteps)):
            x0, _ = self.predict_x0_eps(x, t, cond)
            beta = self.betas_list[t]
            ab = self.alphas_cumprod_list[t]
            ab_prev = self.alphas_cumprod_list[t - 1] if t > 0 else 1.0
            x0_coef = ab_prev**0.5 * beta / (1 - ab)
            xt_coef = (1 - beta) ** 0.5 * (1 - ab_prev) / (1 - ab)
            x = x0_coef * x0 + xt_coef * x
            variance = (1 - ab_prev) / (1 - ab) * beta
            if variance > 0:
                x = x + variance**0.5 * standard_normal(x.shape, x, generator)
        return x
