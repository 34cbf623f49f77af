"""The paper's encoder (as the authors' released code builds it): sizes, exact SE(3) equivariance, degenerate clouds, and the
fast implementation checked against the literal layer-by-layer formula."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import pytest
import torch
import torch.nn.functional as F
import yaml
from helpers import write_synthetic_store
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule
from equiform import EquiFormPolicy
from equiform.errors import UserInputError
from equiform.geometry.neighbors import knn
from equiform.geometry.rotations import random_rotation, yaw_rotation
from equiform.geometry.sampling import gather_points
from equiform.model.canonical import points_to_frame
from equiform.stages.aggregation import AggregationEncoder
from equiform.stages.encoders import PaperVNCanonicalEncoder, VNCanonicalEncoder
from equiform.stages.vn import (
    PaperVNPointNetwork,
    VNFrameRegressor,
    VNLinearAct,
    normalized_graph_features,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One thread: on the shared 2-core machine the second thread's barrier costs more than it gives."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def scene(b: int, to: int, n: int, generator: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    """``(B, To, N, 3)`` metres: points on the faces of four random boxes above a table."""
    sizes = torch.rand(b, 1, 4, 3, generator=generator, dtype=dtype) * torch.tensor([0.3, 0.2, 0.1], dtype=dtype) + 0.02
    centres = (torch.rand(b, 1, 4, 3, generator=generator, dtype=dtype) - 0.5) * torch.tensor([0.5, 0.5, 0.3], dtype=dtype)
    which = torch.arange(n) % 4
    local = torch.rand(b, to, n, 3, generator=generator, dtype=dtype) - 0.5
    axis = torch.randint(0, 3, (b, to, n, 1), generator=generator)
    side = torch.randint(0, 2, (b, to, n, 1), generator=generator).to(dtype) - 0.5
    local = local.scatter(-1, axis, side)
    drift = torch.tensor([0.01, 0.0, 0.0], dtype=dtype) * torch.arange(to, dtype=dtype)[:, None, None]
    return local * sizes[:, :, which] + centres[:, :, which] + torch.tensor([0.0, 0.0, 0.9], dtype=dtype) + drift


# ---------------------------------------------------------------------------- sizes
def test_parameter_counts_match_the_authors_encoder():
    enc = PaperVNCanonicalEncoder()
    enc.build(9)  # the authors' state: position 3, quaternion 4, gripper 2
    counts = {"vn": n_params(enc.vn), "regressor": n_params(enc.regressor),
              "aggregation": n_params(enc.point_encoder), "state": n_params(enc.state_mlp)}
    authors = {"vn": 57_744, "regressor": 426_720, "aggregation": 645_824, "state": 4_800}
    for name, expected in authors.items():
        assert abs(counts[name] - expected) <= 0.05 * expected, (name, counts[name], expected)
    assert counts == authors  # in fact exact, layer by layer
    assert enc.feature_dim == 128  # 64 point + 64 state per observation step
    # our state layout (position 3, rot6d 6, gripper 2) is 11 wide: still within 5 % of the authors'
    ours = PaperVNCanonicalEncoder()
    ours.build(11)
    assert abs(n_params(ours.state_mlp) - 4_800) <= 0.05 * 4_800
    # the small encoder is a different, much smaller invariant encoder
    small = VNCanonicalEncoder()
    assert n_params(small.point_encoder) < 0.1 * authors["aggregation"]


# ---------------------------------------------------------------------------- equivariance
@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-4), (torch.float64, 1e-9)])
@pytest.mark.parametrize("group", ["SO3", "SO2"])
def test_frame_is_equivariant_and_features_invariant(group, dtype, tol):
    torch.manual_seed(0)
    enc = PaperVNCanonicalEncoder(group=group)
    enc.build(11)
    enc = enc.to(dtype).eval()  # eval: the float64 frame pass (precise_frame="inference")
    gen = torch.Generator().manual_seed(1)
    x = scene(2, 2, 256, gen, dtype)
    state = torch.randn(2, 2, 11, generator=gen, dtype=dtype)
    scale = 2.0  # stands in for the normalizer's isotropic scale
    with torch.no_grad():
        f = enc.frame(x, 0)
        cx = points_to_frame(f.rotation, f.translation, x)
        feat_x = enc.features(cx * scale, state)
        assert feat_x.abs().amax() > 0.1  # not a trivially constant output
        worst_points = worst_feat = 0.0
        for _ in range(3):
            if group == "SO3":
                R = random_rotation((), generator=gen, dtype=dtype)
            else:
                R = yaw_rotation((torch.rand((), generator=gen, dtype=dtype) * 2 - 1) * math.pi)
            t = (torch.rand(3, generator=gen, dtype=dtype) - 0.5) * 0.8
            y = x @ R.T + t
            g = enc.frame(y, 0)
            assert (g.rotation - R @ f.rotation).abs().max() < 10 * tol
            assert (g.translation - (f.translation @ R.T + t)).abs().max() < tol
            assert (g.features - R @ f.features).abs().max() < 10 * tol  # Ψ(R X) = R Ψ(X)
            cy = points_to_frame(g.rotation, g.translation, y)
            worst_points = max(worst_points, float((cy - cx).abs().max()))
            worst_feat = max(worst_feat, float((enc.features(cy * scale, state) - feat_x).abs().max()))
    assert worst_points < tol, worst_points  # metres
    # the features are O(1) (LayerNorm outputs, here up to ~3): in float32 the input's own rounding,
    # amplified by the random-init frame (x̂ = x/|x| of points near the centroid, Gram–Schmidt),
    # reaches them at ~1e-4 absolute, so the float32 bound is relative to their scale
    assert worst_feat < tol * max(1.0, float(feat_x.abs().amax())), worst_feat


def test_degenerate_clouds_give_proper_rotations_and_finite_features():
    torch.manual_seed(0)
    enc = PaperVNCanonicalEncoder()
    enc.build(11)
    plane = torch.cat([torch.rand(40, 2), torch.zeros(40, 1)], dim=-1)
    clouds = {
        "single point": torch.zeros(1, 3),
        "repeated points": torch.ones(30, 3) * 0.3,
        "fewer than k": torch.rand(4, 3),
        "line": torch.linspace(-0.1, 0.1, 40)[:, None] * torch.tensor([1.0, 2.0, 3.0]),
        "vertical line": torch.linspace(0, 1, 20)[:, None] * torch.tensor([0.0, 0.0, 1.0]),
        "plane": plane,
        "tilted plane": plane @ random_rotation((), generator=torch.Generator().manual_seed(0)).T,
    }
    for name, pts in clouds.items():
        cloud = pts[None, None].expand(1, 2, -1, -1)
        f = enc.frame(cloud, 0)
        R = f.rotation[0]
        assert torch.isfinite(R).all(), name
        assert abs(float(torch.linalg.det(R)) - 1) < 1e-5, name
        assert (R.T @ R - torch.eye(3)).abs().max() < 1e-5, name
        feats = enc.features(points_to_frame(f.rotation, f.translation, cloud), torch.zeros(1, 2, 11))
        assert torch.isfinite(feats).all(), name
        feats.sum().backward()  # gradients stay finite too
        assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None), name
        enc.zero_grad()


# ---------------------------------------------------------------------------- normalized graph features
def test_graph_features_are_normalized_per_sample():
    gen = torch.Generator().manual_seed(0)
    x = scene(3, 1, 128, gen, torch.float64)[:, 0]
    x = x - x.mean(dim=1, keepdim=True)
    _, idx = knn(x, x, 10)
    feats = normalized_graph_features(x, idx)  # (B, N, k, 3, 3)
    n_tilde = feats[..., 1] + feats[..., 2]  # (ñ - x) + x
    # one unbiased std per sample, equal to 1 up to the 1e-5 guard
    std = n_tilde.reshape(3, -1).std(dim=1)
    assert (std - 1).abs().max() < 1e-3, std
    # so the neighbour channel is scale-free: a 20x larger cloud has the same ñ (the raw-x channel scales)
    # (up to the 1e-5 guard on sigma ≈ 0.01 m: relative 1e-3 on |ñ| ≲ 3)
    big = normalized_graph_features(20 * x, idx)
    assert (big[..., 1] + big[..., 2] - n_tilde).abs().max() < 3e-3
    assert (big[..., 0] - feats[..., 0]).abs().max() < 3e-3  # x̂ × ñ is scale-free too
    # and it is exactly (n_ij - mean_i) / (sigma + 1e-5): neighbour offsets from their mean, over one
    # unbiased std of all of the sample's offsets
    offsets = gather_points(x, idx)
    offsets = offsets - offsets.mean(dim=2, keepdim=True)
    sigma = offsets.reshape(3, -1).std(dim=1).view(3, 1, 1, 1)
    assert (n_tilde - offsets / (sigma + 1e-5)).abs().max() < 1e-12
    assert torch.allclose(big[..., 2], 20 * feats[..., 2])


# ---------------------------------------------------------------------------- the literal formulas
def literal_vnla(layer: VNLinearAct, x: torch.Tensor) -> torch.Tensor:
    """``(..., C, 3)`` channels-first, as the VN code writes it: p = W x, d = U p, VN-LeakyReLU."""
    p = torch.einsum("io,...id->...od", layer.linear.weight, x)
    d = torch.einsum("io,...id->...od", layer.direction.weight, p)
    dot = (p * d).sum(-1, keepdim=True)
    mask = (dot >= 0).to(x.dtype)
    relu = mask * p + (1 - mask) * (p - dot / ((d * d).sum(-1, keepdim=True) + 1e-8) * d)
    s = layer.negative_slope
    return s * p + (1 - s) * relu


def literal_vn_network(net: PaperVNPointNetwork, x: torch.Tensor) -> torch.Tensor:
    """The authors' "VN network", line by line; ``x (B, N, 3)`` centred → ``(B, 3, C)``."""
    _, idx = knn(x, x, net.k)
    nbr = gather_points(x, idx)  # (B, N, k, 3)
    rel = nbr - nbr.mean(dim=2, keepdim=True)
    sigma = rel.reshape(x.shape[0], -1).std(dim=1).view(-1, 1, 1, 1)  # torch's unbiased std
    n_t = rel / (sigma + 1e-5)
    xi = x.unsqueeze(2).expand_as(n_t)
    x_hat = xi / xi.norm(dim=-1, keepdim=True)
    feat = torch.stack([torch.cross(x_hat, n_t, dim=-1), n_t - xi, xi], dim=-2)  # (B, N, k, 3ch, 3)
    y = literal_vnla(net.graph, feat).mean(dim=2)  # (B, N, C, 3)
    outs = []
    for first, second in net.blocks:
        y = literal_vnla(first, y)
        g = y.mean(dim=1, keepdim=True).expand_as(y)
        y = literal_vnla(second, torch.cat([y, g], dim=-2))
        outs.append(y)
    z = torch.einsum("io,...id->...od", net.fuse.weight, torch.cat(outs, dim=-2))  # (B, N, C, 3)
    return z.mean(dim=1).transpose(1, 2)


