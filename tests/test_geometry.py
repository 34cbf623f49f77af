"""Tests for equiform.geometry: rotations, rigid transforms, kNN, FPS, Chamfer distance."""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from equiform.geometry import (
    apply_rigid,
    apply_rotation,
    axis_angle_from_matrix,
    chamfer_distance,
    compose_rigid,
    encode_matrix,
    farthest_point_sample,
    from_homogeneous,
    gather_points,
    invert_rigid,
    knn,
    matrix_from,
    matrix_from_axis_angle,
    matrix_from_quat_wxyz,
    matrix_from_quat_xyzw,
    matrix_from_rot6d,
    quat_wxyz_from_matrix,
    quat_xyzw_from_matrix,
    random_rotation,
    random_yaw_rotation,
    rot6d_from_matrix,
    rotation_dim,
    to_homogeneous,
    yaw_rotation,
)

TOL = {torch.float32: 1e-6, torch.float64: 1e-12}
DTYPES = [torch.float32, torch.float64]
HAS_NUMBA = importlib.util.find_spec("numba") is not None


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _test_rotations(dtype: torch.dtype) -> torch.Tensor:
    """Random + near-identity + near-180deg + exactly-180deg rotations, (K, 3, 3).

    Built in float64 (exactly orthonormal up to 1e-16) and then cast, so float32 errors measure
    the conversions, not the input.
    """
    g = _gen(0)
    axes = torch.randn(200, 3, generator=g, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    angles = [1e-9, 1e-6, 1e-4, 1e-2, math.pi - 1e-2, math.pi - 1e-5, math.pi - 1e-8, math.pi]
    special = [matrix_from_axis_angle(axes * a) for a in angles]
    diag = torch.diag_embed(torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1], [1, 1, 1]], dtype=torch.float64))
    R = torch.cat([random_rotation((1000,), generator=g, dtype=torch.float64), diag, *special])
    return R.to(dtype)


def _max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a - b).abs().max().item()


# ----------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------


def test_rotation_dim() -> None:
    dims = [rotation_dim(e) for e in ("quat_xyzw", "quat_wxyz", "rot6d", "axis_angle", "matrix")]
    assert dims == [4, 4, 6, 3, 9]
    with pytest.raises(ValueError):
        rotation_dim("euler")  # type: ignore[arg-type]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("encoding", ["quat_xyzw", "quat_wxyz", "rot6d", "axis_angle", "matrix"])
def test_matrix_round_trip(encoding: str, dtype: torch.dtype) -> None:
    R = _test_rotations(dtype)
    code = encode_matrix(R, encoding)  # type: ignore[arg-type]
    expected_shape = (R.shape[0], 3, 3) if encoding == "matrix" else (R.shape[0], rotation_dim(encoding))  # type: ignore[arg-type]
    assert code.shape == expected_shape and code.dtype == dtype
    R_back = matrix_from(code, encoding)  # type: ignore[arg-type]
    assert _max_err(R_back, R) < TOL[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_conventions(dtype: torch.dtype) -> None:
    R = _test_rotations(dtype)
    xyzw = quat_xyzw_from_matrix(R)
    wxyz = quat_wxyz_from_matrix(R)
    # Same rotation, components permuted; w >= 0 and unit norm.
    assert torch.equal(wxyz, xyzw[:, [3, 0, 1, 2]])
    assert xyzw[:, 3].min().item() >= 0.0
    assert _max_err(xyzw.norm(dim=-1), torch.ones(len(R), dtype=dtype)) < TOL[dtype]
    # Unnormalised quaternions: both decoders agree and normalise.
    q = torch.randn(500, 4, generator=_gen(1), dtype=dtype) * 3.0
    R_xyzw = matrix_from_quat_xyzw(q)
    R_wxyz = matrix_from_quat_wxyz(q[:, [3, 0, 1, 2]])
    assert _max_err(R_xyzw, R_wxyz) < TOL[dtype]
    # Known rotation: 90deg about +z is (0, 0, sin45, cos45).
    s = math.sqrt(0.5)
    Rz = matrix_from_quat_xyzw(torch.tensor([0.0, 0.0, s, s], dtype=dtype))
    assert _max_err(Rz, yaw_rotation(torch.tensor(math.pi / 2, dtype=dtype))) < TOL[dtype]
    # Quaternion -> matrix -> quaternion is the identity on the w >= 0 hemisphere.
    q_unit = q / q.norm(dim=-1, keepdim=True)
    q_unit = q_unit * torch.where(q_unit[:, 3:] < 0, -1.0, 1.0).to(dtype)
    assert _max_err(quat_xyzw_from_matrix(matrix_from_quat_xyzw(q_unit)), q_unit) < 10 * TOL[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_quaternion_is_identity(dtype: torch.dtype) -> None:
    q = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1e-30, 0.0, 0.0, 0.0]], dtype=dtype, requires_grad=True)
    R = matrix_from_quat_xyzw(q)
    eye = torch.eye(3, dtype=dtype)
    assert _max_err(R[0], eye) == 0.0
    # A tiny but nonzero quaternion is a valid rotation (180deg about x), not underflowed garbage.
    assert _max_err(R[1], torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype))) < TOL[dtype]
    R.sum().backward()
    assert torch.isfinite(q.grad).all().item()


