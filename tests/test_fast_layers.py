"""The fast layers (VN network, aggregation encoder, LayerNorm+ReLU, the U-Net's inference kernels, the
denoiser's step kernel) equal their references.

Each rewritten layer is compared with the computation it replaces (main at 18110a8) on the same
inputs: in float32, outputs and gradients within 1e-5 in ``max|Δ| / max|reference|`` per tensor,
the reference evaluated in float64 (the function itself: the reference's own float32 evaluation
is off from it by up to 1.3e-5 in a weight gradient here, a sum of ~10⁴ terms); in float64, to
float64 rounding. Whole networks are compared in float64 only: in float32 a rounding-level
difference in one layer moves a few ``<q, d>`` across 0 in the next, where the VN
nonlinearity's derivative jumps, so whole-network float32 gradients differ by ~1e-4 between any
two summation orders.
"""

from __future__ import annotations

import pytest
import torch

from equiform.geometry.neighbors import knn
from equiform.stages import numba_kernels, vn
from equiform.stages.encoders import LocalAggregationEncoder, VNCanonicalEncoder
from equiform.stages.vn import VNPointNetwork, graph_features

needs_numba = pytest.mark.skipif(not numba_kernels.numba_installed(), reason="numba not installed")


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """``max|a - b| / max|b|``, in float64."""
    return float((a.double() - b.double()).abs().max() / b.double().abs().max())


@pytest.fixture(params=["numba", "torch"])
def backend(request, monkeypatch):
    """Run a test with the numba kernels and with the pure-torch path (no numba installed)."""
    if request.param == "numba":
        if not numba_kernels.numba_installed():
            pytest.skip("numba not installed")
    else:
        monkeypatch.setattr(numba_kernels, "numba_installed", lambda: False)
    return request.param


def graph_inputs(dtype: torch.dtype, b: int = 4, n: int = 96, k: int = 10, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, 3, generator=g, dtype=torch.float64).mul_(0.1).to(dtype)
    _, idx = knn(x, x, k)
    return graph_features(x, idx)  # (B, N, k, 3, 3)


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
@pytest.mark.parametrize("slope", [0.0, 0.2])
def test_graph_layer_mean_over_edges_equals_the_reference(backend, dtype, tol, slope):
    torch.manual_seed(1)
    layer = vn.VNLeakyReLU(3, 48, slope)
    feats = graph_inputs(torch.float64)
    b, n, k = feats.shape[:3]
    up = torch.randn(b, n, 3, 48, dtype=torch.float64)

    def run(fast: bool, dt: torch.dtype):
        layer.to(dt).zero_grad(set_to_none=True)
        w = vn._stacked_weight(layer, dt)
        if fast:
            out = vn._EdgeMeanVNLeakyReLU.apply(feats.to(dt).reshape(b * n, k, 3, 3), w, slope, 37).reshape(b, n, 3, 48)
        else:
            q, d = (feats.to(dt) @ w).split(48, dim=-1)
            out = vn.vn_leaky_relu_reference(q, d, slope).mean(dim=2)
        (out * up.to(dt)).sum().backward()
        return out.detach(), layer.feature.weight.grad, layer.direction.weight.grad

    ref = run(False, torch.float64)
    fast = run(True, dtype)
    for a, r in zip(fast, ref):
        assert rel(a, r) < tol
    with torch.no_grad():  # the inference branch, one chunk
        w = vn._stacked_weight(layer, dtype)
        out = vn._EdgeMeanVNLeakyReLU.apply(feats.to(dtype).reshape(b * n, k, 3, 3), w, slope, 1 << 30)
    assert rel(out.reshape(b, n, 3, 48), ref[0]) < tol


def test_graph_layer_gradient_to_its_input_in_the_torch_path():
    # points that carry a gradient take the pure-torch path, which also returns d/dF
    torch.manual_seed(2)
    w = torch.randn(3, 16, dtype=torch.float64, requires_grad=True)
    feats = graph_inputs(torch.float64, b=2, n=12, k=4).reshape(24, 4, 3, 3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f, w: vn._EdgeMeanVNLeakyReLU.apply(f, w, 0.2, 5), (feats, w))


