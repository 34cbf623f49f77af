"""Training-time corruption of the observed clouds, so the policy learns what a camera really gives.

Evaluation with partial visibility (:func:`equiform.evaluation.evaluate.corrupt_cloud`) and a real depth
camera hand the policy clouds with a missing region, missing points and outliers. The
contrastive views (:mod:`equiform.stages.contrastive`) only train the VN network; this stage
corrupts the whole policy's input, on the raw cloud **before the denoiser**, as evaluation does:

1. crop: the ``crop`` fraction of points nearest a random point is removed (a missing region);
2. dropout: the ``dropout`` fraction of the remaining points is removed at random;
3. the removed slots are refilled with copies of random surviving points (the cloud keeps its
   ``N`` points, as evaluation's clouds do);
4. outliers: the ``outliers`` fraction of slots is replaced by points uniform in the ball around
   the cloud's centroid that holds the whole cloud (a rotation-invariant region);
5. insertion: the ``insert`` fraction of slots is replaced by points near random existing ones
   (Gaussian, ``insert_std`` metres);
6. jitter: Gaussian noise of ``jitter_std`` metres on every point.

With ``random_strength`` every cloud draws a strength ``s ~ U(0, 1)`` that scales all fractions and
the jitter, so the policy sees clean and heavily corrupted clouds alike.

Every random number is part of an :class:`AugmentationDraw`; offsets are vectors. Selection uses
indices and distances only and every new point is placed relative to the cloud, so for a rigid
motion ``x ↦ R x + t`` and the draw carried along (``draw.rotated(R)``)::

    apply(R x + t, draw.rotated(R)) == R apply(x, draw) + t

and, since the Gaussian and ball offsets are isotropic, the augmentation's distribution commutes
with rigid motions as well. The stage is the identity outside training (``module.eval()``).

Cost. The denoiser cache (:mod:`datamodules.denoise_cache`) cannot hold freshly drawn clouds, and
the geometric denoiser on a zoo batch's 64 clouds costs about as much as a whole zoo training step
(``benchmarks/RESULTS.md``, "Robustness"), so with a cache the datamodule stores ``cache_variants`` augmented-then-denoised
variants of every stored frame (drawn from ``(seed, frame, variant)``, or ``(seed, episode,
variant)`` with ``per_history``) and the policy picks one per sample each step. Without a cache
the policy draws a fresh augmentation every step and denoises inline.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor, nn

from equiform.geometry.sampling import gather_points


@dataclass(frozen=True)
class AugmentationDraw:
    """All the random numbers of one augmentation of ``B`` clouds of ``N`` points.

    Scalars are rotation-invariant; ``*_offset`` and ``jitter`` are vectors that rotate with the
    cloud (:meth:`rotated`).
    """

    strength: Tensor  # (B,) in [0, 1]: scales every fraction and the jitter
    crop_centre: Tensor  # (B,) int64: the point whose nearest neighbours are cropped
    drop_score: Tensor  # (B, N) uniform: the lowest-scored uncropped points are dropped
    refill: Tensor  # (B, N) uniform: which survivor refills each removed slot
    replace_score: Tensor  # (B, N) uniform: the lowest-scored slots become outliers, the next insertions
    outlier_offset: Tensor  # (B, N, 3) uniform in the unit ball
    insert_source: Tensor  # (B, N) uniform: which point an insertion sits near
    insert_offset: Tensor  # (B, N, 3) standard normal
    jitter: Tensor  # (B, N, 3) standard normal

    def rotated(self, rotation: Tensor) -> AugmentationDraw:
        """The same draw for clouds rotated by ``rotation`` ``(3, 3)`` or ``(B, 3, 3)``."""
        R = rotation if rotation.ndim == 3 else rotation.unsqueeze(0)

        def turn(v: Tensor) -> Tensor:
            return v @ R.transpose(-1, -2).to(v.dtype)

        return AugmentationDraw(self.strength, self.crop_centre, self.drop_score, self.refill, self.replace_score,
                                turn(self.outlier_offset), self.insert_source, turn(self.insert_offset), turn(self.jitter))

    @staticmethod
    def cat(draws: list[AugmentationDraw]) -> AugmentationDraw:
        """Draws of several batches as one (along the batch dim)."""
        return AugmentationDraw(*(torch.cat([getattr(d, f.name) for d in draws]) for f in fields(AugmentationDraw)))

    def repeat_interleave(self, repeats: int) -> AugmentationDraw:
        """Each cloud's draw ``repeats`` times in a row (one draw for every step of a history)."""
        return AugmentationDraw(*(getattr(self, f.name).repeat_interleave(repeats, dim=0) for f in fields(AugmentationDraw)))


def _ranks(score: Tensor) -> Tensor:
    """Rank of every entry along dim 1 (0 = smallest; ties by lower index)."""
    order = score.argsort(dim=1, stable=True)
    return torch.empty_like(order).scatter_(1, order, torch.arange(score.shape[1], device=score.device).expand_as(order))