def test_rot6d_layout_and_columns_property() -> None:
    dtype = torch.float64
    g = _gen(2)
    R = random_rotation((100,), generator=g, dtype=dtype)
    Rp = random_rotation((100,), generator=g, dtype=dtype)
    x = rot6d_from_matrix(R)
    # Layout: (r00, r10, r20, r01, r11, r21).
    assert torch.equal(x, torch.stack([R[:, 0, 0], R[:, 1, 0], R[:, 2, 0], R[:, 0, 1], R[:, 1, 1], R[:, 2, 1]], -1))
    lhs = rot6d_from_matrix(Rp @ R)
    rhs = torch.cat([(Rp @ x[:, :3, None])[..., 0], (Rp @ x[:, 3:, None])[..., 0]], dim=-1)
    assert _max_err(lhs, rhs) < 1e-12


@pytest.mark.parametrize("dtype", DTYPES)
def test_rot6d_gram_schmidt_degenerate(dtype: torch.dtype) -> None:
    a = torch.tensor([0.3, -1.2, 0.5], dtype=dtype)
    z = torch.zeros(3, dtype=dtype)
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=dtype)
    cases = [
        torch.cat([z, z]),  # all zero
        torch.cat([a, 2.5 * a]),  # parallel
        torch.cat([a, -a]),  # anti-parallel
        torch.cat([a, a + 1e-9 * ex]),  # nearly parallel
        torch.cat([z, a]),  # first column zero
        torch.cat([a, z]),  # second column zero
        torch.cat([ex, ex]),  # parallel along the fallback helper's choice
        torch.cat([1e-30 * a, 1e-30 * torch.tensor([0.0, 0.0, 1.0], dtype=dtype)]),  # tiny scale
    ]
    x = torch.stack(cases).requires_grad_(True)
    R = matrix_from_rot6d(x)
    assert torch.isfinite(R).all().item()
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    assert _max_err(R.transpose(-1, -2) @ R, eye) < 10 * TOL[dtype]
    assert _max_err(torch.linalg.det(R), torch.ones(len(cases), dtype=dtype)) < 10 * TOL[dtype]
    # First column follows a1 whenever a1 is nonzero.
    b1 = a / a.norm()
    assert _max_err(R[1, :, 0], b1) < TOL[dtype]
    R.square().sum().backward()
    assert torch.isfinite(x.grad).all().item()
    # Non-degenerate but unnormalised input: Gram-Schmidt of (a1, a2).
    a1, a2 = torch.tensor([2.0, 0, 0], dtype=dtype), torch.tensor([5.0, 3.0, 0], dtype=dtype)
    assert _max_err(matrix_from_rot6d(torch.cat([a1, a2])), torch.eye(3, dtype=dtype)) < TOL[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_angle_small_and_large(dtype: torch.dtype) -> None:
    v0 = torch.zeros(3, dtype=dtype, requires_grad=True)
    R0 = matrix_from_axis_angle(v0)
    assert _max_err(R0, torch.eye(3, dtype=dtype)) == 0.0
    R0.sum().backward()
    assert torch.isfinite(v0.grad).all().item()
    # Gradient at 0 is d/dv of [v]_x, i.e. the skew basis: sum of all entries -> 0.
    assert v0.grad.abs().max().item() < TOL[dtype]
    # Log of exp on angles in (0, pi), including tiny ones.
    g = _gen(3)
    axis = torch.randn(300, 3, generator=g, dtype=dtype)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.cat([torch.rand(294, generator=g, dtype=dtype) * (math.pi - 1e-3),
                       torch.tensor([0.0, 1e-12, 1e-7, 1e-4, 2e-3, math.pi - 1e-3], dtype=dtype)])  # fmt: skip
    v = axis * angle[:, None]
    v_back = axis_angle_from_matrix(matrix_from_axis_angle(v))
    # float32: log near pi is conditioned ~1/sin(angle); the tested angles keep it < 1e-5.
    assert _max_err(v_back, v) < {torch.float32: 1e-5, torch.float64: 1e-10}[dtype]
    # Exactly pi about z: angle recovered, axis up to sign.
    R_pi = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=dtype))
    v_pi = axis_angle_from_matrix(R_pi)
    assert abs(v_pi.norm().item() - math.pi) < TOL[dtype] and abs(abs(v_pi[2].item()) - math.pi) < TOL[dtype]
    # Gradient of the log near identity is finite.
    R_small = matrix_from_axis_angle(torch.tensor([1e-8, 0.0, 0.0], dtype=dtype)).requires_grad_(True)
    axis_angle_from_matrix(R_small).sum().backward()
    assert torch.isfinite(R_small.grad).all().item()