@pytest.mark.parametrize("slope", [0.0, 0.2])
def test_vn_nonlinearity_equals_the_reference_in_float32(backend, slope):
    g = torch.Generator().manual_seed(3)
    qd64 = torch.randn(6, 40, 3, 64, generator=g, dtype=torch.float64, requires_grad=True)
    up = torch.randn(6, 40, 3, 32, generator=g, dtype=torch.float64)
    ref = vn.vn_leaky_relu_reference(*qd64.split(32, dim=-1), slope)
    (grad_ref,) = torch.autograd.grad(ref, qd64, up)
    qd = qd64.detach().float().requires_grad_(True)
    fast = vn.vn_leaky_relu_stacked(qd, slope)
    (grad_fast,) = torch.autograd.grad(fast, qd, up.float())
    assert rel(fast, ref) < 1e-5 and rel(grad_fast, grad_ref) < 1e-5
    q, d = (t.detach().clone().requires_grad_(True) for t in qd.split(32, dim=-1))
    two = vn.vn_leaky_relu(q, d, slope)
    assert rel(two, ref) < 1e-5
    for a, b in zip(torch.autograd.grad(two, (q, d), up.float()), grad_ref.split(32, dim=-1)):
        assert rel(a, b) < 1e-5
    with torch.no_grad():
        assert rel(vn.vn_leaky_relu_stacked(qd, slope), ref) < 1e-5
    # some features really point against their direction, so both branches are exercised
    assert 0.2 < float(((q * d).sum(-2) < 0).double().mean()) < 0.8


@needs_numba
def test_numba_nonlinearity_gradcheck():
    g = torch.Generator().manual_seed(4)
    qd = torch.randn(2, 5, 3, 14, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: vn.vn_leaky_relu_stacked(t, 0.2), (qd,))


def test_block_with_cloud_mean_equals_the_concatenated_block(backend):
    torch.manual_seed(5)
    block = vn.VNLeakyReLU(96, 48)
    h0 = torch.randn(4, 64, 3, 48, dtype=torch.float64)
    up = torch.randn(4, 64, 3, 48, dtype=torch.float64)
    results = []
    for fast, dt in ((False, torch.float64), (True, torch.float32)):
        block.to(dt).zero_grad(set_to_none=True)
        h = h0.to(dt).detach().clone().requires_grad_(True)
        out = vn.block_with_cloud_mean(block, h) if fast else block(torch.cat([h, h.mean(1, keepdim=True).expand_as(h)], -1))
        (out * up.to(dt)).sum().backward()
        results.append((out.detach(), h.grad, block.feature.weight.grad, block.direction.weight.grad))
    for r, a in zip(*results):
        assert rel(a, r) < 1e-5


def test_vn_network_equals_the_reference_in_float64(backend):
    torch.manual_seed(6)
    net = VNPointNetwork(48, 10, 4).double()
    x = torch.randn(8, 256, 3, dtype=torch.float64) * 0.1
    up = torch.randn(8, 3, 48, dtype=torch.float64)
    results = []
    for forward in (net.forward, net.forward_reference):
        net.zero_grad(set_to_none=True)
        out = forward(x)
        (out * up).sum().backward()
        results.append((out.detach(), *[p.grad for p in net.parameters()]))
    for a, r in zip(*results):
        assert rel(a, r) < 1e-10
    # float32 outputs (the frame): within 1e-5 too
    net = net.float()
    assert rel(net(x.float()).detach(), net.forward_reference(x.float()).detach()) < 1e-5


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_aggregation_encoder_equals_the_reference(dtype, tol):
    torch.manual_seed(7)
    enc = LocalAggregationEncoder()
    x0 = torch.randn(6, 256, 3, dtype=torch.float64) * 0.3
    up = torch.randn(6, 64, dtype=torch.float64)
    results = []
    for forward, dt in ((enc.forward_reference, torch.float64), (enc.forward, dtype)):
        enc.to(dt).zero_grad(set_to_none=True)
        x = x0.to(dt).detach().clone().requires_grad_(True)
        out = forward(x)
        (out * up.to(dt)).sum().backward()
        results.append((out.detach(), x.grad, *[p.grad for p in enc.parameters()]))
    for r, a in zip(*results):
        assert rel(a, r) < tol


