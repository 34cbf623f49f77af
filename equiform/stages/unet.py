"""The noise network shared by every action head: a 1-D temporal U-Net with FiLM conditioning."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from equiform.stages.numba_kernels import numba_installed
from equiform.stages.unet_kernels import UnetKernels, parameter_key, parameter_slots


class SinusoidalEmbedding(nn.Module):
    """Diffusion step / flow time ``(B,)`` → ``(B, dim)`` sinusoidal features."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"SinusoidalEmbedding: dim must be even, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        dtype = t.dtype if t.is_floating_point() else torch.float32
        freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=dtype) / (half - 1))
        arg = t.to(dtype)[:, None] * freq[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


# Inference at most this many positions (batch x horizon) on CPU runs through the compiled kernels
# of equiform.stages.unet_kernels (at batch 1 a U-Net call is mostly per-op overhead in eager mode).
_KERNEL_MAX_POSITIONS = 64


class ConvBlock(nn.Module):
    """Conv1d → GroupNorm → Mish."""

    def __init__(self, cin: int, cout: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(cin, cout, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, cout),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias between them."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.conv1 = ConvBlock(cin, cout, kernel_size, groups)
        self.conv2 = ConvBlock(cout, cout, kernel_size, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """``x (B, Cin, H)``, ``film (B, 2 Cout)`` = this block's ``self.film`` output (scale, bias)."""
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)
        h = self.conv1(x) * scale + bias
        skip = self.skip(x)
        return self.conv2(h) + skip


class ConditionalUnet1D(nn.Module):
    """Noise network ``(x (B, H, D), t (B,), cond (B, C)) → (B, H, D)``.

    ``action_dim`` and ``cond_dim`` may be left ``None``: the policy then calls :meth:`build`
    with the widths implied by the dataset schema and the encoder, so configs need not repeat them.
    The horizon must be divisible by ``2 ** (len(down_dims) - 1)``.
    """

    def __init__(
        self,
        action_dim: int | None = None,
        cond_dim: int | None = None,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
    ) -> None:
        super().__init__()
        if any(d % n_groups for d in down_dims):
            raise ValueError(f"ConditionalUnet1D: every down_dims entry must be divisible by n_groups={n_groups}, got {down_dims}")
        self.down_dims = tuple(down_dims)
        self.kernel_size = kernel_size
        self.n_groups = n_groups
        self.step_embed_dim = step_embed_dim
        self.action_dim: int | None = None
        self.cond_dim: int | None = None
        # small-batch CPU inference through equiform.stages.unet_kernels (False: always eager)
        self.inference_kernels = True
        self._kernels: tuple[tuple[tuple[int, int], ...], UnetKernels] | None = None
        self._parameter_slots: list[tuple[nn.Module, str]] | None = None
        if action_dim is not None and cond_dim is not None:
            self.build(action_dim, cond_dim)

    @property
    def horizon_multiple(self) -> int:
        return 2 ** (len(self.down_dims) - 1)

    def build(self, action_dim: int, cond_dim: int) -> None:
        """Create the layers for the given widths; a no-op if already built with the same widths."""
        if self.action_dim is not None:
            if (self.action_dim, self.cond_dim) != (action_dim, cond_dim):
                raise ValueError(
                    f"ConditionalUnet1D was configured for action_dim={self.action_dim}, cond_dim={self.cond_dim}, "
                    f"but the policy needs action_dim={action_dim}, cond_dim={cond_dim}"
                )
            return
        self.action_dim, self.cond_dim = action_dim, cond_dim
        e, k, g = self.step_embed_dim, self.kernel_size, self.n_groups
        self.step_encoder = nn.Sequential(
            SinusoidalEmbedding(e), nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e)
        )
        film_dim = e + cond_dim
        dims = [action_dim, *self.down_dims]
        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(levels):
            last = i == len(levels) - 1
            self.down.append(
                nn.ModuleList([
                    FiLMResidualBlock(cin, cout, film_dim, k, g),
                    FiLMResidualBlock(cout, cout, film_dim, k, g),
                    nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
                ])
            )
        mid = dims[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock(mid, mid, film_dim, k, g), FiLMResidualBlock(mid, mid, film_dim, k, g)])
        self.up = nn.ModuleList()
        # each up level undoes one downsampling; the finest skip is not concatenated
        for cin, cout in reversed(levels[1:]):
            self.up.append(
                nn.ModuleList([
                    FiLMResidualBlock(2 * cout, cin, film_dim, k, g),
                    FiLMResidualBlock(cin, cin, film_dim, k, g),
                    nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1),
                ])
            )
        start = self.down_dims[0]
        self.final = nn.Sequential(ConvBlock(start, start, k, g), nn.Conv1d(start, action_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | PreparedCondition) -> torch.Tensor:
        """``x (B, H, D)``, steps or times ``t (B,)``, condition ``(B, C)`` (or :meth:`prepare`'s) → ``(B, H, D)``."""
        if self.action_dim is None:
            raise RuntimeError("ConditionalUnet1D.build(action_dim, cond_dim) must be called before use")
        if x.shape[1] % self.horizon_multiple:
            raise ValueError(f"ConditionalUnet1D: horizon {x.shape[1]} is not divisible by {self.horizon_multiple}")
        if t.dim() == 0:
            t = t.expand(x.shape[0])
        if (isinstance(cond, PreparedCondition) and cond.kernels is not None and cond.joined is not None
                and not torch.is_grad_enabled() and x.dtype == torch.float32 and x.device.type == "cpu"
                and x.shape[0] * x.shape[1] <= _KERNEL_MAX_POSITIONS):
            return cond.kernels.forward(x, cond.joined + cond.kernels.step_terms(t))
        films = iter(self._films(t, cond))
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, next(films)), next(films))
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, next(films))
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, next(films)), next(films)))
        return self.final(h).transpose(1, 2)

    def _blocks(self) -> list[FiLMResidualBlock]:
        """The FiLM blocks in the order :meth:`forward` runs them."""
        down = [b for res1, res2, _ in self.down for b in (res1, res2)]
        up = [b for res1, res2, _ in self.up for b in (res1, res2)]
        return [*down, *self.mid, *up]

    def _films(self, t: torch.Tensor, cond: torch.Tensor | PreparedCondition) -> list[torch.Tensor]:
        """Every block's FiLM output ``(B, 2 Cout)`` for steps ``t (B,)``: ``Linear(Mish([e(t), cond]))``."""
        if isinstance(cond, PreparedCondition):
            step = F.mish(self.step_encoder(t.to(cond.dtype)))
            e = self.step_embed_dim
            return [torch.addmm(part, step, block.film[1].weight[:, :e].T) for block, part in zip(self._blocks(), cond.parts)]
        film = torch.cat([self.step_encoder(t.to(cond.dtype)), cond], dim=-1)
        return [block.film(film) for block in self._blocks()]

    def prepare(self, cond: torch.Tensor) -> PreparedCondition:
        """The condition's share of every block's FiLM output, for a sampling loop that calls the
        network many times with one condition (``forward(x, t, prepared)``): Mish acts per entry
        and the FiLM map is linear, so ``W [Mish(e(t)); Mish(c)] + b = W_e Mish(e(t)) + (W_c Mish(c) + b)``,
        the second term once per chunk. Equal to passing ``cond`` itself, to float rounding."""
        kernels = self._inference_kernels(cond)
        if kernels is not None:  # every block's terms in one product
            joined = kernels.condition_terms(cond)
            return PreparedCondition(cond.shape[0], cond.dtype, list(joined.split(kernels.film_widths, dim=1)), kernels, joined)
        m = F.mish(cond)
        e = self.step_embed_dim
        parts = [torch.addmm(block.film[1].bias, m, block.film[1].weight[:, e:].T) for block in self._blocks()]
        return PreparedCondition(cond.shape[0], cond.dtype, parts)

    def _inference_kernels(self, cond: torch.Tensor) -> UnetKernels | None:
        """The compiled-kernel form of this network for a small-batch CPU float32 inference with
        ``cond``, rebuilt when a parameter has changed since it was made; else ``None``."""
        if (not self.inference_kernels or torch.is_grad_enabled() or cond.device.type != "cpu"
                or cond.dtype != torch.float32 or cond.shape[0] > _KERNEL_MAX_POSITIONS or not numba_installed()):
            return None
        if self._parameter_slots is None:
            self._parameter_slots = parameter_slots(self)
        key = parameter_key(self._parameter_slots)  # a dtype or device change moves every parameter's storage
        if self._kernels is None or self._kernels[0] != key:
            if any(p.dtype != torch.float32 or p.device.type != "cpu" for p in self.parameters()):
                return None
            self._kernels = (key, UnetKernels(self))
        return self._kernels[1]


@dataclass(frozen=True)
class PreparedCondition:
    """:meth:`ConditionalUnet1D.prepare`'s output: the condition's FiLM terms ``(B, 2 Cout)`` per block."""

    batch: int
    dtype: torch.dtype
    parts: list[torch.Tensor]
    # small-batch CPU inference: the compiled form of the network and ``parts`` side by side
    kernels: UnetKernels | None = None
    joined: torch.Tensor | None = None
