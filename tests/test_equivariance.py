"""Equivariance is a contract: checked numerically, in metres, for random rigid transforms."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from helpers import write_synthetic_store
from policy_helpers import box_samples, small_model_config

from datamodules import EpisodeDataModule
from equiform import EquiFormPolicy
from equiform.geometry.rotations import quat_xyzw_from_matrix, random_rotation
from equiform.model.canonical import points_to_frame
from equiform.stages import EquivariantContrastive, VNCanonicalEncoder
from equiform.stages.vn import VNFrameRegressor, VNLeakyReLU, VNLinear, VNPointNetwork
from equiform.testing import (
    assert_equivariant,
    policy_equivariance_error,
    random_motions,
)

N_TRANSFORMS = 20


def vn_config(group: str = "SO3", contrastive: bool = True) -> dict:
    small_vn = {"group": group, "channels": 24, "frame_hidden": [48, 24]}
    cfg = small_model_config(encoder={"class_path": "equiform.stages.VNCanonicalEncoder", "init_args": small_vn})
    if contrastive:
        cfg["contrastive"] = {"class_path": "equiform.stages.EquivariantContrastive"}
    return cfg


def scene_cloud(n_points: int, generator: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    """A tabletop-like scene ``(2, N, 3)``: points on the surfaces of a few boxes of random size
    and place, as a depth camera sees them (an isotropic blob would have near-zero equivariant
    features and undefined normals, which no real observation has)."""
    n_obj = 4
    sizes = torch.rand(n_obj, 3, generator=generator, dtype=dtype) * torch.tensor([0.3, 0.2, 0.1], dtype=dtype) + 0.02
    centres = (torch.rand(n_obj, 3, generator=generator, dtype=dtype) - 0.5) * torch.tensor([0.5, 0.5, 0.3], dtype=dtype)
    which = torch.arange(n_points) % n_obj
    local = torch.rand(2, n_points, 3, generator=generator, dtype=dtype) - 0.5
    face_axis = torch.randint(0, 3, (2, n_points), generator=generator)
    face_side = torch.randint(0, 2, (2, n_points), generator=generator).to(dtype) - 0.5
    local = local.scatter(-1, face_axis.unsqueeze(-1), face_side.unsqueeze(-1))  # snap one coordinate to a face
    drift = torch.tensor([0.01, 0.0, 0.0], dtype=dtype) * torch.arange(2, dtype=dtype)[:, None, None]
    return local * sizes[which] + centres[which] + torch.tensor([0.0, 0.0, 0.9], dtype=dtype) + drift


def random_obs(dtype: torch.dtype, generator: torch.Generator, n_points: int = 256) -> dict[str, torch.Tensor]:
    centre = torch.tensor([0.0, 0.0, 0.9], dtype=dtype)
    return {
        "point_cloud": scene_cloud(n_points, generator, dtype),
        "robot0_eef_pos": (torch.rand(2, 3, generator=generator, dtype=dtype) - 0.5) * 0.4 + centre,
        "robot0_eef_quat": quat_xyzw_from_matrix(random_rotation((2,), generator=generator, dtype=dtype)),
        "robot0_gripper_qpos": torch.rand(2, 2, generator=generator, dtype=dtype) * 0.04,
    }


def equivariance_error(policy, group: str, dtype: torch.dtype, seed: int = 0) -> tuple[float, float]:
    """Max over N_TRANSFORMS random rigid transforms of |policy(T obs) - T policy(obs)|: (metres, rot6d),
    measured by the public helper users run on their own stages."""
    policy = policy.to(dtype).eval()
    obs = random_obs(dtype, torch.Generator().manual_seed(seed))
    err = policy_equivariance_error(policy, obs, group, N_TRANSFORMS, seed)
    return err.position_m, err.rotation


def fit_normalizer_on_box(policy) -> None:
    """Fit on windows whose clouds, eef and action positions fill a 0.6 m box above the table."""
    policy.fit_normalizer(box_samples(policy))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("eq") / "s.zarr", n_episodes=4, episode_length=30, n_points=128)


def briefly_trained(cfg: dict, store) -> object:
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(cfg)
    trainer = L.Trainer(accelerator="cpu", max_steps=15, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, limit_val_batches=0)
    trainer.fit(policy, datamodule=EpisodeDataModule(str(store), batch_size=16, val_ratio=0.0))
    return policy


@pytest.mark.parametrize("group", ["SO3", "SO2"])
def test_untrained_policy_is_equivariant(group):
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(vn_config(group))
    fit_normalizer_on_box(policy)
    pos32, rot32 = equivariance_error(policy, group, torch.float32)
    assert pos32 < 1e-4 and rot32 < 1e-4, (pos32, rot32)
    pos64, rot64 = equivariance_error(policy, group, torch.float64)
    assert pos64 < 1e-9 and rot64 < 1e-9, (pos64, rot64)


@pytest.mark.parametrize("group", ["SO3", "SO2"])
def test_briefly_trained_policy_is_equivariant(group, store):
    policy = briefly_trained(vn_config(group), store)
    assert int(policy.ema_step) == 15
    pos32, rot32 = equivariance_error(policy, group, torch.float32)
    assert pos32 < 1e-4 and rot32 < 1e-4, (pos32, rot32)
    pos64, rot64 = equivariance_error(policy, group, torch.float64)
    assert pos64 < 1e-9 and rot64 < 1e-9, (pos64, rot64)


def test_so2_policy_is_not_so3_equivariant():
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(vn_config("SO2", contrastive=False))
    fit_normalizer_on_box(policy)
    pos, rot = equivariance_error(policy, "SO3", torch.float64)
    assert max(pos, rot) > 1e-3


def test_dp3_policy_is_not_equivariant(store):
    policy = briefly_trained(small_model_config(), store)
    pos, rot = equivariance_error(policy, "SO3", torch.float32)
    assert max(pos, rot) > 1e-2, (pos, rot)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_canonical_clouds_of_x_and_tx_agree(dtype, tol):
    torch.manual_seed(0)
    enc = VNCanonicalEncoder().to(dtype).eval()  # eval: the float64 frame pass of precise_frame="inference"
    gen = torch.Generator().manual_seed(5)
    x = torch.rand(4, 1, 200, 3, generator=gen, dtype=dtype) * 0.6
    worst = 0.0
    for R, t in random_motions(N_TRANSFORMS, "SO3", seed=5, dtype=dtype):
        f, g = enc.frame(x, 0), enc.frame(x @ R.T + t, 0)
        cx = points_to_frame(f.rotation, f.translation, x)
        cy = points_to_frame(g.rotation, g.translation, x @ R.T + t)
        worst = max(worst, float((cx - cy).abs().max()))
        assert torch.allclose(g.rotation, R @ f.rotation, atol=tol * 10)
    assert worst < tol, worst


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_assert_equivariant_checks_an_encoder_and_catches_a_broken_one(dtype):
    torch.manual_seed(0)
    enc = VNCanonicalEncoder(channels=16, frame_hidden=(32,)).to(dtype)
    enc.build(11)
    enc.to(dtype)
    cloud = scene_cloud(128, torch.Generator().manual_seed(2), dtype)
    state = torch.randn(2, 11, dtype=dtype)
    err = assert_equivariant(enc, cloud, state=state)
    assert err.position_m < (1e-9 if dtype == torch.float64 else 1e-4) and err.features < (1e-9 if dtype == torch.float64 else 1e-4)

    class YawOnlyFrame(torch.nn.Module):  # an SO(2) frame is not SO(3)-equivariant: the helper must say so
        def __init__(self) -> None:
            super().__init__()
            self.inner = VNCanonicalEncoder(group="SO2", channels=16, frame_hidden=(32,)).to(dtype)

        def frame(self, points, reference_step):
            return self.inner.frame(points, reference_step)

    with pytest.raises(AssertionError, match="not SO3-equivariant: .*rotation error"):
        assert_equivariant(YawOnlyFrame(), cloud)


def test_vn_layers_commute_with_rotations():
    torch.manual_seed(0)
    R = random_rotation((), dtype=torch.float64)
    x = torch.randn(2, 50, 3, 8, dtype=torch.float64)
    for layer in (VNLinear(8, 5), VNLeakyReLU(8, 5, 0.2), VNLeakyReLU(8, 5, 0.0)):
        layer = layer.double()
        err = (layer(R @ x) - R @ layer(x)).abs().max()
        assert err < 1e-12
    pts = torch.randn(2, 60, 3, dtype=torch.float64)
    net, reg = VNPointNetwork().double(), VNFrameRegressor().double()
    z, zr = net(pts), net(pts @ R.T)
    assert (zr - R @ z).abs().max() < 1e-12
    assert (reg(zr) - R @ reg(z)).abs().max() < 1e-12


@pytest.mark.parametrize("group", ["SO3", "SO2"])
def test_degenerate_clouds_give_proper_rotations(group):
    torch.manual_seed(0)
    enc = VNCanonicalEncoder(group=group)
    line = torch.linspace(-0.1, 0.1, 40)[:, None] * torch.tensor([1.0, 2.0, 3.0])
    plane = torch.cat([torch.rand(40, 2), torch.zeros(40, 1)], dim=-1)
    clouds = {
        "single point": torch.zeros(1, 3),
        "repeated points": torch.ones(30, 3) * 0.3,
        "fewer than k": torch.rand(4, 3),
        "line": line,
        "vertical line": torch.linspace(0, 1, 20)[:, None] * torch.tensor([0.0, 0.0, 1.0]),
        "plane": plane,
    }
    for name, pts in clouds.items():
        R = enc.frame(pts[None, None], 0).rotation[0]
        assert torch.isfinite(R).all(), name
        assert abs(float(torch.linalg.det(R)) - 1) < 1e-5, name
        assert (R.T @ R - torch.eye(3)).abs().max() < 1e-5, name


def test_contrastive_separates_matched_from_shuffled_pairs():
    torch.manual_seed(0)
    enc = VNCanonicalEncoder(channels=16, frame_hidden=(32,))
    stage = EquivariantContrastive(weight=1.0)
    opt = torch.optim.Adam(enc.vn.parameters(), lr=3e-3)
    # 32 distinct shapes: anisotropic Gaussian blobs, centred
    gen = torch.Generator().manual_seed(0)
    scales = torch.rand(32, 1, 3, generator=gen) * 0.2 + 0.02
    clouds = torch.randn(32, 128, 3, generator=gen) * scales
    clouds = clouds @ random_rotation((32,), generator=gen).transpose(-1, -2)
    clouds = clouds - clouds.mean(1, keepdim=True)

    def losses() -> tuple[float, float]:
        with torch.no_grad():
            aug, R = stage.augment(clouds, "SO3", torch.Generator().manual_seed(1))
            za, zr = enc.equivariant_features(aug).flatten(1), (R @ enc.equivariant_features(clouds)).flatten(1)
            cos = torch.nn.functional.cosine_similarity
            matched = float(cos(za, zr).mean())
            shuffled = float(cos(za, zr.roll(1, 0)).mean())
        return matched, shuffled

    for _ in range(30):
        loss = stage.loss(enc, clouds, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
    matched, shuffled = losses()
    assert matched > shuffled + 0.05, (matched, shuffled)
    from equiform.stages.contrastive import info_nce

    with torch.no_grad():
        aug, R = stage.augment(clouds, "SO3", torch.Generator().manual_seed(2))
        za, zr = enc.equivariant_features(aug).flatten(1), (R @ enc.equivariant_features(clouds)).flatten(1)
        assert info_nce(za, zr, 0.1) < info_nce(za, zr.roll(1, 0), 0.1)


def test_augmentation_really_removes_and_inserts_points():
    stage = EquivariantContrastive(crop=0.1, dropout=0.1, insert=0.1)
    x = torch.randn(3, 200, 3)
    aug, R = stage.augment(x, "SO2", torch.Generator().manual_seed(0))
    assert aug.shape == (3, 200 - 20 - 20 + 20, 3)
    assert torch.allclose(R[:, 2, 2], torch.ones(3)) and torch.allclose(torch.linalg.det(R), torch.ones(3))
    # the crop region is contiguous: the removed originals cluster around one point
    stage_crop = EquivariantContrastive(crop=0.2, dropout=0.0, insert=0.0, jitter_std=0.0)
    aug, R = stage_crop.augment(x, "SO3", torch.Generator().manual_seed(0))
    back = aug @ R  # undo the rotation: kept points are originals
    kept = torch.cdist(x, back, compute_mode="donot_use_mm_for_euclid_dist").amin(-1) < 1e-5  # surviving originals
    assert int(kept.sum(1)[0]) == 160
    removed = x[0][~kept[0]]
    spread_removed = torch.cdist(removed, removed).max()
    spread_all = torch.cdist(x[0], x[0]).max()
    assert spread_removed < 0.8 * spread_all


def test_contrastive_is_skipped_outside_training(store):
    policy = EquiFormPolicy.from_config(vn_config("SO3"))
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.0)
    dm.setup("fit")
    policy.fit_normalizer(dm.normalizer_samples(16))
    batch = next(iter(dm.train_dataloader()))
    policy.train()
    assert "contrastive_loss" in policy._losses(policy.stages, batch)
    policy.eval()
    assert "contrastive_loss" not in policy._losses(policy.stages, batch)


def test_contrastive_needs_an_equivariant_encoder():
    cfg = small_model_config(contrastive={"class_path": "equiform.stages.EquivariantContrastive"})
    with pytest.raises(ValueError, match="needs an equivariant encoder.*MLPPointEncoder"):
        EquiFormPolicy.from_config(cfg)


def test_full_pipeline_with_geometric_denoiser_is_equivariant():
    torch.manual_seed(0)
    cfg = vn_config("SO3")
    cfg["denoiser"] = {"class_path": "equiform.stages.GeometricDenoiser", "init_args": {"num_points": 64}}
    policy = EquiFormPolicy.from_config(cfg)
    fit_normalizer_on_box(policy)
    pos32, rot32 = equivariance_error(policy, "SO3", torch.float32)
    assert pos32 < 1e-4 and rot32 < 1e-4, (pos32, rot32)
    pos64, rot64 = equivariance_error(policy, "SO3", torch.float64)
    assert pos64 < 1e-9 and rot64 < 1e-9, (pos64, rot64)


@pytest.mark.slow
def test_compiled_vn_gives_the_same_frame():
    torch.manual_seed(0)
    eager = VNCanonicalEncoder(channels=8, frame_hidden=(16,))
    compiled = VNCanonicalEncoder(channels=8, frame_hidden=(16,), compile_vn=True)
    compiled.load_state_dict(eager.state_dict())
    x = torch.rand(2, 1, 64, 3)
    assert (eager.frame(x, 0).rotation - compiled.frame(x, 0).rotation).abs().max() < 1e-5