@needs_numba
def test_numba_kernels_keep_the_torch_thread_count():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        net = VNPointNetwork(8, 4, 1)
        net(torch.randn(2, 32, 3)).sum().backward()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_frame_is_equivariant_with_the_fast_network(backend):
    from equiform.geometry.rotations import random_rotation

    torch.manual_seed(8)
    enc = VNCanonicalEncoder(channels=16, frame_hidden=(32,)).eval()
    pts = torch.rand(3, 2, 128, 3, dtype=torch.float64)
    r = random_rotation((3,), dtype=torch.float64)
    t = torch.randn(3, 1, 1, 3, dtype=torch.float64)
    moved = torch.einsum("bij,btnj->btni", r, pts) + t
    f0, f1 = enc.frame(pts, 0), enc.frame(moved, 0)
    assert float((r @ f0.rotation - f1.rotation).abs().max()) < 1e-9


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_layer_norm_relu_equals_layer_norm_then_relu(backend, dtype, tol):
    from equiform.stages.layer_norm_relu import layer_norm_relu

    torch.manual_seed(9)
    norm = torch.nn.LayerNorm(64)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
    x0 = torch.randn(40, 7, 64, dtype=torch.float64) * 3 + 1
    up = torch.randn(40, 7, 64, dtype=torch.float64)
    results = []
    for fused, dt in ((False, torch.float64), (True, dtype)):
        norm.to(dt).zero_grad(set_to_none=True)
        x = x0.to(dt).detach().clone().requires_grad_(True)
        out = layer_norm_relu(x, norm) if fused else torch.relu(norm(x))
        (out * up.to(dt)).sum().backward()
        results.append((out.detach(), x.grad, norm.weight.grad, norm.bias.grad))
    for r, a in zip(*results):
        assert rel(a, r) < tol
    with torch.no_grad():
        assert rel(layer_norm_relu(x0.to(dtype), norm), results[0][0]) < tol
    assert 0.2 < float((results[0][0] > 0).double().mean()) < 0.8  # both sides of the ReLU exercised


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_layer_norm_relu_max_equals_layer_norm_relu_then_max(backend, dtype, tol):
    from equiform.stages.layer_norm_relu import layer_norm_relu_max

    torch.manual_seed(13)
    norm = torch.nn.LayerNorm(32)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
        norm.bias[:4] = -5.0  # channels whose every row is below zero: a maximum of 0, no gradient
    x0 = torch.randn(3, 20, 16, 32, dtype=torch.float64) * 2 + 0.5  # (B, groups, k, C)
    up = torch.randn(3, 20, 32, dtype=torch.float64)
    results = []
    for fused, dt in ((False, torch.float64), (True, dtype)):
        norm.to(dt).zero_grad(set_to_none=True)
        x = x0.to(dt).detach().clone().requires_grad_(True)
        out = layer_norm_relu_max(x, norm) if fused else torch.relu(norm(x)).max(dim=-2).values
        (out * up.to(dt)).sum().backward()
        results.append((out.detach(), x.grad, norm.weight.grad, norm.bias.grad))
    for r, a in zip(*results):
        assert rel(a, r) < tol
    # the all-negative channels: a maximum of 0 and no gradient to their affine parameters
    assert float(results[1][0][..., :4].abs().max()) == 0.0
    assert float(results[1][2][:4].abs().max()) == 0.0 and float(results[1][3][:4].abs().max()) == 0.0
    assert float((results[0][0][..., 4:] > 0).double().mean()) > 0.9  # the other channels mostly positive
    with torch.no_grad():
        assert rel(layer_norm_relu_max(x0.to(dtype), norm), results[0][0]) < tol


def _unet(seed: int, down_dims=(48, 96, 192), kernel_size: int = 5, action_dim: int = 10, cond_dim: int = 256):
    from equiform.stages.unet import ConditionalUnet1D

    torch.manual_seed(seed)
    net = ConditionalUnet1D(action_dim, cond_dim, down_dims=down_dims, kernel_size=kernel_size).eval()
    with torch.no_grad():  # away from the initialisation (unit norms, zero biases), as a trained net is
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return net


@needs_numba
@pytest.mark.parametrize("down_dims, kernel_size, batch", [((48, 96, 192), 5, 1), ((48, 96, 192), 5, 4), ((32, 64), 3, 2),
                                                           ((16, 32, 64, 128), 5, 1)])
