"""Tests for the geometric denoiser (paper Algorithm 1) and the PCA normals it is built on."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import Tensor

from equiform.geometry import (
    apply_rigid,
    average_neighbor_normals,
    averaged_normal_lengths,
    estimate_normals,
    knn,
    random_rotation,
)
from equiform.stages.denoisers import (
    DenoiserVariant,
    FarthestPointSampler,
    GeometricDenoiser,
)

VARIANTS: list[DenoiserVariant] = ["paper", "official"]
SIGMAS = [0.005, 0.01, 0.02]
# Surfaces sit away from the origin, as objects do in a robot's world frame.
CENTER = torch.tensor([0.1, -0.2, 0.8], dtype=torch.float64)
PLANE_HALF = 0.25  # a 0.5 m x 0.5 m square
SPHERE_RADIUS = 0.15
BOX_HALF = torch.tensor([0.15, 0.10, 0.05], dtype=torch.float64)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _plane(g: torch.Generator, shape: tuple[int, int]) -> Tensor:
    """Uniform on the square ``|x|, |y| <= PLANE_HALF``, ``z = 0``: ``(B, N, 3)`` float64."""
    xy = (torch.rand(shape + (2,), generator=g, dtype=torch.float64) * 2 - 1) * PLANE_HALF
    return torch.cat([xy, torch.zeros(shape + (1,), dtype=torch.float64)], dim=-1)


def _plane_distance(p: Tensor) -> Tensor:
    return p[..., 2].abs()


def _sphere(g: torch.Generator, shape: tuple[int, int]) -> Tensor:
    v = torch.randn(shape + (3,), generator=g, dtype=torch.float64)
    return SPHERE_RADIUS * v / v.norm(dim=-1, keepdim=True)


def _sphere_distance(p: Tensor) -> Tensor:
    return (p.norm(dim=-1) - SPHERE_RADIUS).abs()


def _box(g: torch.Generator, shape: tuple[int, int]) -> Tensor:
    """Uniform (by area) on the surface of the box with half-sizes ``BOX_HALF``."""
    h = BOX_HALF
    face_area = torch.stack([h[1] * h[2], h[0] * h[2], h[0] * h[1]])  # faces normal to x, y, z
    axis = torch.multinomial(face_area, shape[0] * shape[1], replacement=True, generator=g).reshape(shape)
    p = (torch.rand(shape + (3,), generator=g, dtype=torch.float64) * 2 - 1) * h
    side = torch.where(torch.rand(shape, generator=g) < 0.5, -1.0, 1.0).to(torch.float64)
    return p.scatter(-1, axis[..., None], (side * h[axis])[..., None])


def _box_distance(p: Tensor) -> Tensor:
    q = p.abs() - BOX_HALF
    return (q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0)).abs()


SURFACES: dict[str, tuple[Callable[[torch.Generator, tuple[int, int]], Tensor], Callable[[Tensor], Tensor]]] = {
    "plane": (_plane, _plane_distance),
    "sphere": (_sphere, _sphere_distance),
    "box": (_box, _box_distance),
}


def _noisy_surface(name: str, sigma: float, shape: tuple[int, int], seed: int) -> Tensor:
    """World-frame noisy samples of a surface, ``(B, N, 3)`` float64."""
    g = _gen(seed)
    sample, _ = SURFACES[name]
    clean = sample(g, shape)
    return clean + sigma * torch.randn(clean.shape, generator=g, dtype=torch.float64) + CENTER


def _mean_surface_distance(name: str, world_points: Tensor) -> float:
    _, distance = SURFACES[name]
    return float(distance(world_points.to(torch.float64) - CENTER).mean())


def test_surface_samplers_lie_on_their_surfaces() -> None:
    for name, (sample, distance) in SURFACES.items():
        assert float(distance(sample(_gen(0), (2, 500))).max()) < 1e-12, name


# --- normals ---------------------------------------------------------------------------------


def test_pca_normals_of_a_sphere_are_radial() -> None:
    cloud = _noisy_surface("sphere", 0.0, (2, 1024), seed=1) - CENTER
    _, idx = knn(cloud, cloud, 16)
    pca = estimate_normals(cloud, idx)
    radial = cloud / cloud.norm(dim=-1, keepdim=True)
    alignment = (pca.normals * radial).sum(dim=-1).abs()
    assert float(alignment.min()) > 0.99
    assert float((pca.normals.norm(dim=-1) - 1).abs().max()) < 1e-12
    assert bool((pca.eigenvalues[..., :-1] <= pca.eigenvalues[..., 1:]).all())  # ascending


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pca_normals_rotate_with_the_cloud_sign_included(dtype: torch.dtype) -> None:
    # The geometric sign rule makes the normal itself (not only its axis) rotation-covariant.
    g = _gen(2)
    cloud = _noisy_surface("sphere", 0.01, (3, 400), seed=2).to(dtype)
    R = random_rotation((3,), generator=g, dtype=torch.float64).to(dtype)
    t = torch.rand(3, 3, generator=g, dtype=torch.float64).to(dtype)
    _, idx = knn(cloud, cloud, 16)
    moved = apply_rigid(R, t, cloud)
    _, idx_moved = knn(moved, moved, 16)
    assert torch.equal(idx, idx_moved)
    normals = estimate_normals(cloud, idx).normals
    moved_normals = estimate_normals(moved, idx_moved).normals
    err = float((moved_normals - apply_rigid(R, torch.zeros_like(t), normals)).abs().max())
    assert err < (1e-4 if dtype == torch.float32 else 1e-9)


def test_pca_normals_of_degenerate_neighbourhoods_are_finite_unit_vectors() -> None:
    g = _gen(3)
    repeated = torch.full((1, 20, 3), 0.3, dtype=torch.float32)
    zeros = torch.zeros(1, 20, 3)
    line = torch.linspace(0, 1, 20)[None, :, None] * torch.tensor([0.2, -0.5, 0.7])  # (1, 20, 3)
    plane = torch.cat([torch.rand(1, 20, 2, generator=g), torch.zeros(1, 20, 1)], dim=-1)
    for cloud in (repeated, zeros, line, plane):
        for k in (1, 2, 8, 20):
            _, idx = knn(cloud, cloud, k)
            normals = estimate_normals(cloud, idx).normals
            assert bool(torch.isfinite(normals).all())
            assert float((normals.norm(dim=-1) - 1).abs().max()) < 1e-5
    # All points coincide: no normal exists, the documented fallback axis is returned.
    _, idx = knn(zeros, zeros, 8)
    assert torch.equal(estimate_normals(zeros, idx).normals, torch.tensor([0.0, 0.0, 1.0]).expand(1, 20, 3))
    # A line: the normal is perpendicular to it.
    _, idx = knn(line, line, 8)
    direction = torch.tensor([0.2, -0.5, 0.7]) / torch.tensor([0.2, -0.5, 0.7]).norm()
    assert float((estimate_normals(line, idx).normals @ direction).abs().max()) < 1e-4


def test_oriented_average_ignores_the_signs_of_the_normals() -> None:
    g = _gen(4)
    cloud = _noisy_surface("sphere", 0.01, (2, 500), seed=4)
    _, idx = knn(cloud, cloud, 16)
    normals = estimate_normals(cloud, idx).normals
    flips = torch.where(torch.rand(2, 500, 1, generator=g) < 0.5, -1.0, 1.0).to(torch.float64)
    flipped = normals * flips
    averaged = average_neighbor_normals(normals, idx, orient=True)
    # Flipping a neighbour changes nothing; flipping the centre flips the mean.
    averaged_flipped = average_neighbor_normals(flipped, idx, orient=True)
    assert float((averaged_flipped - flips * averaged).abs().max()) < 1e-12
    assert float((average_neighbor_normals(flipped, idx, orient=False) - averaged).abs().max()) > 0.1


@pytest.mark.parametrize("name", ["plane", "sphere"])
@pytest.mark.parametrize("sigma", [0.005, 0.01])
def test_oriented_averaging_keeps_neighbour_normals_long(name: str, sigma: float) -> None:
    # Median length of the averaged neighbour normals (1 = all agree). Unoriented PCA signs are
    # arbitrary from point to point, so the plain mean cancels; the oriented mean does not.
    # Measured (1024 points, k = 16): plane 0.995 / 0.50 (sigma 0.005), 0.97 / 0.38 (0.01);
    # sphere 0.98 / 0.38, 0.96 / 0.36 (oriented / unoriented).
    cloud = _noisy_surface(name, sigma, (2, 1024), seed=5)
    oriented = float(averaged_normal_lengths(cloud, 16, orient=True).median())
    unoriented = float(averaged_normal_lengths(cloud, 16, orient=False).median())
    print(f"{name} sigma={sigma}: median averaged-normal length oriented {oriented:.3f}, unoriented {unoriented:.3f}")
    assert oriented > 0.9
    assert unoriented < 0.9


# --- denoiser --------------------------------------------------------------------------------


def test_defaults_follow_the_variant() -> None:
    paper, official = GeometricDenoiser(), GeometricDenoiser(variant="official")
    assert (paper.k, paper.orient_normals, paper.num_points) == (16, True, 256)
    assert (official.k, official.orient_normals) == (11, False)
    custom = GeometricDenoiser(k=5, variant="official", orient_normals=True)
    assert (custom.k, custom.orient_normals) == (5, True)


def test_bad_arguments_are_rejected() -> None:
    with pytest.raises(ValueError, match="variant"):
        GeometricDenoiser(variant="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="iterations"):
        GeometricDenoiser(variant="official", iterations=2)
    with pytest.raises(ValueError, match="k must be"):
        GeometricDenoiser(k=0)
    with pytest.raises(ValueError, match="fewer than num_points"):
        GeometricDenoiser(num_points=64)(torch.rand(2, 63, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        GeometricDenoiser(num_points=4)(torch.rand(2, 63, 6))


@pytest.mark.parametrize("variant", VARIANTS)
def test_zero_steps_reduce_to_farthest_point_sampling(variant: DenoiserVariant) -> None:
    cloud = _noisy_surface("box", 0.01, (2, 512), seed=6)
    denoiser = GeometricDenoiser(num_points=64, variant=variant, normal_step=0.0, tangent_step=0.0)
    assert float((denoiser(cloud) - FarthestPointSampler(64)(cloud)).abs().max()) == 0.0


@pytest.mark.parametrize("variant", VARIANTS)
def test_leading_dims_dtype_and_no_gradient(variant: DenoiserVariant) -> None:
    cloud = _noisy_surface("sphere", 0.01, (6, 300), seed=7).reshape(2, 3, 300, 3).float().requires_grad_()
    out = GeometricDenoiser(num_points=50, variant=variant)(cloud)
    assert out.shape == (2, 3, 50, 3)
    assert out.dtype == torch.float32
    assert not out.requires_grad


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_denoiser_commutes_with_rigid_motions(variant: DenoiserVariant, dtype: torch.dtype) -> None:
    # Noisy random clouds: no kNN/FPS ties and no symmetric neighbourhoods that float error could flip.
    g = _gen(8)
    clouds = torch.cat(
        [_noisy_surface("sphere", 0.01, (2, 512), seed=8), _noisy_surface("box", 0.01, (2, 512), seed=9)]
    ).to(dtype)
    R = random_rotation((4,), generator=g, dtype=torch.float64).to(dtype)
    t = (torch.rand(4, 3, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)  # up to 1 m
    denoiser = GeometricDenoiser(num_points=128, variant=variant)
    moved_then_denoised = denoiser(apply_rigid(R, t, clouds))
    denoised_then_moved = apply_rigid(R, t, denoiser(clouds))
    if dtype == torch.float64:
        assert float((moved_then_denoised - denoised_then_moved).abs().max()) < 1e-9
    else:
        # float32 at 1 m has ~1e-5 relative error in squared distances, enough to swap the order
        # in which FPS takes two nearly equidistant points (it does so in one of these clouds);
        # the set, which is what the permutation-invariant encoder sees, stays the same.
        assert _hausdorff(moved_then_denoised, denoised_then_moved) < 1e-4
        per_point = (moved_then_denoised - denoised_then_moved).norm(dim=-1)
        assert float((per_point < 1e-4).float().mean()) > 0.95


def _hausdorff(a: Tensor, b: Tensor) -> float:
    """Symmetric Hausdorff distance between point sets ``(B, M, 3)``, max over the batch."""
    a_to_b, _ = knn(a, b, 1)
    b_to_a, _ = knn(b, a, 1)
    return float(torch.cat([a_to_b, b_to_a], dim=1).max().sqrt())


def _distance_table(variant: DenoiserVariant) -> dict[tuple[str, float], tuple[float, float]]:
    """Mean point-to-surface distance (m) before/after the denoiser, per (surface, sigma)."""
    denoiser = GeometricDenoiser(variant=variant)
    table = {}
    for seed, name in enumerate(SURFACES):
        for sigma in SIGMAS:
            noisy = _noisy_surface(name, sigma, (2, 1024), seed=10 + seed)
            # float32 input, as the policy gets it.
            table[(name, sigma)] = (
                _mean_surface_distance(name, noisy),
                _mean_surface_distance(name, denoiser(noisy.float())),
            )
    return table


@pytest.mark.parametrize("variant", VARIANTS)
def test_denoiser_brings_noisy_points_closer_to_the_surface(variant: DenoiserVariant) -> None:
    # 1024 noisy points -> 256; Gaussian noise of std sigma on every coordinate.
    table = _distance_table(variant)
    for (name, sigma), (before, after) in table.items():
        print(f"{variant} {name} sigma={sigma}: mean distance {before * 1e3:.2f} mm -> {after * 1e3:.2f} mm")
    for (name, sigma), (before, after) in table.items():
        assert after < before, (name, sigma)
        if sigma == 0.01:
            assert after < 0.7 * before, (name, sigma, before, after)


def test_step_sizes_and_iterations_on_a_plane() -> None:
    # A plane has no curvature, so the local-mean reference is unbiased and more smoothing helps:
    # measured 7.8 mm noisy, 5.5 mm with alpha = 0.5, 2.8 mm with one pass, 1.5 mm with two.
    # (On curved surfaces extra passes shrink the surface towards the neighbourhood means.)
    noisy = _noisy_surface("plane", 0.01, (2, 1024), seed=3).float()
    before = _mean_surface_distance("plane", noisy)
    half = _mean_surface_distance("plane", GeometricDenoiser(normal_step=0.5)(noisy))
    one = _mean_surface_distance("plane", GeometricDenoiser()(noisy))
    two = _mean_surface_distance("plane", GeometricDenoiser(iterations=2)(noisy))
    assert before > half > one > two
    assert two < 0.7 * one


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_clouds_give_finite_output(variant: DenoiserVariant, dtype: torch.dtype) -> None:
    g = _gen(11)
    direction = torch.tensor([0.3, -0.4, 0.5], dtype=dtype)
    direction = direction / direction.norm()
    line = 0.8 + torch.rand(2, 40, 1, generator=g, dtype=dtype) * direction
    plane = torch.cat([torch.rand(2, 40, 2, generator=g, dtype=dtype), torch.full((2, 40, 1), 0.8, dtype=dtype)], -1)
    random = torch.rand(2, 20, 3, generator=g, dtype=dtype)
    clouds = {
        "fewer points than k": torch.rand(2, 5, 3, generator=g, dtype=dtype),
        "single point": torch.rand(2, 1, 3, generator=g, dtype=dtype),
        "all repeated": torch.full((2, 40, 3), 0.5, dtype=dtype),
        "every point twice": torch.cat([random, random], dim=1),
        "line": line,
        "plane": plane,
    }
    for name, cloud in clouds.items():
        num_points = min(4, cloud.shape[1])
        out = GeometricDenoiser(num_points=num_points, variant=variant)(cloud)
        assert out.shape == (2, num_points, 3), name
        assert bool(torch.isfinite(out).all()), name
    denoiser = GeometricDenoiser(num_points=4, variant=variant)
    eps = 1e-5 if dtype == torch.float32 else 1e-12
    # Flat input stays flat: points never leave a line or a plane.
    on_line = denoiser(line) - 0.8
    off_line = on_line - (on_line @ direction)[..., None] * direction
    assert float(off_line.norm(dim=-1).max()) < eps
    assert float((denoiser(plane)[..., 2] - 0.8).abs().max()) < eps
    # Coinciding points stay where they are.
    assert float((denoiser(clouds["all repeated"]) - 0.5).abs().max()) < eps