def test_matrix_encoding_shapes() -> None:
    R = random_rotation((2, 5), generator=_gen(4))
    flat = R.reshape(2, 5, 9)
    assert torch.equal(matrix_from(flat, "matrix"), R)  # row-major (..., 9)
    assert torch.equal(matrix_from(R, "matrix"), R)
    assert encode_matrix(R, "rot6d").shape == (2, 5, 6)
    with pytest.raises(ValueError):
        matrix_from(torch.zeros(2, 5), "rot6d")
    with pytest.raises(ValueError):
        matrix_from(torch.zeros(2, 4, 4), "matrix")


@pytest.mark.parametrize("dtype", DTYPES)
def test_random_rotations(dtype: torch.dtype) -> None:
    R = random_rotation((4000,), generator=_gen(5), dtype=dtype)
    assert R.shape == (4000, 3, 3) and R.dtype == dtype
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    assert _max_err(R.transpose(-1, -2) @ R, eye) < 10 * TOL[dtype]
    assert _max_err(torch.linalg.det(R), torch.ones(4000, dtype=dtype)) < 10 * TOL[dtype]
    # Haar measure: E[R] = 0 (std of each entry's mean ~ 1/sqrt(3 * 4000) ~ 0.009).
    assert R.mean(dim=0).abs().max().item() < 0.05
    # Deterministic given the generator.
    assert torch.equal(random_rotation((3,), generator=_gen(7), dtype=dtype),
                       random_rotation((3,), generator=_gen(7), dtype=dtype))  # fmt: skip

    Y = random_yaw_rotation((2000,), max_angle=0.5, generator=_gen(6), dtype=dtype)
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    assert _max_err(Y @ ez, ez.expand(2000, 3)) < TOL[dtype]  # +z is fixed
    yaw = torch.atan2(Y[:, 1, 0], Y[:, 0, 0])
    assert yaw.abs().max().item() <= 0.5 + TOL[dtype]
    assert yaw.min().item() < -0.45 and yaw.max().item() > 0.45  # spans the range