def literal_aggregation(agg: AggregationEncoder, x: torch.Tensor) -> torch.Tensor:
    """The authors' "AggEncoder", line by line; ``x (B, N, 3)`` → ``(B, D)``."""
    b = x.shape[0]
    f = agg.embed(x)
    _, idx = knn(x, x, agg.k)
    f_j = gather_points(f, idx)  # (B, N, k, D)
    f_i = f.unsqueeze(2).expand_as(f_j)
    rel = f_j - f_i
    std = rel.reshape(b, -1).std(dim=1).view(b, 1, 1, 1)
    a = agg.alpha * rel / (std + 1e-5) + agg.beta
    h = agg.transfer_norm(agg.transfer(torch.cat([a, f_i], dim=-1)))
    mlp = agg.pair_mlp
    h = F.relu(h + mlp.norm2(mlp.fc2(F.relu(mlp.norm1(mlp.fc1(h)))))).amax(dim=2)
    h = agg.point_norm(agg.point_linear(h))
    mlp = agg.point_mlp
    h = F.relu(h + mlp.norm2(mlp.fc2(F.relu(mlp.norm1(mlp.fc1(h)))))).amax(dim=1)
    return agg.out_norm(agg.out_linear(h))


def test_fast_implementation_equals_the_literal_formulas():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2)
    x = scene(2, 1, 96, gen, torch.float64)[:, 0]
    centred = x - x.mean(dim=1, keepdim=True)

    net = PaperVNPointNetwork().double()
    ours, ref = net(centred), literal_vn_network(net, centred)
    assert ref.abs().max() > 1e-3
    assert (ours - ref).abs().max() < 1e-10 * ref.abs().max()

    reg = VNFrameRegressor(direction_from_output=True).double()
    z = ref.transpose(1, 2)  # (B, C, 3)
    ref_vec = z
    for layer in reg.layers:
        ref_vec = literal_vnla(layer, ref_vec)
    ref_vec = torch.einsum("io,...id->...od", reg.out.weight, ref_vec).transpose(1, 2)
    assert (reg(ref) - ref_vec).abs().max() < 1e-10 * ref_vec.abs().max()

    agg = AggregationEncoder().double()
    with torch.no_grad():  # move the affine off its identity init so it is really exercised
        agg.alpha.uniform_(0.5, 1.5)
        agg.beta.normal_(0.0, 0.3)
    canon = centred.requires_grad_(True)
    out, ref_out = agg(canon), literal_aggregation(agg, canon)
    assert (out - ref_out).abs().max() < 1e-10
    grads = torch.autograd.grad(out.square().sum(), [agg.alpha, agg.beta, agg.transfer.weight, canon])
    ref_grads = torch.autograd.grad(ref_out.square().sum(), [agg.alpha, agg.beta, agg.transfer.weight, canon])
    for got, want in zip(grads, ref_grads):
        assert (got - want).abs().max() < 1e-9 * max(1.0, float(want.abs().max()))


