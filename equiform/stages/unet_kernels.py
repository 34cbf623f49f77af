"""The noise network at small-batch CPU inference: each FiLM block in a few compiled (numba) calls.

A sampling loop calls :class:`~equiform.stages.unet.ConditionalUnet1D` ten or more times per
action chunk at batch 1, where its tensors are tiny (``(1, C, H)`` with ``C * H <= 3,072`` for
the zoo's U-Net): eager PyTorch then spends most of each call on per-op overhead (~300 ops of
5-100 us: the convolutions' padding and unfolding, group norms, Mish, FiLM, residual adds). Here
a convolution is one kernel that reads its input with implicit zero padding and accumulates
``Cout``-wide rows of a pre-transposed weight (the channel loop innermost, so LLVM vectorizes it),
and a group norm with its Mish, FiLM scale/shift and residual add is another, so a FiLM block is
four or five calls.

The arithmetic is the layers' own formula (``nn.Conv1d``, ``nn.ConvTranspose1d``, ``nn.GroupNorm``
with float64 statistics, ``nn.Mish``), float32 throughout like the eager network, summed in a
fixed order: outputs equal :meth:`ConditionalUnet1D.forward`'s eager path to float rounding
(``tests/test_fast_layers.py``). Only inference uses it (no autograd), on CPU float32 tensors,
when numba is installed (a core dependency; without it the eager path runs).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@functools.cache
def _kernels() -> tuple[Callable[..., None], Callable[..., None], Callable[..., None]]:
    """The compiled ``(conv, conv_transpose, group_norm_mish)`` kernels (cached on disk)."""
    import numba  # deferred: numba's import stays out of `import equiform`

    @numba.njit(cache=True, nogil=True)
    def conv(x, wt, bias, kernel, stride, pad, out):  # type: ignore[no-untyped-def]
        # x (B, Cin, L); wt (Cin * K, Cout), row c * K + t = weight[:, c, t]; out (B, Cout, Lout):
        # out[b, o, l] = bias[o] + sum_{c, t} weight[o, c, t] x[b, c, l * stride + t - pad]
        n_batch, cin, length = x.shape
        cout = wt.shape[1]
        out_len = out.shape[2]
        acc = np.empty((out_len, cout), dtype=np.float32)
        for b in range(n_batch):
            for l in range(out_len):
                for o in range(cout):
                    acc[l, o] = bias[o]
            for c in range(cin):
                for t in range(kernel):
                    row = c * kernel + t
                    for l in range(out_len):
                        s = l * stride + t - pad
                        if s < 0 or s >= length:
                            continue
                        xv = x[b, c, s]
                        for o in range(cout):
                            acc[l, o] += xv * wt[row, o]
            for o in range(cout):
                for l in range(out_len):
                    out[b, o, l] = acc[l, o]

    @numba.njit(cache=True, nogil=True)
    def conv_transpose(x, wt, bias, kernel, stride, pad, out):  # type: ignore[no-untyped-def]
        # x (B, Cin, L); wt (Cin * K, Cout), row c * K + t = weight[c, :, t]; out (B, Cout, Lout):
        # out[b, o, i * stride - pad + t] += weight[c, o, t] x[b, c, i], plus bias[o]
        n_batch, cin, length = x.shape
        cout = wt.shape[1]
        out_len = out.shape[2]
        acc = np.empty((out_len, cout), dtype=np.float32)
        for b in range(n_batch):
            for j in range(out_len):
                for o in range(cout):
                    acc[j, o] = bias[o]
            for c in range(cin):
                for i in range(length):
                    xv = x[b, c, i]
                    for t in range(kernel):
                        j = i * stride - pad + t
                        if j < 0 or j >= out_len:
                            continue
                        row = c * kernel + t
                        for o in range(cout):
                            acc[j, o] += xv * wt[row, o]
            for o in range(cout):
                for j in range(out_len):
                    out[b, o, j] = acc[j, o]

    @numba.njit(cache=True, nogil=True)
    def group_norm_mish(x, gamma, beta, groups, eps, film, use_film, residual, use_residual, out):  # type: ignore[no-untyped-def]
        # out = Mish(GroupNorm(x)) [* film[:, :C] + film[:, C:]] [+ residual]; x, out (B, C, L)
        # (out may be x); GroupNorm's biased variance and mean in float64, as eps-regularised rstd
        n_batch, channels, length = x.shape
        per_group = channels // groups
        count = per_group * length
        for b in range(n_batch):
            for g in range(groups):
                first = g * per_group
                total = 0.0
                for c in range(first, first + per_group):
                    for l in range(length):
                        total += x[b, c, l]
                mean = total / count
                sq = 0.0
                for c in range(first, first + per_group):
                    for l in range(length):
                        d = x[b, c, l] - mean
                        sq += d * d
                rstd = 1.0 / np.sqrt(sq / count + eps)
                for c in range(first, first + per_group):
                    scale = np.float32(rstd * gamma[c])
                    shift = np.float32(beta[c] - mean * rstd * gamma[c])
                    for l in range(length):
                        y = x[b, c, l] * scale + shift
                        # Mish: y tanh(softplus(y)) = y n / (n + 2), n = e^y (e^y + 2); softplus(y) = y above 20
                        if y <= 20.0:
                            e = np.exp(y)
                            n = e * (e + np.float32(2.0))
                            y = y * (n / (n + np.float32(2.0)))
                        if use_film:
                            y = y * film[b, c] + film[b, channels + c]
                        if use_residual:
                            y = y + residual[b, c, l]
                        out[b, c, l] = y

    return conv, conv_transpose, group_norm_mish


@dataclass(frozen=True)
class _Conv:
    weight: np.ndarray  # (Cin * K, Cout) float32, contiguous
    bias: np.ndarray  # (Cout,)
    kernel: int
    stride: int
    pad: int
    transposed: bool

    @classmethod
    def of(cls, conv: nn.Conv1d | nn.ConvTranspose1d) -> _Conv:
        w = conv.weight.detach()
        transposed = isinstance(conv, nn.ConvTranspose1d)
        # Conv1d weight (Cout, Cin, K); ConvTranspose1d weight (Cin, Cout, K): both to rows (Cin, K)
        rows = w.permute(0, 2, 1) if transposed else w.permute(1, 2, 0)
        cout = rows.shape[-1]
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(cout, dtype=w.dtype)
        return cls(rows.reshape(-1, cout).contiguous().numpy().copy(), bias.contiguous().numpy().copy(),
                   conv.kernel_size[0], conv.stride[0], int(conv.padding[0]), transposed)  # type: ignore[index]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        conv, conv_transpose, _ = _kernels()
        b, _, length = x.shape
        if self.transposed:
            out_len = (length - 1) * self.stride - 2 * self.pad + self.kernel
            out = np.empty((b, self.weight.shape[1], out_len), dtype=np.float32)
            conv_transpose(x, self.weight, self.bias, self.kernel, self.stride, self.pad, out)
        else:
            out_len = (length + 2 * self.pad - self.kernel) // self.stride + 1
            out = np.empty((b, self.weight.shape[1], out_len), dtype=np.float32)
            conv(x, self.weight, self.bias, self.kernel, self.stride, self.pad, out)
        return out


_NO_FILM = np.zeros((1, 1), dtype=np.float32)
_MAX_STEP_TERMS = 4096  # distinct steps / times whose FiLM terms a UnetKernels keeps
_NO_RESIDUAL = np.zeros((1, 1, 1), dtype=np.float32)


@dataclass(frozen=True)
class _Norm:
    gamma: np.ndarray
    beta: np.ndarray
    groups: int
    eps: float

    @classmethod
    def of(cls, norm: nn.GroupNorm) -> _Norm:
        return cls(norm.weight.detach().contiguous().numpy().copy(), norm.bias.detach().contiguous().numpy().copy(),
                   norm.num_groups, float(norm.eps))

    def mish_(self, x: np.ndarray, film: np.ndarray | None = None, residual: np.ndarray | None = None) -> np.ndarray:
        """``Mish(GroupNorm(x)) [* scale + shift] [+ residual]`` in place of ``x``."""
        _, _, group_norm_mish = _kernels()
        group_norm_mish(x, self.gamma, self.beta, self.groups, self.eps,
                        _NO_FILM if film is None else film, film is not None,
                        _NO_RESIDUAL if residual is None else residual, residual is not None, x)
        return x


@dataclass(frozen=True)
class _Block:
    """A :class:`~equiform.stages.unet.FiLMResidualBlock`'s layers and its slice of the FiLM terms."""

    conv1: _Conv
    norm1: _Norm
    conv2: _Conv
    norm2: _Norm
    skip: _Conv | None
    film: slice

    def __call__(self, x: np.ndarray, films: np.ndarray) -> np.ndarray:
        h = self.norm1.mish_(self.conv1(x), film=films[:, self.film])
        skip = self.skip(x) if self.skip is not None else x
        return self.norm2.mish_(self.conv2(h), residual=skip)


