"""The interface every action head implements."""

from __future__ import annotations

from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from equiform.stages.unet import ConditionalUnet1D

LossType = Literal["l1", "mse"]


def standard_normal(shape: tuple[int, ...], like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard normal noise of ``shape`` with ``like``'s dtype and device, drawn from ``generator``.

    The draw happens on the generator's device (a CPU generator can drive a GPU policy and give the
    same numbers as on CPU), then moves to ``like``'s device. ``generator=None`` uses torch's global RNG.
    """
    gen_device = generator.device if generator is not None else like.device
    return torch.randn(shape, generator=generator, device=gen_device, dtype=like.dtype).to(like.device)


class ActionHead(nn.Module):
    """A generative model of normalized action chunks ``(B, H, D)`` given a condition ``(B, C)``.

    ``loss(actions, cond)`` is the training objective; ``sample(cond, generator)`` draws a chunk.
    All randomness in ``sample`` comes from ``generator``, so a fixed seed gives identical actions.
    Every sampler draws :meth:`initial_noise` first; the stochastic ones then draw one
    :func:`standard_normal` tensor per step that adds noise (see :mod:`equiform.stages.heads.diffusion`).
    The noise network is a constructor argument, so every head runs on the same ``ConditionalUnet1D``.
    """

    def __init__(self, noise_net: ConditionalUnet1D, loss_type: LossType = "l1") -> None:
        super().__init__()
        if loss_type not in ("l1", "mse"):
            raise ValueError(f"unknown loss_type {loss_type!r}; expected 'l1' or 'mse'")
        self.noise_net = noise_net
        self.loss_type = loss_type
        self.horizon: int | None = None
        self.action_dim: int | None = None

    def build(self, action_dim: int, cond_dim: int, horizon: int) -> None:
        if horizon % self.noise_net.horizon_multiple:
            raise ValueError(
                f"horizon {horizon} must be divisible by 2**(len(down_dims)-1) = {self.noise_net.horizon_multiple}"
            )
        self.noise_net.build(action_dim, cond_dim)
        self.horizon, self.action_dim = horizon, action_dim

    def regression_loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return F.l1_loss(pred, target) if self.loss_type == "l1" else F.mse_loss(pred, target)

    def initial_noise(self, cond: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """Standard normal ``(B, H, D)`` for a condition ``(B, C)``: the first draw of every sampler."""
        if self.horizon is None or self.action_dim is None:
            raise RuntimeError(f"{type(self).__name__}.build(...) must be called before sampling")
        return standard_normal((cond.shape[0], self.horizon, self.action_dim), cond, generator)

    def sampling_condition(self, cond: torch.Tensor) -> Any:
        """The condition as a sampling loop passes it to the network: the network's prepared form
        (:meth:`ConditionalUnet1D.prepare`: its FiLM terms once for all the calls) where it has one."""
        prepare = getattr(self.noise_net, "prepare", None)
        return prepare(cond) if prepare is not None else cond

    def loss(self, actions: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError
