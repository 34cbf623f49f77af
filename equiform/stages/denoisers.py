"""Denoiser stage: a point set in, a smaller point set out. Must commute with rigid motions."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from equiform.geometry.neighbors import knn
from equiform.geometry.normals import (
    average_neighbor_normals,
    estimate_normals,
    neighborhood_means,
)
from equiform.geometry.outliers import replace_isolated
from equiform.geometry.sampling import farthest_point_sample, gather_points
from equiform.stages.numba_kernels import numba_installed


def kernel_applies(points: Tensor) -> bool:
    """Whether the denoiser's steps run as one compiled pass (:mod:`equiform.stages.denoiser_kernels`)
    for ``points``: CPU float32/float64 with numba installed."""
    return points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64) and numba_installed()


def _check_outlier_settings(owner: str, outlier_ratio: float | None, outlier_k: int) -> None:
    if outlier_ratio is not None and not outlier_ratio >= 1.0:
        raise ValueError(f"{owner}: outlier_ratio must be >= 1 (a multiple of the median neighbour distance) or null, "
                         f"got {outlier_ratio}")
    if outlier_k < 1:
        raise ValueError(f"{owner}: outlier_k must be >= 1, got {outlier_k}")


def _without_outliers(flat: Tensor, outlier_ratio: float | None, outlier_k: int) -> Tensor:
    """The outlier step of both denoisers: isolated points replaced by copies of their nearest kept
    point (:func:`~equiform.geometry.outliers.replace_isolated`); a no-op when ``outlier_ratio`` is
    ``None`` or the clouds have no more than ``outlier_k`` points."""
    if outlier_ratio is None or flat.shape[1] <= outlier_k:
        return flat
    return replace_isolated(flat, outlier_k, outlier_ratio)[0]


class FarthestPointSampler(nn.Module):
    """Downsample every cloud to ``num_points`` by farthest point sampling (no denoising).

    FPS picks points by distances only, so it commutes with rigid motions exactly.

    Args:
        num_points: points per output cloud.
        outlier_ratio: ``None`` (default) = plain FPS; a number = first replace every isolated point
            (mean distance to its ``outlier_k`` nearest others above ``outlier_ratio`` times the
            cloud's median of it) by its nearest kept point (:mod:`equiform.geometry.outliers`), so
            FPS cannot favour it.
        outlier_k: neighbours of the isolation rule.
    """

    cache_version = 1  # part of the denoiser-cache key (datamodules.denoise_cache): bump when outputs change

    def __init__(self, num_points: int = 256, outlier_ratio: float | None = None, outlier_k: int = 4) -> None:
        super().__init__()
        if num_points < 1:
            raise ValueError(f"FarthestPointSampler: num_points must be >= 1, got {num_points}")
        _check_outlier_settings("FarthestPointSampler", outlier_ratio, outlier_k)
        self.num_points = num_points
        self.outlier_ratio = None if outlier_ratio is None else float(outlier_ratio)
        self.outlier_k = outlier_k

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(..., N, 3)`` → ``(..., num_points, 3)``."""
        lead, (n, c) = points.shape[:-2], points.shape[-2:]
        if n < self.num_points:
            raise ValueError(
                f"FarthestPointSampler: clouds have N={n} points, fewer than num_points={self.num_points} "
                f"(points {tuple(points.shape)})"
            )
        flat = points.reshape(-1, n, c)
        if self.outlier_ratio is not None:
            flat = _without_outliers(flat, self.outlier_ratio, self.outlier_k)
        with torch.no_grad():
            idx = farthest_point_sample(flat.detach(), self.num_points)
        return gather_points(flat, idx).reshape(*lead, self.num_points, c)


DenoiserVariant = Literal["paper", "official"]
_DEFAULT_K: dict[str, int] = {"paper": 16, "official": 11}


def _normal_projection(points: Tensor, normals: Tensor, means: Tensor, step: float) -> Tensor:
    """Paper Eq. ``normal_update``: ``x = x_δ − α n nᵀ (x_δ − x̄)``, all ``(B, M, 3)``."""
    along = ((points - means) * normals).sum(dim=-1, keepdim=True)
    return points - step * along * normals


def _tangent_projection(points: Tensor, normals: Tensor, means: Tensor, step: float) -> Tensor:
    """Paper Eq. ``tangent_update``: ``x* = x − β (I − n nᵀ)(x − x̄)``, all ``(B, M, 3)``."""
    offset = points - means
    tangential = offset - (offset * normals).sum(dim=-1, keepdim=True) * normals
    return points - step * tangential


class GeometricDenoiser(nn.Module):
    """Geometric denoising of point clouds (paper Sec. "Geometric Denoising", Algorithm 1), then FPS.

    Each step looks at the ``k`` nearest neighbours of a point (the point included), their mean
    ``x̄`` and the aggregated normal ``n = Normalize((1/k) Σ_j s_j n_j)`` of the neighbours' PCA
    normals ``n_j`` (signs ``s_j`` aligned with the centre normal when ``orient_normals``):

    - normal step (Eq. ``normal_update``): ``x = x_δ − α n nᵀ (x_δ − x̄)`` pulls the point onto the
      local mean plane (``α = normal_step``, the paper's equation is ``α = 1``);
    - tangent step (Eq. ``tangent_update``): ``x* = x − β (I − n nᵀ)(x − x̄)`` moves it towards
      the neighbourhood mean within the tangent plane, evening out the sampling
      (``β = tangent_step``, the paper's equation is ``β = 1``).

    Variants:

    - ``"paper"``: Algorithm 1 on all ``N`` points: kNN on the noisy cloud, normal step; kNN and
      PCA normals again on the updated cloud, tangent step; repeated ``iterations`` times
      (Algorithm 1 is one pass); then FPS to ``num_points``. Defaults ``k = 16`` (paper Sec. V),
      oriented averaging.
    - ``"official"``: the order of the authors' code: kNN (``k = 11``) and normal step on all
      ``N`` points; FPS to ``num_points``; the tangent step only at the sampled points, with ``x̄``
      the mean of their ``k`` nearest neighbours in the updated full cloud and ``n`` the average
      over those neighbours of the first step's aggregated normals (no new PCA). Unoriented
      averaging by default. One pass only.

    Every quantity comes from neighbour offsets, kNN and FPS (distances and indices), so the
    denoiser commutes with rigid motions up to float error, except where a tie (equal kNN or FPS
    distances, a normal perpendicular to its centre's) or a fully degenerate neighbourhood (see
    :func:`~equiform.geometry.normals.estimate_normals`) decides. The unoriented variant relies on
    the geometric sign rule of ``estimate_normals`` rather than on LAPACK's arbitrary signs (which
    the authors' code uses), so it commutes with rotations too, but its cancellation statistics
    differ from theirs.

    Runs under ``no_grad``: the output carries no gradient to the input (PCA through ``eigh`` is
    not differentiable at the repeated eigenvalues that degenerate neighbourhoods produce).
    ``outlier_ratio`` (off by default) adds a first step against isolated points: each point whose
    mean distance to its ``outlier_k`` nearest others exceeds ``outlier_ratio`` times the cloud's
    median of it is replaced by a copy of its nearest kept point (:mod:`equiform.geometry.outliers`;
    distances only, so it commutes with rigid motions), before Algorithm 1 and FPS see the cloud.

    When a cloud has fewer than ``k`` points, ``k`` is clamped to ``N``. Each cloud's output
    depends on that cloud only (not on the batch around it), bit for bit on the CPU, which is
    what lets the datamodule cache it per stored frame.
    """

    # part of the denoiser-cache key (datamodules.denoise_cache): bump whenever outputs change
    # (2: closed-form PCA normals instead of eigh; 3: the CPU step in one compiled pass, float64 inside)
    cache_version = 3

    def __init__(
        self,
        k: int | None = None,
        num_points: int = 256,
        variant: DenoiserVariant = "paper",
        orient_normals: bool | None = None,
        normal_step: float = 1.0,
        tangent_step: float = 1.0,
        iterations: int = 1,
        outlier_ratio: float | None = None,
        outlier_k: int = 4,
    ) -> None:
        """
        Args:
            k: neighbourhood size for kNN, PCA normals, means and normal averaging; ``None`` =
                16 for ``"paper"`` (paper Sec. V), 11 for ``"official"`` (the authors' code).
            num_points: points per output cloud (FPS).
            variant: ``"paper"`` (Algorithm 1) or ``"official"`` (the authors' order); see above.
            orient_normals: align neighbour-normal signs with the centre normal before averaging;
                ``None`` = ``True`` for ``"paper"``, ``False`` for ``"official"``.
            normal_step: ``α`` in the normal step, the fraction of the normal-direction offset
                from the local mean that is removed (1 = the paper's full projection).
            tangent_step: ``β`` in the tangent step, the fraction of the tangential offset from
                the local mean that is removed (1 = the paper's full projection).
            iterations: passes of (normal step, tangent step) before FPS, ``"paper"`` only
                (1 = Algorithm 1).
            outlier_ratio: ``None`` = no outlier step; a number (``3.0`` in the zoo's robust
                entries) = the isolation threshold, a multiple of the median neighbour distance.
            outlier_k: neighbours of the isolation rule.
        """
        super().__init__()
        if variant not in _DEFAULT_K:
            raise ValueError(f"GeometricDenoiser: variant must be 'paper' or 'official', got {variant!r}")
        k = _DEFAULT_K[variant] if k is None else k
        if k < 1:
            raise ValueError(f"GeometricDenoiser: k must be >= 1, got {k}")
        if num_points < 1:
            raise ValueError(f"GeometricDenoiser: num_points must be >= 1, got {num_points}")
        if iterations < 1:
            raise ValueError(f"GeometricDenoiser: iterations must be >= 1, got {iterations}")
        if variant == "official" and iterations != 1:
            raise ValueError(
                "GeometricDenoiser: variant='official' reproduces the authors' single pass, "
                f"got iterations={iterations}"
            )
        _check_outlier_settings("GeometricDenoiser", outlier_ratio, outlier_k)
        self.k = k
        self.num_points = num_points
        self.variant: DenoiserVariant = variant
        self.orient_normals = (variant == "paper") if orient_normals is None else orient_normals
        self.normal_step = normal_step
        self.tangent_step = tangent_step
        self.iterations = iterations
        self.outlier_ratio = None if outlier_ratio is None else float(outlier_ratio)
        self.outlier_k = outlier_k

    def extra_repr(self) -> str:
        return (
            f"k={self.k}, num_points={self.num_points}, variant={self.variant!r}, "
            f"orient_normals={self.orient_normals}, normal_step={self.normal_step}, "
            f"tangent_step={self.tangent_step}, iterations={self.iterations}, "
            f"outlier_ratio={self.outlier_ratio}, outlier_k={self.outlier_k}"
        )

    def forward(self, points: Tensor) -> Tensor:
        """``(..., N, 3)`` → ``(..., num_points, 3)``, any float dtype and device, no gradient.

        Raises:
            ValueError: if the last dim is not 3 or ``N < num_points``.
        """
        if points.ndim < 2 or points.shape[-1] != 3:
            raise ValueError(f"GeometricDenoiser: expected points (..., N, 3), got {tuple(points.shape)}")
        lead, n = points.shape[:-2], points.shape[-2]
        if n < self.num_points:
            raise ValueError(
                f"GeometricDenoiser: clouds have N={n} points, fewer than num_points={self.num_points} "
                f"(points {tuple(points.shape)})"
            )
        flat = points.detach().reshape(-1, n, 3)
        with torch.no_grad():
            flat = _without_outliers(flat, self.outlier_ratio, self.outlier_k)
            out = self._paper(flat) if self.variant == "paper" else self._official(flat)
        return out.reshape(*lead, self.num_points, 3)

    def _aggregated_normals(self, points: Tensor, neighbor_idx: Tensor) -> tuple[Tensor, Tensor]:
        """PCA normals of all points, averaged over each neighbourhood: ``n`` and ``x̄``, ``(B, N, 3)``."""
        pca = estimate_normals(points, neighbor_idx)
        averaged = average_neighbor_normals(pca.normals, neighbor_idx, orient=self.orient_normals)
        return F.normalize(averaged, dim=-1), pca.means

    def _paper(self, points: Tensor) -> Tensor:
        """Algorithm 1 on all points, then FPS: ``(B, N, 3)`` → ``(B, num_points, 3)``."""
        k = min(self.k, points.shape[1])
        x = points
        idx = None
        for _ in range(self.iterations):
            # a step moves each point a little: the last neighbourhoods start the next search
            _, idx = knn(x, x, k, start=idx)
            x = self._step(x, idx, tangent=False)
            # Lines 10-11: neighbourhoods and normals are re-estimated on the updated cloud.
            _, idx = knn(x, x, k, start=idx)
            x = self._step(x, idx, tangent=True)
        return gather_points(x, farthest_point_sample(x, self.num_points))

    def _step(self, x: Tensor, idx: Tensor, tangent: bool, kernel: bool | None = None) -> Tensor:
        """The normal (Eq. ``normal_update``) or tangent (Eq. ``tangent_update``) step with the
        neighbourhoods ``idx``: on CPU one compiled pass (:mod:`equiform.stages.denoiser_kernels`,
        equal to the eager functions to float rounding), else (or with ``kernel=False``) eager."""
        if kernel if kernel is not None else kernel_applies(x):
            # deferred: denoiser_kernels imports numba, which stays out of `import equiform`
            from equiform.stages.denoiser_kernels import projection_step

            return projection_step(x, idx, self.orient_normals, tangent, self.tangent_step if tangent else self.normal_step)
        normals, means = self._aggregated_normals(x, idx)
        if tangent:
            return _tangent_projection(x, normals, means, self.tangent_step)
        return _normal_projection(x, normals, means, self.normal_step)

    def _official(self, points: Tensor) -> Tensor:
        """Normal step on all points, FPS, tangent step on the samples: ``(B, N, 3)`` → ``(B, num_points, 3)``."""
        k = min(self.k, points.shape[1])
        _, idx = knn(points, points, k)
        normals, means = self._aggregated_normals(points, idx)
        x = _normal_projection(points, normals, means, self.normal_step)
        sample_idx = farthest_point_sample(x, self.num_points)  # (B, S)
        samples = gather_points(x, sample_idx)
        # Neighbours of the samples in the updated full cloud; the first step's aggregated normals
        # are averaged once more over them instead of re-running PCA.
        _, idx = knn(samples, x, k)
        averaged = average_neighbor_normals(
            normals, idx, orient=self.orient_normals, center_normals=gather_points(normals, sample_idx)
        )
        normals = F.normalize(averaged, dim=-1)
        return _tangent_projection(samples, normals, neighborhood_means(x, idx), self.tangent_step)