# ----------------------------------------------------------------------------------------------
# Rigid transforms
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_rigid_transforms(dtype: torch.dtype) -> None:
    g = _gen(8)
    R1, R2 = random_rotation((4,), generator=g, dtype=dtype), random_rotation((4,), generator=g, dtype=dtype)
    t1, t2 = torch.randn(4, 3, generator=g, dtype=dtype), torch.randn(4, 3, generator=g, dtype=dtype)
    x = torch.randn(4, 50, 3, generator=g, dtype=dtype)
    tol = 10 * TOL[dtype]

    # apply_rigid matches the per-point definition R x + t.
    ref = torch.einsum("bij,bnj->bni", R1, x) + t1[:, None]
    assert _max_err(apply_rigid(R1, t1, x), ref) < tol
    assert _max_err(apply_rotation(R1, x), ref - t1[:, None]) < tol

    # Composition applies T2 first.
    R12, t12 = compose_rigid(R1, t1, R2, t2)
    assert _max_err(apply_rigid(R12, t12, x), apply_rigid(R1, t1, apply_rigid(R2, t2, x))) < tol

    # T o T^-1 = T^-1 o T = identity.
    Ri, ti = invert_rigid(R1, t1)
    eye = torch.eye(3, dtype=dtype).expand(4, 3, 3)
    for Ra, ta in (compose_rigid(R1, t1, Ri, ti), compose_rigid(Ri, ti, R1, t1)):
        assert _max_err(Ra, eye) < tol and ta.abs().max().item() < tol
    assert _max_err(apply_rigid(Ri, ti, apply_rigid(R1, t1, x)), x) < tol

    # Homogeneous form: same composition, exact round trip, broadcasting of leading dims.
    M1, M2 = to_homogeneous(R1, t1), to_homogeneous(R2, t2)
    assert M1.shape == (4, 4, 4)
    assert _max_err(to_homogeneous(R12, t12), M1 @ M2) < tol
    R_back, t_back = from_homogeneous(M1)
    assert torch.equal(R_back, R1) and torch.equal(t_back, t1)
    assert to_homogeneous(R1[0], t1).shape == (4, 4, 4)
    assert torch.equal(M1[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=dtype).expand(4, 4))


def test_to_homogeneous_is_differentiable() -> None:
    t = torch.randn(2, 3, requires_grad=True)
    R = random_rotation((2,), generator=_gen(9)).requires_grad_(True)
    to_homogeneous(R, t).sum().backward()
    assert torch.equal(t.grad, torch.ones(2, 3)) and torch.equal(R.grad, torch.ones(2, 3, 3))


# ----------------------------------------------------------------------------------------------
# kNN
# ----------------------------------------------------------------------------------------------


