"""Surface normals of point clouds by local PCA, and neighbour-normal averaging.

Everything here is built from neighbour offsets ``x_j - x̄`` (never absolute coordinates), so
normals rotate with the cloud and ignore translations. The one exception is the fallback axis for
a neighbourhood whose points all coincide (there is no normal to rotate there).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from equiform.geometry.neighbors import knn
from equiform.geometry.sampling import gather_points


class NeighborhoodPCA(NamedTuple):
    """Result of :func:`estimate_normals` (unpacks like a tuple).

    Attributes:
        normals: ``(B, M, 3)`` unit eigenvector of the smallest covariance eigenvalue, with the
            geometric sign rule of :func:`estimate_normals`.
        means: ``(B, M, 3)`` neighbourhood means ``x̄`` (paper Eq. ``x_mean``).
        eigenvalues: ``(B, M, 3)`` covariance eigenvalues, ascending, in squared input units.
    """

    normals: Tensor
    means: Tensor
    eigenvalues: Tensor


def neighborhood_means(points: Tensor, neighbor_idx: Tensor) -> Tensor:
    """Mean of each neighbourhood, ``x̄ = (1/k) Σ_j x_j`` (paper Eq. ``x_mean``).

    Args:
        points: ``(B, N, 3)``.
        neighbor_idx: ``(B, M, k)`` indices into ``N``.

    Returns:
        ``(B, M, 3)``.
    """
    return gather_points(points, neighbor_idx).mean(dim=2)


def estimate_normals(points: Tensor, neighbor_idx: Tensor) -> NeighborhoodPCA:
    """Normals by PCA of each neighbourhood: the covariance eigenvector of the smallest eigenvalue.

    Sign rule: each normal is flipped so that the third moment of its neighbourhood along it,
    ``Σ_j (n·(x_j − x̄))³``, is non-negative. The sign ``eigh`` returns is implementation-defined
    (it may differ between LAPACK and cuSOLVER, and it does not rotate with the cloud); this rule
    depends on the geometry only, so normals are the same on every device and ``R·`` of the cloud gives ``R·`` of
    the normals. It is *not* a consistent surface orientation: under noise the third moment is
    close to symmetric and its sign is effectively random from point to point (see
    :func:`average_neighbor_normals`).

    Degenerate neighbourhoods never give NaN: a line (two zero eigenvalues) yields some unit
    vector perpendicular to it, chosen deterministically by ``eigh``; a neighbourhood whose points
    all coincide (no spread at all) yields the fixed axis ``+z``, the only place where the result
    does not rotate with the cloud. Input must be finite. Differentiating through ``eigh`` is
    unstable at repeated eigenvalues; callers here run under ``no_grad``.

    Args:
        points: ``(B, N, 3)``.
        neighbor_idx: ``(B, M, k)`` indices into ``N`` (e.g. from :func:`knn`; ``M = N`` when the
            queries are the points themselves).

    Returns:
        :class:`NeighborhoodPCA` with ``normals``, ``means``, ``eigenvalues``, each ``(B, M, 3)``.
    """
    neighbours = gather_points(points, neighbor_idx)  # (B, M, k, 3)
    means = neighbours.mean(dim=2)  # (B, M, 3)
    offsets = neighbours - means[:, :, None, :]
    covariance = offsets.transpose(-1, -2) @ offsets / neighbor_idx.shape[-1]  # (B, M, 3, 3)
    eigenvalues, eigenvectors = torch.linalg.eigh(covariance)  # ascending
    normals = eigenvectors[..., 0]  # (B, M, 3), unit
    # A zero covariance (all points coincide) has no normal; eigh would return an arbitrary axis.
    fallback = torch.zeros_like(normals)
    fallback[..., 2] = 1.0
    spread = covariance.diagonal(dim1=-2, dim2=-1).sum(dim=-1, keepdim=True) > 0  # (B, M, 1)
    normals = torch.where(spread, normals, fallback)
    third_moment = ((offsets * normals[:, :, None, :]).sum(dim=-1) ** 3).sum(dim=-1, keepdim=True)  # (B, M, 1)
    normals = torch.where(third_moment < 0, -normals, normals)
    return NeighborhoodPCA(normals, means, eigenvalues)


def average_neighbor_normals(
    normals: Tensor, neighbor_idx: Tensor, orient: bool = True, center_normals: Tensor | None = None
) -> Tensor:
    """Mean of the neighbours' normals, ``(1/k) Σ_j s_j n_j`` (paper Algorithm 1, line 5).

    PCA normals have no consistent sign, so an unoriented mean (``s_j = 1``) lets opposite signs
    cancel. With ``orient`` each neighbour normal is first flipped to agree with the centre
    point's normal, ``s_j = sign(n_c · n_j)`` (``+1`` at exactly 0), so the mean only shrinks with
    the real spread of directions. The result is *not* renormalised so its length can be measured:
    1 when all neighbour normals agree, towards 0 as they spread or cancel. With ``orient`` the
    length is at least ``1/k`` when the centre is among its own neighbours.

    Args:
        normals: ``(B, N, 3)`` unit normals of the points that ``neighbor_idx`` indexes.
        neighbor_idx: ``(B, M, k)`` indices into ``N``.
        orient: align neighbour signs with the centre normal before averaging.
        center_normals: ``(B, M, 3)`` normal of each query (centre) point; default ``normals``
            itself, which requires ``M == N`` (queries are the points).

    Returns:
        ``(B, M, 3)`` averaged (unnormalised) normals.
    """
    neighbour_normals = gather_points(normals, neighbor_idx)  # (B, M, k, 3)
    if orient:
        if center_normals is None:
            if neighbor_idx.shape[1] != normals.shape[1]:
                raise ValueError(
                    f"average_neighbor_normals: center_normals is required when the {neighbor_idx.shape[1]} queries "
                    f"are not the {normals.shape[1]} points"
                )
            center_normals = normals
        agreement = (neighbour_normals * center_normals[:, :, None, :]).sum(dim=-1, keepdim=True)  # (B, M, k, 1)
        neighbour_normals = torch.where(agreement < 0, -neighbour_normals, neighbour_normals)
    return neighbour_normals.mean(dim=2)


def averaged_normal_lengths(points: Tensor, k: int, orient: bool = True) -> Tensor:
    """How well neighbour normals agree: the length of each point's averaged neighbour normal.

    The measurement behind the choice to orient normals before averaging: PCA normals of the
    ``k`` nearest neighbours (the point included) are averaged as the denoiser does (Algorithm 1,
    line 5), and the length of that mean is returned; 1 means all neighbour normals agree, small
    values mean they cancel, so the normalised mean follows whichever signs happen to win rather
    than the surface. ``k`` is clamped to ``N``.

    Args:
        points: ``(B, N, 3)``.
        k: neighbourhood size (for the normals and for the averaging).
        orient: see :func:`average_neighbor_normals`.

    Returns:
        ``(B, N)`` lengths in ``[0, 1]``.
    """
    with torch.no_grad():
        _, idx = knn(points, points, min(k, points.shape[1]))
        normals = estimate_normals(points, idx).normals
        return average_neighbor_normals(normals, idx, orient=orient).norm(dim=-1)