def test_unet_inference_kernels_equal_the_eager_network(down_dims, kernel_size, batch):
    net = _unet(11, down_dims, kernel_size)
    x, c = torch.randn(batch, 16, 10), torch.randn(batch, 256)
    for t in (torch.full((batch,), 7), torch.full((batch,), 0.4)):  # a diffusion step, a flow time
        with torch.no_grad():
            fast = net.prepare(c)
            assert fast.kernels is not None
            net.inference_kernels = False
            eager = net.prepare(c)
            net.inference_kernels = True
            assert eager.kernels is None
            got, ref = net(x, t, fast), net(x, t, eager)
            ref64 = net.double()(x.double(), t, c.double())
            net.float()
        assert got.shape == ref.shape == (batch, 16, 10)
        assert rel(got, ref64) < 1e-5 and rel(ref, ref64) < 1e-5


@needs_numba
def test_unet_inference_kernels_follow_parameter_changes_and_stay_out_of_training():
    net = _unet(12)
    x, t, c = torch.randn(1, 16, 10), torch.tensor([3]), torch.randn(1, 256)
    with torch.no_grad():
        before = net(x, t, net.prepare(c))
        net.down[1][0].conv1.block[0].weight.mul_(1.5)  # an in-place update, as an optimizer step or EMA makes
        after = net(x, t, net.prepare(c))
        net.inference_kernels = False
        eager = net(x, t, net.prepare(c))
        net.inference_kernels = True
    assert rel(after, eager) < 1e-5 and rel(after, before) > 1e-3
    assert net.prepare(c).kernels is None  # with autograd on: the eager network, which has a backward
    with torch.no_grad():
        assert net.double().prepare(c.double()).kernels is None  # float64: eager


def test_prepared_condition_equals_the_plain_condition():
    from equiform.stages import unet

    torch.manual_seed(12)
    net = unet.ConditionalUnet1D(10, 256, down_dims=(48, 96, 192))
    x, c = torch.randn(3, 16, 10), torch.randn(3, 256)
    prepared = net.prepare(c)
    for t in (torch.tensor([0, 5, 99]), torch.tensor([0.25, 0.5, 0.75])):  # diffusion steps, flow times
        with torch.no_grad():
            assert rel(net(x, t, prepared), net(x, t, c)) < 1e-5


def _denoiser_clouds(dtype: torch.dtype) -> torch.Tensor:
    """Four 256-point clouds: noisy points on a box's faces, an exact planar grid (equal distances,
    zero third moments), points on a line (two zero eigenvalues) and one with coincident copies."""
    torch.manual_seed(13)
    box = torch.rand(256, 3, dtype=torch.float64) * torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)
    face = torch.randint(0, 3, (256,))
    box[torch.arange(256), face] = torch.randint(0, 2, (256,)).double() * torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)[face]
    box += 0.003 * torch.randn_like(box)
    g = torch.arange(16, dtype=torch.float64) * 0.01
    grid = torch.stack([g.repeat_interleave(16), g.repeat(16), torch.full((256,), 0.7, dtype=torch.float64)], dim=-1)
    line = torch.linspace(0, 1, 256, dtype=torch.float64)[:, None] * torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)
    copies = torch.rand(64, 3, dtype=torch.float64).repeat(4, 1)
    return torch.stack([box, grid, line, copies]).to(dtype)


@needs_numba
# float64: 1e-10, as the grid's exactly planar neighbourhoods have third moments of 0, so their
# normals' signs, and the unoriented mean of them, are decided by rounding (1.5e-12 apart here)
@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_denoiser_step_kernel_equals_the_eager_step(dtype, tol):
    from equiform.stages.denoisers import GeometricDenoiser

    clouds = _denoiser_clouds(dtype)
    for orient in (True, False):
        den = GeometricDenoiser(k=16, num_points=64, orient_normals=orient, normal_step=1.0, tangent_step=0.5)
        _, idx = knn(clouds, clouds, 16)
        for tangent in (False, True):
            got = den._step(clouds, idx, tangent, kernel=True)
            ref = den._step(clouds.double(), idx, tangent, kernel=False)  # the eager step, in float64
            assert got.dtype == dtype and torch.isfinite(got).all()
            # per cloud, relative to the cloud's own displacement (zero for the grid's normal step)
            for b in range(clouds.shape[0]):
                moved = (ref[b] - clouds[b].double()).abs().max()
                assert float((got[b].double() - ref[b]).abs().max()) <= tol * max(float(moved), 1.0)