# ---------------------------------------------------------------------------- configs and the policy
def encoder_config(name: str) -> dict:
    return yaml.safe_load((REPO / "configs" / "encoder" / f"{name}.yaml").read_text())["model"]["encoder"]


def test_small_config_is_the_default_vn_encoder():
    cfg = encoder_config("vn_small")
    assert cfg == {"class_path": "equiform.stages.VNCanonicalEncoder"}
    policy = EquiFormPolicy.from_config(small_model_config(encoder=cfg))
    enc = policy.stages.encoder
    assert type(enc) is VNCanonicalEncoder
    assert n_params(enc.vn) == 55_584 and n_params(enc.point_encoder) == 51_264


def test_paper_encoder_trains_in_the_policy(tmp_path):
    """Built from configs/encoder/vn_paper.yaml with the contrastive stage, a few fit steps move the
    VN network (its gradient comes through the canonical cloud and Ψ) and the aggregation encoder."""
    torch.manual_seed(0)
    store = write_synthetic_store(tmp_path / "s.zarr", n_episodes=4, episode_length=24, n_points=64)
    cfg = small_model_config(num_points=48, encoder=encoder_config("vn_paper"),
                             contrastive={"class_path": "equiform.stages.EquivariantContrastive"})
    policy = EquiFormPolicy.from_config(cfg)
    enc = policy.stages.encoder
    assert type(enc) is PaperVNCanonicalEncoder and n_params(enc.point_encoder) == 645_824
    before = {name: p.detach().clone() for name, p in enc.named_parameters()}
    trainer = L.Trainer(accelerator="cpu", max_steps=3, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                        enable_checkpointing=False, default_root_dir=str(tmp_path))
    trainer.fit(policy, datamodule=EpisodeDataModule(str(store), batch_size=8, val_ratio=0.25, seed=0))
    assert trainer.global_step == 3
    moved = {name for name, p in enc.named_parameters() if not torch.equal(p.detach(), before[name])}
    for part in ("vn.graph", "vn.blocks.3.1", "vn.fuse", "regressor.out", "point_encoder.alpha",
                 "point_encoder.pair_mlp", "state_mlp"):
        assert any(name.startswith(part) for name in moved), part


def test_bad_encoder_settings_are_user_errors():
    with pytest.raises(UserInputError, match=r"group must be 'SO3' or 'SO2', got 'SE3'.*init_args.group"):
        PaperVNCanonicalEncoder(group="SE3")
    with pytest.raises(UserInputError, match=r"dim and k must be >= 1, got dim=64, k=0.*point_k"):
        PaperVNCanonicalEncoder(point_k=0)
