"""``relu(layer_norm(x))`` as one layer: one pass forward and one backward on CPU with numba;
and the same followed by the max over the neighbours of a group, as the local aggregation ends.

The pair MLPs of the invariant encoders run LayerNorm then ReLU over millions of rows; eager
PyTorch takes four passes over them (two forward, two backward) plus the ReLU's saved output.
:func:`layer_norm_relu` computes the same function with the kernels of
:mod:`equiform.stages.numba_kernels` where they apply (CPU, float32/float64, numba installed),
and with ``nn.LayerNorm`` + ``relu`` elsewhere (GPU, bf16 autocast, no numba).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from equiform.stages import numba_kernels


class _LayerNormReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float) -> torch.Tensor:  # type: ignore[override]
        out, mean, rstd = numba_kernels.layer_norm_relu_forward(x, weight, bias, eps)
        ctx.save_for_backward(x, weight, bias, mean, rstd)
        return out

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        x, weight, bias, mean, rstd = ctx.saved_tensors
        dx, dw, db = numba_kernels.layer_norm_relu_backward(x, weight, bias, mean, rstd, g)
        return dx, dw, db, None


class _LayerNormReLUMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float) -> torch.Tensor:  # type: ignore[override]
        out, arg, mean, rstd = numba_kernels.layer_norm_relu_max_forward(x, weight, bias, eps)
        ctx.save_for_backward(x, weight, bias, mean, rstd, arg)
        return out

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        x, weight, bias, mean, rstd, arg = ctx.saved_tensors
        dx, dw, db = numba_kernels.layer_norm_relu_max_backward(x, weight, bias, mean, rstd, arg, g)
        return dx, dw, db, None


def _kernels_fit(x: torch.Tensor, norm: nn.LayerNorm) -> bool:
    return (
        x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.float64)
        and norm.weight is not None
        and norm.weight.dtype == x.dtype
        and len(norm.normalized_shape) == 1
        and not torch.is_autocast_enabled("cpu")
        and numba_kernels.numba_installed()
    )


def layer_norm_relu(x: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """``relu(norm(x))`` for a LayerNorm over the last axis (with affine weights)."""
    if not _kernels_fit(x, norm):
        return F.relu(norm(x))
    if torch.is_grad_enabled() and (x.requires_grad or norm.weight.requires_grad):
        return _LayerNormReLU.apply(x, norm.weight, norm.bias, norm.eps)
    return numba_kernels.layer_norm_relu_forward(x, norm.weight, norm.bias, norm.eps)[0]


def layer_norm_relu_max(x: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """``relu(norm(x)).max(dim=-2).values`` for ``x (..., k, C)``: the maximum over each group's
    ``k`` rows. With the kernels, the ``(..., k, C)`` activations are not kept and the gradient
    reaches the row of each maximum directly (the first row of an exact tie, where ``max(dim)``
    picks one of them; the two differ only on exact ties of a positive value)."""
    if not _kernels_fit(x, norm):
        return F.relu(norm(x)).max(dim=-2).values
    if torch.is_grad_enabled() and (x.requires_grad or norm.weight.requires_grad):
        return _LayerNormReLUMax.apply(x, norm.weight, norm.bias, norm.eps)
    return numba_kernels.layer_norm_relu_max_forward(x, norm.weight, norm.bias, norm.eps)[0]