@needs_numba
def test_denoiser_with_the_kernel_equals_the_eager_denoiser(monkeypatch):
    from equiform.stages import denoisers

    torch.manual_seed(14)
    clouds = torch.rand(3, 512, 3, dtype=torch.float64) * torch.tensor([0.5, 0.4, 0.05], dtype=torch.float64)
    den = denoisers.GeometricDenoiser(k=16, num_points=128)
    got = den(clouds)
    monkeypatch.setattr(denoisers, "kernel_applies", lambda x: False)
    assert float((got - den(clouds)).abs().max()) < 1e-12


_EVERY_KERNEL = """
import torch
from equiform.geometry.neighbors import knn
from equiform.stages.denoisers import GeometricDenoiser
from equiform.stages.encoders import LocalAggregationEncoder
from equiform.stages.unet import ConditionalUnet1D
from equiform.stages.vn import VNPointNetwork

torch.manual_seed(0)
knn(torch.rand(1, 64, 3), torch.rand(1, 80, 3), 8)
GeometricDenoiser(k=8, num_points=32)(torch.rand(1, 600, 3))
VNPointNetwork(8, 4, 1)(torch.randn(2, 32, 3)).sum().backward()
LocalAggregationEncoder()(torch.randn(2, 64, 3, requires_grad=True)).sum().backward()
net = ConditionalUnet1D(4, 8, down_dims=(8, 16)).eval()
with torch.no_grad():
    net(torch.randn(1, 8, 4), torch.tensor([3]), net.prepare(torch.randn(1, 8)))
"""


@needs_numba
def test_compiled_kernels_load_from_the_disk_cache_in_a_new_process():
    """A kernel that holds another compiled function in a closure gets a new cache key in every
    process, so numba compiles it again each time (seconds per worker, per fit, per served
    policy): a second fresh process must find every kernel the first one used in the cache."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_DEBUG_CACHE": "1"}
    runs = [subprocess.run([sys.executable, "-c", _EVERY_KERNEL], capture_output=True, text=True, env=env, check=True)
            for _ in range(2)]
    assert "[cache] index loaded" in runs[1].stdout + runs[1].stderr  # numba's cache is in use at all
    saved = [line for line in (runs[1].stdout + runs[1].stderr).splitlines() if "data saved" in line]
    assert not saved, f"compiled again in a second process: {saved}"


def test_the_vn_layers_inference_copy_of_their_weights_follows_every_change():
    """Without autograd a VN layer keeps its stacked weight in the input's dtype (the float64
    frame pass at inference); an in-place update, a load_state_dict, also with assign=True, and
    a dtype change must each be seen, and with autograd the weights themselves are used."""
    torch.manual_seed(0)
    layer, other = vn.VNLeakyReLU(4, 3, 0.2), vn.VNLeakyReLU(4, 3, 0.2)
    x = torch.randn(2, 5, 3, 4, dtype=torch.float64)

    def reference(m: vn.VNLeakyReLU) -> torch.Tensor:
        q, d = x @ m.feature.weight.double(), x @ m.direction.weight.double()
        return vn.vn_leaky_relu_reference(q, d, m.negative_slope)

    with torch.no_grad():
        assert torch.allclose(layer(x), reference(layer), atol=1e-12)
        layer.feature.weight.add_(0.5)  # an optimizer or EMA step
        assert torch.allclose(layer(x), reference(layer), atol=1e-12)
        layer.load_state_dict(other.state_dict())
        assert torch.allclose(layer(x), reference(other), atol=1e-12)
        third = vn.VNLeakyReLU(4, 3, 0.2)
        layer.load_state_dict(third.state_dict(), assign=True)
        assert torch.allclose(layer(x), reference(third), atol=1e-12)
    with torch.inference_mode():
        layer(x)  # a copy made under inference_mode ...
    out = layer(x.float().requires_grad_(True))  # ... is never used with autograd
    out.sum().backward()
    assert layer.feature.weight.grad is not None and layer.direction.weight.grad is not None
    layer.double()
    with torch.no_grad():
        assert torch.allclose(layer(x), reference(layer), atol=1e-12)
