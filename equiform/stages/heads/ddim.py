"""DDIM action head (Song et al. 2021): DDPM training, few-step deterministic or stochastic sampling."""

from __future__ import annotations

import torch

from equiform.stages.heads.base import LossType, standard_normal
from equiform.stages.heads.diffusion import DiffusionHead, PredictionType
from equiform.stages.heads.schedules import BetaSchedule
from equiform.stages.unet import ConditionalUnet1D


class DDIMHead(DiffusionHead):
    """Diffusion head sampled with DDIM.

    Training is :class:`DiffusionHead`'s: ``x_t = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps`` for ``t``
    uniform in ``[0, T)``; the network predicts ``x_0`` (``"sample"``, the authors' choice) or ``eps``.

    Sampling visits ``num_inference_steps = n`` evenly spaced steps ``t = (n-1)·k, …, k, 0`` with
    ``k = T // n``; from ``t`` to ``s = t - k`` (``ab_s`` = ``final_alpha_cumprod`` below 0):

        sigma = eta · sqrt((1 - ab_s) / (1 - ab_t) · (1 - ab_t / ab_s))
        x_s   = sqrt(ab_s) x_0 + sqrt(1 - ab_s - sigma²) eps + sigma z

    ``eta = 0`` is deterministic (no draws after the initial noise); ``eta = 1`` with ``n = T`` is
    DDPM's ancestral sampler (``sigma² = (1 - ab_{t-1}) / (1 - ab_t) · beta_t``). ``z`` is drawn
    only on steps with ``sigma > 0``, the same rule :class:`DDPMHead` follows.

    With ``clip_sample`` the ``x_0`` above is the clamped estimate. Which ``eps`` goes with it is
    ``use_clipped_model_output``: ``False`` (default, the authors' sampler: diffusers'
    ``DDIMScheduler.step`` with ``use_clipped_model_output=False``) keeps the ``eps`` of the
    *unclipped* estimate, i.e. the network's own ``eps`` (or ``(x_t - sqrt(ab_t) x̂_0) / sqrt(1 - ab_t)``
    from its unclipped ``x̂_0``); ``True`` recomputes ``eps`` from the clamped ``x_0``, which keeps
    ``(x_0, eps)`` consistent with ``x_t`` and makes ``eta = 1`` over all ``T`` steps equal to
    :class:`DDPMHead` also when clipping is active.

    Args:
        num_inference_steps: network calls per chunk, in ``[1, num_train_timesteps]``.
        eta: ``>= 0``; scales the per-step noise (0: DDIM, 1: DDPM-like).
        set_alpha_to_one: the last step goes to ``ab = 1`` (the clean sample) rather than to ``ab_0``.
        use_clipped_model_output: recompute ``eps`` from the clamped ``x_0`` (see above); only
            matters with ``clip_sample``.
        others: see :class:`DiffusionHead`.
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
        use_clipped_model_output: bool = False,
    ) -> None:
        super().__init__(noise_net, num_train_timesteps, beta_schedule, prediction_type, clip_sample, loss_type)
        if not 1 <= num_inference_steps <= num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, num_train_timesteps={num_train_timesteps}], got {num_inference_steps}"
            )
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        self.num_inference_steps = num_inference_steps
        self.eta = eta
        self.set_alpha_to_one = set_alpha_to_one
        self.use_clipped_model_output = use_clipped_model_output
        self.final_alpha_cumprod = 1.0 if set_alpha_to_one else self.alphas_cumprod_list[0]

    def timesteps(self) -> list[int]:
        """The visited steps, descending: ``[(n-1)·k, …, k, 0]`` with ``k = T // n``."""
        ratio = self.num_train_timesteps // self.num_inference_steps
        return [i * ratio for i in reversed(range(self.num_inference_steps))]

    def step_estimates(self, x: torch.Tensor, t: int, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One network call: ``x_t (B, H, D)`` → the ``(x_0, eps)`` pair the DDIM update uses at step ``t``.

        ``x_0`` is clamped when ``clip_sample``; ``eps`` is that of the clamped ``x_0`` only with
        ``use_clipped_model_output`` (otherwise that of the network's unclipped estimate).
        """
        if self.use_clipped_model_output or not self.clip_sample:
            return self.predict_x0_eps(x, t, cond)
        ab = self.alphas_cumprod_list[t]
        out = self.noise_net(x, torch.full((x.shape[0],), t, device=x.device, dtype=torch.long), cond)
        if self.prediction_type == "sample":
            x0, eps = out, (x - ab**0.5 * out) / (1 - ab) ** 0.5
        else:
            x0, eps = (x - (1 - ab) ** 0.5 * out) / ab**0.5, out
        return x0.clamp(-1, 1), eps

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Condition ``(B, C)`` → normalized action chunk ``(B, H, D)``."""
        x = self.initial_noise(cond, generator)
        cond = self.sampling_condition(cond)
        ratio = self.num_train_timesteps // self.num_inference_steps
        for t in self.timesteps():
            x0, eps = self.step_estimates(x, t, cond)
            ab = self.alphas_cumprod_list[t]
            ab_prev = self.alphas_cumprod_list[t - ratio] if t - ratio >= 0 else self.final_alpha_cumprod
            sigma = self.eta * max(0.0, (1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)) ** 0.5
            x = ab_prev**0.5 * x0 + max(0.0, 1 - ab_prev - sigma**2) ** 0.5 * eps
            if sigma > 0:
                x = x + sigma * standard_normal(x.shape, x, generator)
        return x