def _knn_reference(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Brute force in float64: full distance matrix + full stable argsort."""
    dist = torch.cdist(query.double(), points.double())
    return dist.argsort(dim=-1, stable=True)[..., :k]


@pytest.mark.parametrize("dtype", DTYPES)
def test_knn_matches_brute_force(dtype: torch.dtype) -> None:
    g = _gen(10)
    points = torch.rand(3, 300, 3, generator=g, dtype=dtype)
    query = torch.rand(3, 77, 3, generator=g, dtype=dtype)
    k = 12
    for q in (points, query):
        sq, idx = knn(q, points, k, chunk_size=32)  # several chunks, last one partial
        ref = _knn_reference(q, points, k)
        assert idx.dtype == torch.int64 and idx.shape == (3, q.shape[1], k)
        assert (idx != ref).sum().item() == 0
        ref_sq = ((q[:, :, None] - gather_points(points, ref)) ** 2).sum(-1)
        assert _max_err(sq, ref_sq) < TOL[dtype]
        assert (sq[..., 1:] >= sq[..., :-1]).all().item()  # ascending
        # Chunking does not change the result.
        sq_all, idx_all = knn(q, points, k, chunk_size=10_000)
        assert torch.equal(idx_all, idx) and torch.equal(sq_all, sq)
    # Query == points: each point is its own first neighbour at distance exactly 0.
    sq, idx = knn(points, points, 1)
    assert torch.equal(idx[..., 0], torch.arange(300).expand(3, 300))
    assert sq.abs().max().item() == 0.0


def test_knn_ties_break_by_lower_index() -> None:
    # Integer grid: many exactly equidistant neighbours; distances are exact in float32.
    r = torch.arange(5.0)
    grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(1, -1, 3)
    perm = torch.randperm(grid.shape[1], generator=_gen(11))
    grid = grid[:, perm]  # so that index order is unrelated to geometry
    for k in (1, 2, 7, 19, 27):
        sq, idx = knn(grid, grid, k, chunk_size=16)
        assert (idx != _knn_reference(grid, grid, k)).sum().item() == 0
    # Duplicated points: the lower-index copy comes first.
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0]]])
    _, idx = knn(pts, pts, 4)
    assert idx[0].tolist() == [[0, 2, 1, 3], [1, 3, 0, 2], [0, 2, 1, 3], [1, 3, 0, 2]]


def test_knn_errors_and_gradients() -> None:
    p = torch.rand(2, 10, 3)
    with pytest.raises(ValueError, match=r"\(2, 10, 3\)"):
        knn(p, p, 11)
    with pytest.raises(ValueError):
        knn(p[0], p, 3)
    with pytest.raises(ValueError):
        knn(torch.rand(3, 4, 3), p, 3)
    for bad in (torch.zeros(2, 9, 3, dtype=torch.int64), torch.zeros(2, 10), torch.zeros(2, 10, 3)):  # shape, rank, float
        with pytest.raises(ValueError, match=r"start must be integer indices \(B, M, s\) = \(2, 10, s\)"):
            knn(p, p, 3, start=bad)
    # Gradients of the returned distances equal those of the brute-force expression.
    q = torch.rand(2, 6, 3, generator=_gen(12), dtype=torch.float64, requires_grad=True)
    pts = torch.rand(2, 10, 3, generator=_gen(13), dtype=torch.float64, requires_grad=True)
    sq, idx = knn(q, pts, 4)
    sq.sum().backward()
    gq, gp = q.grad.clone(), pts.grad.clone()
    q.grad = None
    pts.grad = None
    ((q[:, :, None] - gather_points(pts, idx)) ** 2).sum().backward()
    assert _max_err(gq, q.grad) < 1e-12 and _max_err(gp, pts.grad) < 1e-12


def test_knn_memory_bounded_default_chunk() -> None:
    # Large B*N: the default chunk keeps each distance block at ~4M pairs.
    p = torch.rand(64, 1024, 3, generator=_gen(14))
    sq, idx = knn(p[:, :40], p, 4)
    assert sq.shape == (64, 40, 4)
    assert torch.equal(idx[..., 0], torch.arange(40).expand(64, 40))


# ----------------------------------------------------------------------------------------------
# Farthest point sampling
# ----------------------------------------------------------------------------------------------


def _naive_fps(cloud: np.ndarray, num_samples: int, start: int) -> list[int]:
    """Deliberately naive FPS on numpy scalars (same dtype and operation order as the library).

    For every candidate, recompute the distance to every chosen point; keep the strictly larger
    minimum, so ties go to the lowest index; chosen points are never candidates.
    """
    scalar = cloud.dtype.type
    rows = [[scalar(v) for v in row] for row in cloud]
    chosen = [start]
    while len(chosen) < num_samples:
        best, best_dist = -1, None
        for i, p in enumerate(rows):
            if i in chosen:
                continue
            nearest = None
            for j in chosen:
                c = rows[j]
                d = (p[0] - c[0]) * (p[0] - c[0])
                for a in range(1, len(p)):
                    d = d + (p[a] - c[a]) * (p[a] - c[a])
                if nearest is None or d < nearest:
                    nearest = d
            if best_dist is None or nearest > best_dist:
                best, best_dist = i, nearest
        chosen.append(best)
    return chosen


BACKENDS = ["torch"] + (["numba"] if HAS_NUMBA else [])


def test_argmax_returns_first_maximum() -> None:
    # The torch FPS relies on this documented behaviour for its tie-break.
    x = torch.tensor([[0.0, 3.0, 1.0, 3.0, 3.0], [2.0, 2.0, 2.0, 2.0, 2.0]])
    assert torch.argmax(x, dim=1).tolist() == [1, 0]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("start_index", [0, 5])
def test_fps_matches_naive_reference(backend: str, start_index: int) -> None:
    g = _gen(20)
    clouds = torch.rand(3, 120, 3, generator=g) * torch.tensor([1.0, 2.0, 0.5])
    idx = farthest_point_sample(clouds, 24, start_index=start_index, backend=backend)  # type: ignore[arg-type]
    assert idx.shape == (3, 24) and idx.dtype == torch.int64
    for b in range(3):
        assert idx[b].tolist() == _naive_fps(clouds[b].numpy(), 24, start_index)
        assert len(set(idx[b].tolist())) == 24  # unique


@pytest.mark.parametrize("backend", BACKENDS)
def test_fps_ties_and_duplicates(backend: str) -> None:
    # Integer grid (exact ties everywhere) and a cloud with duplicates (zero distances).
    r = torch.arange(4.0)
    grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(1, -1, 3)
    for start in (0, 5):
        idx = farthest_point_sample(grid, 64, start_index=start, backend=backend)  # type: ignore[arg-type]
        assert idx[0].tolist() == _naive_fps(grid[0].numpy(), 64, start)
    dup = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [0.5, 0, 0]]])
    idx = farthest_point_sample(dup, 6, backend=backend)  # type: ignore[arg-type]
    assert idx[0].tolist() == [0, 1, 5, 2, 3, 4]
    assert farthest_point_sample(torch.zeros(2, 7, 3), 7, start_index=3, backend=backend).tolist() == [  # type: ignore[arg-type]
        [3, 0, 1, 2, 4, 5, 6]
    ] * 2


@pytest.mark.skipif(not HAS_NUMBA, reason="numba not installed")
def test_fps_backends_agree_exactly() -> None:
    g = _gen(21)
    n_mismatch = 0
    for trial in range(6):
        n = int(torch.randint(50, 2000, (1,), generator=g))
        clouds = torch.randn(4, n, 3, generator=g) * float(10 ** torch.randint(-2, 3, (1,), generator=g))
        if trial % 3 == 2:
            clouds = clouds.round()  # creates duplicates and exact ties
        m = min(n, 256)
        if trial % 2:
            clouds = clouds.double()
        for start in (0, 5):
            a = farthest_point_sample(clouds, m, start_index=start, backend="torch")
            b = farthest_point_sample(clouds, m, start_index=start, backend="numba")
            c = farthest_point_sample(clouds, m, start_index=start, backend="auto")
            n_mismatch += int((a != b).sum()) + int((a != c).sum())
    assert n_mismatch == 0


def test_fps_float64_and_errors() -> None:
    cloud = torch.rand(2, 80, 3, generator=_gen(22), dtype=torch.float64)
    idx = farthest_point_sample(cloud, 16, start_index=5)  # "auto": numba, float64 arithmetic
    for b in range(2):
        assert idx[b].tolist() == _naive_fps(cloud[b].numpy(), 16, 5)
    with pytest.raises(ValueError, match=r"\(2, 80, 3\)"):
        farthest_point_sample(cloud, 81)
    with pytest.raises(ValueError):
        farthest_point_sample(cloud, 4, start_index=80)
    with pytest.raises(ValueError):
        farthest_point_sample(cloud[0], 4)
    # requires_grad input works (no gradient flows through indices).
    assert farthest_point_sample(cloud.clone().requires_grad_(True), 16, start_index=5).tolist() == idx.tolist()


def test_gather_points() -> None:
    pts = torch.arange(2 * 5 * 4, dtype=torch.float32).reshape(2, 5, 4)
    idx = torch.tensor([[4, 0], [1, 1]])
    out = gather_points(pts, idx)
    assert out.shape == (2, 2, 4) and torch.equal(out, torch.stack([pts[0, [4, 0]], pts[1, [1, 1]]]))
    idx3 = torch.tensor([[[0, 1, 2]], [[3, 4, 0]]])
    out3 = gather_points(pts, idx3)
    assert out3.shape == (2, 1, 3, 4) and torch.equal(out3[1, 0], pts[1, [3, 4, 0]])


# ----------------------------------------------------------------------------------------------
# Chamfer distance
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_chamfer_distance(dtype: torch.dtype) -> None:
    g = _gen(30)
    x = torch.rand(3, 100, 3, generator=g, dtype=dtype)
    assert chamfer_distance(x, x).item() == 0.0
    # Permuting a cloud does not change it.
    assert chamfer_distance(x, x[:, torch.randperm(100, generator=g)], reduction="sum").item() == 0.0
    # Single points: each direction contributes |s|^2.
    p = torch.rand(4, 1, 3, generator=g, dtype=dtype)
    shift = torch.tensor([0.3, -0.4, 1.2], dtype=dtype)
    per_batch = chamfer_distance(p, p + shift, reduction="none")
    assert per_batch.shape == (4,)
    assert _max_err(per_batch, 2 * shift.square().sum().expand(4)) < 10 * TOL[dtype]
    # Against brute force on different clouds, with reductions.
    y = torch.rand(3, 70, 3, generator=g, dtype=dtype)
    d = torch.cdist(x.double(), y.double()).square()
    ref = d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)
    assert _max_err(chamfer_distance(x, y, reduction="none").double(), ref) < 10 * TOL[dtype]
    assert abs(chamfer_distance(x, y).item() - ref.mean().item()) < 10 * TOL[dtype]
    assert abs(chamfer_distance(x, y, reduction="sum").item() - ref.sum().item()) < 10 * TOL[dtype]
    # Unsquared: the mean distances themselves (metres for clouds in metres).
    d1 = torch.cdist(x.double(), y.double())
    ref1 = d1.min(dim=2).values.mean(dim=1) + d1.min(dim=1).values.mean(dim=1)
    assert _max_err(chamfer_distance(x, y, reduction="none", squared=False).double(), ref1) < 10 * TOL[dtype]
    assert _max_err(chamfer_distance(p, p + shift, reduction="none", squared=False),
                    2 * shift.norm().expand(4)) < 10 * TOL[dtype]


def test_chamfer_gradient() -> None:
    # One point each: d/dx of 2|x - y|^2 is 4(x - y).
    x = torch.tensor([[[1.0, 2.0, 3.0]]], dtype=torch.float64, requires_grad=True)
    y = torch.tensor([[[0.5, 2.0, 2.0]]], dtype=torch.float64)
    chamfer_distance(x, y).backward()
    assert _max_err(x.grad, 4 * (x.detach() - y)) < 1e-12


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="the numba kNN backend needs numba")
def test_the_numba_knn_keeps_torchs_thread_count():
    # numba's OpenMP pool starts with NUMBA_NUM_THREADS threads and shares libgomp with torch: a fresh
    # process that asked torch for one thread must still have one after the first kNN
    code = ("import torch; torch.set_num_threads(1); from equiform.geometry import knn; "
            "x = torch.rand(2, 200, 3); knn(x, x, 8); print(torch.get_num_threads())")
    env = {**os.environ, "NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "1", out.stderr