class UnetKernels:
    """A built :class:`~equiform.stages.unet.ConditionalUnet1D`'s weights, laid out for the kernels,
    and its forward pass at inference; ``step_film`` maps the step features to every block's FiLM
    terms in one product (the blocks' step weights side by side)."""

    def __init__(self, net: nn.Module) -> None:
        blocks = net._blocks()
        e = net.step_embed_dim
        widths = [b.film[1].out_features for b in blocks]
        starts = np.cumsum([0, *widths])
        self._blocks = [
            _Block(_Conv.of(b.conv1.block[0]), _Norm.of(b.conv1.block[1]), _Conv.of(b.conv2.block[0]),
                   _Norm.of(b.conv2.block[1]), _Conv.of(b.skip) if isinstance(b.skip, nn.Conv1d) else None,
                   slice(int(s), int(s + w)))
            for b, s, w in zip(blocks, starts[:-1], widths)
        ]
        self.step_film = torch.cat([b.film[1].weight.detach()[:, :e] for b in blocks], dim=0).T.contiguous()
        self.cond_film = torch.cat([b.film[1].weight.detach()[:, e:] for b in blocks], dim=0).T.contiguous()
        self.film_bias = torch.cat([b.film[1].bias.detach() for b in blocks])
        self.film_widths = widths
        self._step_encoder = net.step_encoder
        self._step_terms: dict[tuple[object, ...], torch.Tensor] = {}
        self._down = [None if isinstance(down, nn.Identity) else _Conv.of(down) for _, _, down in net.down]
        self._up = [_Conv.of(up) for _, _, up in net.up]
        final_block, final_conv = net.final
        self._final = (_Conv.of(final_block.block[0]), _Norm.of(final_block.block[1]), _Conv.of(final_conv))
        self.n_down, self.n_mid, self.n_up = len(net.down), len(net.mid), len(net.up)

    def condition_terms(self, cond: torch.Tensor) -> torch.Tensor:
        """The condition's share of every block's FiLM terms side by side, ``(B, sum(film_widths))``:
        ``W_c Mish(c) + b`` in one product."""
        return torch.addmm(self.film_bias, torch.nn.functional.mish(cond), self.cond_film)

    def step_terms(self, t: torch.Tensor) -> torch.Tensor:
        """The step's share ``W_e Mish(e(t))`` of every block's FiLM terms, ``(B, sum(film_widths))``,
        kept per distinct ``t`` (a sampler visits the same steps or times in every chunk; this
        object is rebuilt whenever a weight changes)."""
        key = (t.dtype, *t.tolist())
        terms = self._step_terms.get(key)
        if terms is None:
            if len(self._step_terms) >= _MAX_STEP_TERMS:
                self._step_terms.clear()
            step = torch.nn.functional.mish(self._step_encoder(t.to(self.step_film.dtype)))
            terms = self._step_terms[key] = step @ self.step_film
        return terms

    def forward(self, x: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        """``x (B, H, D)`` float32 and the FiLM terms of every block side by side ``(B, sum(film_widths))``
        → ``(B, H, D)``."""
        f = films.detach().contiguous().numpy()
        h = np.ascontiguousarray(x.detach().numpy().transpose(0, 2, 1))
        blocks = iter(self._blocks)
        skips = []
        for down in self._down:
            h = next(blocks)(h, f)
            h = next(blocks)(h, f)
            skips.append(h)
            if down is not None:
                h = down(h)
        for _ in range(self.n_mid):
            h = next(blocks)(h, f)
        for up in self._up:
            h = np.concatenate([h, skips.pop()], axis=1)
            h = next(blocks)(h, f)
            h = next(blocks)(h, f)
            h = up(h)
        conv, norm, out = self._final
        h = out(norm.mish_(conv(h)))
        return torch.from_numpy(h).transpose(1, 2)


def parameter_slots(net: nn.Module) -> list[tuple[nn.Module, str]]:
    """Every parameter of ``net`` as (owning module, name): what :func:`parameter_key` reads."""
    return [(m, name) for m in net.modules() for name, p in m._parameters.items() if p is not None]


def parameter_key(slots: list[tuple[nn.Module, str]]) -> tuple[tuple[int, int], ...]:
    """Changes whenever a parameter is replaced or modified in place (an optimizer step, a
    ``load_state_dict``, also with ``assign=True``, an EMA update, a dtype or device change): the
    storage address and version counter of the tensor in each of :func:`parameter_slots`. Reading
    the slots directly costs ~1/8 of walking ``net.parameters()`` (0.04 vs 0.35 ms for the zoo's
    U-Net, once per chunk)."""
    return tuple((p.data_ptr(), p._version) for p in (m._parameters[name] for m, name in slots))
