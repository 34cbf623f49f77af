"""Surface normals of point clouds by local PCA, and neighbour-normal averaging.

Everything here is built from neighbour offsets ``x_j - x̄`` (never absolute coordinates), so
normals rotate with the cloud and ignore translations. The one exception is the fallback axis for
a neighbourhood whose points all coincide (there is no normal to rotate there).
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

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


def _cross_null_vector(m: Tensor) -> Tensor:
    """The longest cross product of two rows of each ``(..., 3, 3)`` matrix (unnormalised, ``(..., 3)``):
    for a rank-2 symmetric matrix it spans the null space."""
    r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    crosses = torch.stack([torch.linalg.cross(r0, r1), torch.linalg.cross(r0, r2), torch.linalg.cross(r1, r2)], -2)
    best = (crosses * crosses).sum(dim=-1).argmax(dim=-1)  # (...,)
    return torch.gather(crosses, -2, best[..., None, None].expand(*best.shape, 1, 3))[..., 0, :]


def _unit(v: Tensor) -> tuple[Tensor, Tensor]:
    """``v / |v|`` without an eps (tiny clouds are fine) and whether ``|v| > 0``, ``(..., 3)``, ``(..., 1)``."""
    length = v.norm(dim=-1, keepdim=True)
    ok = length > 0
    return v / torch.where(ok, length, torch.ones_like(length)), ok


def _smallest_eigenpairs(cov: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form eigen-decomposition of symmetric 3x3 matrices, in float64.

    Eigenvalues ``λ₁ <= λ₂ <= λ₃`` by the trigonometric formula of the characteristic cubic (Smith
    1961). The eigenvector of ``λ₁`` is then computed from whichever eigenvalue is better
    separated (a double root of the cubic is only accurate to ~sqrt(eps)):

    - ``λ₂ − λ₁ > λ₃ − λ₂`` (a plane-like neighbourhood): the longest cross product of two rows
      of ``A − λ₁ I``, which span the plane orthogonal to it;
    - otherwise (a line, or a plane with isotropic in-plane spread): the eigenvector ``v₃`` of
      ``λ₃`` the same way, then the smaller eigenvector of ``A`` restricted to the plane ``v₃⊥``
      (a 2x2 problem, by ``atan2``). For a line this is some vector exactly perpendicular to it.

    A matrix with three equal eigenvalues (isotropic or zero spread) gives ``+z``. Elementwise ops
    on ``(...,)`` tensors only: far cheaper than batched ``torch.linalg.eigh`` on many 3x3
    matrices, and each result depends on its own matrix only (not on the batch around it).

    Args:
        cov: ``(..., 3, 3)`` symmetric.

    Returns:
        unit vectors ``(..., 3)`` and ascending eigenvalues ``(..., 3)``, float64.
    """
    a = cov.to(torch.float64)
    eye = torch.eye(3, dtype=torch.float64, device=a.device)
    a00, a11, a22 = a[..., 0, 0], a[..., 1, 1], a[..., 2, 2]
    a01, a02, a12 = a[..., 0, 1], a[..., 0, 2], a[..., 1, 2]
    mean = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    p = torch.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    safe_p = torch.where(p > 0, p, torch.ones_like(p))
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    phi = torch.acos((det / (2 * safe_p**3)).clamp(-1.0, 1.0)) / 3
    largest = mean + 2 * p * torch.cos(phi)
    smallest = mean + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    middle = (3 * mean - largest - smallest).clamp(min=smallest, max=largest)
    eigenvalues = torch.stack([smallest, middle, largest], dim=-1)

    direct, direct_ok = _unit(_cross_null_vector(a - smallest[..., None, None] * eye))
    top, top_ok = _unit(_cross_null_vector(a - largest[..., None, None] * eye))
    # an orthonormal basis (u, w) of the plane orthogonal to the top eigenvector
    helper = torch.nn.functional.one_hot(top.abs().argmin(dim=-1), 3).to(torch.float64)
    u, _ = _unit(torch.linalg.cross(top, helper))
    w = torch.linalg.cross(top, u)
    au, aw = (a @ u[..., None])[..., 0], (a @ w[..., None])[..., 0]
    puu, pww, puw = (u * au).sum(-1), (w * aw).sum(-1), (u * aw).sum(-1)
    theta = 0.5 * torch.atan2(2 * puw, puu - pww)  # (cos, sin) is the larger in-plane eigenvector
    in_plane = -torch.sin(theta)[..., None] * u + torch.cos(theta)[..., None] * w

    fallback = torch.zeros_like(direct)
    fallback[..., 2] = 1.0
    use_direct = ((middle - smallest) > (largest - middle))[..., None] & direct_ok
    vector = torch.where(use_direct, direct, torch.where(top_ok & (p > 0)[..., None], in_plane, fallback))
    return vector, eigenvalues