class CloudAugmentation(nn.Module):
    """Crop, dropout, outliers, insertion and jitter of raw clouds, in training only (module docstring).

    Args:
        crop: fraction of points removed as one region (the nearest neighbours of a random point).
        dropout: fraction of points removed at random (after the crop).
        outliers: fraction of points replaced by points uniform in the cloud's enclosing ball.
        insert: fraction of points replaced by points near random existing ones.
        insert_std: Gaussian spread of the insertions, metres.
        jitter_std: Gaussian noise on every coordinate, metres.
        random_strength: every cloud scales all of the above by its own ``s ~ U(0, 1)``; ``False``
            = always the full amounts.
        per_history: one draw for every step of an observation history (a sensor whose defect
            persists); ``False`` = every frame its own, as evaluation corrupts them.
        cache_variants: augmented variants of each stored frame that a denoiser cache holds.
        seed: seed of the cached variants' draws.
    """

    # part of the augmented cache's key (datamodules.denoise_cache): set to 1, 2, ... whenever the
    # outputs of a draw change, so caches filled by earlier code are rebuilt
    cache_version: int | None = None

    def __init__(
        self,
        crop: float = 0.05,
        dropout: float = 0.05,
        outliers: float = 0.05,
        insert: float = 0.0,
        insert_std: float = 0.005,
        jitter_std: float = 0.0,
        random_strength: bool = True,
        per_history: bool = False,
        cache_variants: int = 4,
        seed: int = 0,
    ) -> None:
        super().__init__()
        for name, value in (("crop", crop), ("dropout", dropout), ("outliers", outliers), ("insert", insert)):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"CloudAugmentation: {name} must be in [0, 1), got {value}")
        if crop + dropout >= 1.0:
            raise ValueError(f"CloudAugmentation: crop + dropout must leave points, got {crop} + {dropout}")
        if outliers + insert > 1.0:
            raise ValueError(f"CloudAugmentation: outliers + insert must be <= 1, got {outliers} + {insert}")
        for name, value in (("insert_std", insert_std), ("jitter_std", jitter_std)):
            if not value >= 0.0:
                raise ValueError(f"CloudAugmentation: {name} must be >= 0 (metres), got {value}")
        if cache_variants < 1:
            raise ValueError(f"CloudAugmentation: cache_variants must be >= 1, got {cache_variants}")
        self.crop, self.dropout, self.outliers, self.insert = float(crop), float(dropout), float(outliers), float(insert)
        self.insert_std, self.jitter_std = float(insert_std), float(jitter_std)
        self.random_strength, self.per_history = random_strength, per_history
        self.cache_variants, self.seed = cache_variants, seed

    def extra_repr(self) -> str:
        return (f"crop={self.crop}, dropout={self.dropout}, outliers={self.outliers}, insert={self.insert}, "
                f"insert_std={self.insert_std}, jitter_std={self.jitter_std}, random_strength={self.random_strength}, "
                f"per_history={self.per_history}, cache_variants={self.cache_variants}, seed={self.seed}")

    # -- the random draw ---------------------------------------------------------------------
    def draw(
        self, batch: int, num_points: int, generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu",
    ) -> AugmentationDraw:
        """A fresh draw for ``batch`` clouds of ``num_points`` points."""
        b, n = batch, num_points

        def rand(*shape: int) -> Tensor:
            return torch.rand(shape, generator=generator, dtype=dtype, device=device)

        def randn(*shape: int) -> Tensor:
            return torch.randn(shape, generator=generator, dtype=dtype, device=device)

        strength = rand(b) if self.random_strength else torch.ones(b, dtype=dtype, device=device)
        crop_centre = torch.randint(n, (b,), generator=generator, device=device)
        direction = torch.nn.functional.normalize(randn(b, n, 3), dim=-1)
        ball = direction * rand(b, n, 1) ** (1.0 / 3.0)  # uniform in the unit ball
        return AugmentationDraw(strength, crop_centre, rand(b, n), rand(b, n), rand(b, n), ball, rand(b, n),
                                randn(b, n, 3), randn(b, n, 3))

    def seeded_draw(self, keys: np.ndarray, num_points: int, dtype: torch.dtype = torch.float32) -> AugmentationDraw:
        """One draw per row of ``keys`` ``(B, 2)`` int (frame or episode, variant), each from its own
        generator seeded by ``(seed, *key)``: a cached variant depends on its key only."""
        draws = []
        for key in np.asarray(keys, dtype=np.int64).reshape(-1, 2):
            state = np.random.SeedSequence([self.seed, *map(int, key)]).generate_state(2, dtype=np.uint64)
            gen = torch.Generator().manual_seed(int(state[0] >> np.uint64(1)))
            draws.append(self.draw(1, num_points, gen, dtype))
        return AugmentationDraw.cat(draws)

    # -- applying it -------------------------------------------------------------------------
    def counts(self, strength: Tensor, num_points: int) -> dict[str, Tensor]:
        """Points per cloud each operation touches, ``(B,)`` int64."""
        scaled = {name: getattr(self, name) * strength for name in ("crop", "dropout", "outliers", "insert")}
        return {name: (value * num_points).round().long() for name, value in scaled.items()}

    def replaced(self, draw: AugmentationDraw) -> Tensor:
        """``(B, N)`` bool: the slots :meth:`apply` fills with an outlier or an insertion."""
        counts = self.counts(draw.strength, draw.replace_score.shape[1])
        return _ranks(draw.replace_score) < (counts["outliers"] + counts["insert"]).unsqueeze(1)

    def apply(self, clouds: Tensor, draw: AugmentationDraw) -> Tensor:
        """``clouds (B, N, 3)`` corrupted by ``draw`` → ``(B, N, 3)`` (no gradient)."""
        if clouds.ndim != 3 or clouds.shape[-1] != 3:
            raise ValueError(f"CloudAugmentation: expected clouds (B, N, 3), got {tuple(clouds.shape)}")
        b, n, _ = clouds.shape
        if draw.drop_score.shape != (b, n):
            raise ValueError(f"CloudAugmentation: a draw for {tuple(draw.drop_score.shape)} clouds, got {tuple(clouds.shape)}")
        with torch.no_grad():
            x = clouds.detach()
            counts = self.counts(draw.strength, n)
            arange = torch.arange(n, device=x.device)
            # 1-2: crop the nearest points of the centre, then drop the lowest-scored others
            centre = gather_points(x, draw.crop_centre.unsqueeze(1))  # (B, 1, 3)
            cropped = _ranks(((x - centre) ** 2).sum(-1)) < counts["crop"].unsqueeze(1)
            dropped = _ranks(draw.drop_score.masked_fill(cropped, 2.0)) < counts["dropout"].unsqueeze(1)
            removed = cropped | dropped
            # 3: refill every removed slot with a random survivor (survivors come first in `order`)
            survivors = n - removed.sum(dim=1, keepdim=True)  # (B, 1) >= 1
            order = removed.to(torch.int8).argsort(dim=1, stable=True)
            pick = (draw.refill * survivors).long().clamp_max(survivors - 1)
            source = torch.where(removed, order.gather(1, pick), arange)
            x = gather_points(x, source)
            # 4-5: the lowest-scored slots become outliers in the enclosing ball, the next ones insertions
            rank = _ranks(draw.replace_score)
            n_out = counts["outliers"].unsqueeze(1)
            is_outlier = rank < n_out
            is_insert = (rank >= n_out) & (rank < n_out + counts["insert"].unsqueeze(1))
            centroid = x.mean(dim=1, keepdim=True)
            radius = (x - centroid).norm(dim=-1).amax(dim=1).view(b, 1, 1)
            outlier = centroid + radius * draw.outlier_offset.to(x.dtype)
            near = gather_points(x, (draw.insert_source * n).long().clamp_max(n - 1))
            insert = near + self.insert_std * draw.insert_offset.to(x.dtype)
            x = torch.where(is_outlier.unsqueeze(-1), outlier, torch.where(is_insert.unsqueeze(-1), insert, x))
            # 6: jitter
            if self.jitter_std > 0:
                x = x + (self.jitter_std * draw.strength.view(b, 1, 1)).to(x.dtype) * draw.jitter.to(x.dtype)
        return x

    def forward(self, clouds: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, N, 3)`` or ``(B, To, N, 3)`` → the same shape, freshly corrupted in training mode,
        unchanged (the same tensor) in eval mode. With ``per_history`` the ``To`` frames of a
        history share one draw."""
        if not self.training:
            return clouds
        if clouds.ndim not in (3, 4) or clouds.shape[-1] != 3:
            raise ValueError(f"CloudAugmentation: expected clouds (B, N, 3) or (B, To, N, 3), got {tuple(clouds.shape)}")
        n = clouds.shape[-2]
        flat = clouds.reshape(-1, n, 3)
        steps = clouds.shape[1] if clouds.ndim == 4 else 1
        if self.per_history and steps > 1:
            draw = self.draw(clouds.shape[0], n, generator, clouds.dtype, clouds.device).repeat_interleave(steps)
        else:
            draw = self.draw(flat.shape[0], n, generator, clouds.dtype, clouds.device)
        return self.apply(flat, draw).reshape(clouds.shape)


def pick_variants(variants: Tensor, per_history: bool = False, generator: torch.Generator | None = None) -> Tensor:
    """Cached variants ``(B, To, V, M, 3)`` → one per sample and step ``(B, To, M, 3)`` (with
    ``per_history`` the same variant for every step of a sample), drawn uniformly."""
    if variants.ndim != 5:
        raise ValueError(f"pick_variants: expected (B, To, V, M, 3), got {tuple(variants.shape)}")
    b, steps, count = variants.shape[:3]
    pick = torch.randint(count, (b, 1) if per_history else (b, steps), generator=generator, device=variants.device)
    index = pick.expand(b, steps).view(b, steps, 1, 1, 1).expand(b, steps, 1, *variants.shape[3:])
    return variants.gather(2, index).squeeze(2)