def estimate_normals(points: Tensor, neighbor_idx: Tensor, method: Literal["closed_form", "eigh"] = "closed_form") -> NeighborhoodPCA:
    """Normals by PCA of each neighbourhood: the covariance eigenvector of the smallest eigenvalue.

    Sign rule: each normal is flipped so that the third moment of its neighbourhood along it,
    ``Σ_j (n·(x_j − x̄))³``, is non-negative. The sign an eigen-solver returns is
    implementation-defined (``eigh`` differs between LAPACK and cuSOLVER, and it does not rotate
    with the cloud); this rule depends on the geometry only, so normals are the same on every
    device and ``R·`` of the cloud gives ``R·`` of the normals. It is *not* a consistent surface
    orientation: under noise the third moment is close to symmetric and its sign is effectively
    random from point to point (see :func:`average_neighbor_normals`).

    Degenerate neighbourhoods never give NaN: a line (two zero eigenvalues) yields some unit
    vector perpendicular to it, chosen deterministically; a neighbourhood whose points all
    coincide (no spread at all) yields the fixed axis ``+z``, the only place where the result
    does not rotate with the cloud. Input must be finite. Callers here run under ``no_grad``.

    Args:
        points: ``(B, N, 3)``.
        neighbor_idx: ``(B, M, k)`` indices into ``N`` (e.g. from :func:`knn`; ``M = N`` when the
            queries are the points themselves).
        method: ``"closed_form"`` (default: :func:`_smallest_eigenpairs`, computed in float64) or
            ``"eigh"`` (batched ``torch.linalg.eigh`` in the input dtype, the straightforward
            reference; the two agree to float error wherever the smallest eigenvalue is simple).

    Returns:
        :class:`NeighborhoodPCA` with ``normals``, ``means``, ``eigenvalues``, each ``(B, M, 3)``
        in the dtype of ``points``.
    """
    neighbours = gather_points(points, neighbor_idx)  # (B, M, k, 3)
    k = neighbor_idx.shape[-1]
    means = neighbours.mean(dim=2)  # (B, M, 3)
    offsets = neighbours - means[:, :, None, :]
    ox, oy, oz = offsets.unbind(dim=-1)  # (B, M, k) each
    if method == "eigh":
        covariance = offsets.transpose(-1, -2) @ offsets / k  # (B, M, 3, 3)
        eigenvalues, eigenvectors = torch.linalg.eigh(covariance)  # ascending
        normals = eigenvectors[..., 0]  # (B, M, 3), unit
    elif method == "closed_form":
        # the six distinct covariance entries, each a (B, M) reduction over the k neighbours
        xx, yy, zz = (ox * ox).sum(-1), (oy * oy).sum(-1), (oz * oz).sum(-1)
        xy, xz, yz = (ox * oy).sum(-1), (ox * oz).sum(-1), (oy * oz).sum(-1)
        covariance = torch.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], dim=-1).reshape(*xx.shape, 3, 3) / k
        normals64, eigenvalues64 = _smallest_eigenpairs(covariance)
        normals, eigenvalues = normals64.to(points.dtype), eigenvalues64.to(points.dtype)
    else:
        raise ValueError(f"estimate_normals: method must be 'closed_form' or 'eigh', got {method!r}")
    # A zero covariance (all points coincide) has no normal; a solver would return an arbitrary axis.
    fallback = torch.zeros_like(normals)
    fallback[..., 2] = 1.0
    spread = covariance.diagonal(dim1=-2, dim2=-1).sum(dim=-1, keepdim=True) > 0  # (B, M, 1)
    normals = torch.where(spread, normals, fallback)
    along = ox * normals[..., 0, None] + oy * normals[..., 1, None] + oz * normals[..., 2, None]  # (B, M, k)
    third_moment = (along * along * along).sum(dim=-1, keepdim=True)  # (B, M, 1)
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
