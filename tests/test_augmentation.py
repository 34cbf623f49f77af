"""Training-time cloud augmentation and the denoisers' outlier step (robustness to what a camera gives)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import write_synthetic_store
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule
from datamodules.denoise_cache import DenoiseCache
from datamodules.store import ZarrEpisodeStore
from equiform import EquiFormPolicy
from equiform.geometry.neighbors import knn
from equiform.geometry.outliers import isolated_points, replace_isolated
from equiform.geometry.rotations import random_rotation
from equiform.model.policy import AUGMENTED_KEY, DENOISED_KEY
from equiform.model.schema import get_schema
from equiform.stages import CloudAugmentation, FarthestPointSampler, GeometricDenoiser

AUGMENTATION = {"class_path": "equiform.stages.CloudAugmentation",
                "init_args": {"crop": 0.1, "dropout": 0.1, "outliers": 0.05, "insert": 0.05, "jitter_std": 0.002,
                              "cache_variants": 3}}


def _surface(b: int, n: int, seed: int = 0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Points on a box's faces (a table-top-like sampling: every point has close neighbours)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 3, generator=g, dtype=dtype) * torch.tensor([0.4, 0.3, 0.2], dtype=dtype)
    face = torch.randint(3, (b, n), generator=g)
    side = torch.randint(2, (b, n), generator=g).to(dtype)
    x.scatter_(2, face.unsqueeze(-1), (side * torch.tensor([0.4, 0.3, 0.2], dtype=dtype)[face]).unsqueeze(-1))
    return x


def _moved(x: torch.Tensor, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = random_rotation((x.shape[0],), generator=g, dtype=x.dtype)
    t = torch.randn(x.shape[0], 1, 3, generator=g, dtype=x.dtype)
    return x @ R.transpose(-1, -2) + t, R, t


# --- the augmentation ------------------------------------------------------------------------
def test_augmentation_commutes_with_rigid_motions_when_the_draw_moves_along() -> None:
    aug = CloudAugmentation(crop=0.1, dropout=0.1, outliers=0.05, insert=0.05, jitter_std=0.003)
    x = _surface(4, 300)
    draw = aug.draw(4, 300, torch.Generator().manual_seed(3), torch.float64)
    moved, R, t = _moved(x)
    out, out_moved = aug.apply(x, draw), aug.apply(moved, draw.rotated(R))
    assert out.shape == x.shape
    torch.testing.assert_close(out_moved, out @ R.transpose(-1, -2) + t, atol=1e-12, rtol=0)


def test_augmentation_does_what_its_fractions_say() -> None:
    n = 400
    aug = CloudAugmentation(crop=0.1, dropout=0.1, outliers=0.05, insert=0.0, jitter_std=0.0, random_strength=False)
    x = _surface(3, n)
    draw = aug.draw(3, n, torch.Generator().manual_seed(0), torch.float64)
    out = aug.apply(x, draw)
    for b in range(3):
        centre = x[b, draw.crop_centre[b]]
        region = (x[b] - centre).norm(dim=-1).argsort()[:40]  # the 10 % nearest the crop centre
        copies = (x[b, region][:, None] == out[b][None]).all(-1)
        assert not copies.any()  # the cropped points are gone (no copy of them remains)
        original = (out[b][:, None] == x[b][None]).all(-1).any(-1)
        assert int((~original).sum()) == 20  # exactly the outliers are new points
        centroid_radius = (out[b][original] - out[b][original].mean(0)).norm(dim=-1).max()
        assert ((out[b][~original] - out[b][original].mean(0)).norm(dim=-1) <= centroid_radius * 1.5).all()
        assert int(original.sum()) == n - 20  # 80 removed slots refilled by copies of survivors


def test_augmentation_is_reproducible_and_off_outside_training() -> None:
    aug = CloudAugmentation()
    x = _surface(2, 256, dtype=torch.float32).view(1, 2, 256, 3)
    a = aug(x, torch.Generator().manual_seed(5))
    b = aug(x, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and not torch.equal(a, x)
    assert not torch.equal(aug(x, torch.Generator().manual_seed(6)), a)
    keys = np.array([[7, 0], [7, 1]])
    assert torch.equal(aug.apply(x[0], aug.seeded_draw(keys, 256)), aug.apply(x[0], aug.seeded_draw(keys, 256)))
    aug.eval()
    assert aug(x) is x


def test_per_history_shares_one_draw_across_the_steps() -> None:
    aug = CloudAugmentation(per_history=True, random_strength=False)
    frame = _surface(1, 256, dtype=torch.float32)
    out = aug(frame.expand(3, 2, 256, 3).clone(), torch.Generator().manual_seed(0))
    assert torch.equal(out[:, 0], out[:, 1]) and not torch.equal(out[0, 0], out[1, 0])


@pytest.mark.parametrize("bad", [{"crop": 1.0}, {"crop": 0.6, "dropout": 0.5}, {"outliers": -0.1},
                                 {"jitter_std": -1.0}, {"cache_variants": 0}])
def test_augmentation_refuses_bad_settings(bad: dict) -> None:
    with pytest.raises(ValueError, match="CloudAugmentation"):
        CloudAugmentation(**bad)


# --- the outlier step ----------------------------------------------------------------------------
def test_outlier_step_finds_inserted_points_and_commutes_with_rigid_motions() -> None:
    x = _surface(2, 500)
    far = torch.tensor([[0.9, 0.9, 0.9], [-0.6, 0.2, 0.5], [0.2, -0.7, 0.1]], dtype=x.dtype)
    x[:, -3:] = far
    mask = isolated_points(x, 4, 3.0)
    assert mask[:, -3:].all() and mask.sum() <= 2 * (3 + 5)  # the far points, and at most a few surface ones
    out, replaced = replace_isolated(x, 4, 3.0)
    assert torch.equal(replaced, mask)
    assert torch.equal(out[~mask], x[~mask])  # kept points unchanged, bit for bit
    assert (out[:, -3:, None] == x[:, None, :-3]).all(-1).any(-1).all()  # copies of kept points
    moved, R, t = _moved(x)
    out_moved, replaced_moved = replace_isolated(moved, 4, 3.0)
    assert torch.equal(replaced_moved, mask)
    torch.testing.assert_close(out_moved, out @ R.transpose(-1, -2) + t, atol=1e-12, rtol=0)


@pytest.mark.parametrize("make", [lambda: GeometricDenoiser(k=8, num_points=64, outlier_ratio=3.0),
                                  lambda: FarthestPointSampler(num_points=64, outlier_ratio=3.0)])
def test_denoisers_with_the_outlier_step_commute_with_rigid_motions(make) -> None:
    denoiser = make()
    x = _surface(2, 300)
    x[:, :4] = torch.tensor([[0.9, 0.9, 0.9], [-0.6, 0.2, 0.5], [0.2, -0.7, 0.1], [0.0, 0.0, 0.8]], dtype=x.dtype)
    moved, R, t = _moved(x)
    out = denoiser(x)
    torch.testing.assert_close(denoiser(moved), out @ R.transpose(-1, -2) + t, atol=1e-9, rtol=0)
    sq, _ = knn(out, x[:, 4:], 1)
    assert sq.max() < 0.05**2  # none of the far points survives the sampling
    plain = type(denoiser)(num_points=64) if isinstance(denoiser, FarthestPointSampler) else GeometricDenoiser(k=8, num_points=64)
    assert knn(plain(x), x[:, 4:], 1)[0].max() > 0.15**2  # without the step, sampling keeps them (or their remains)


def test_outlier_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="outlier_ratio must be >= 1"):
        GeometricDenoiser(outlier_ratio=0.5)
    with pytest.raises(ValueError, match="outlier_k must be >= 1"):
        FarthestPointSampler(outlier_ratio=2.0, outlier_k=0)


# --- the cache of augmented variants and the training step -----------------------------------------
@pytest.fixture
def store(tmp_path: Path) -> Path:
    return write_synthetic_store(tmp_path / "s.zarr", n_episodes=3, episode_length=20, n_points=200)


def _policy(**kw) -> EquiFormPolicy:
    return EquiFormPolicy.from_config(small_model_config(
        denoiser={"class_path": "equiform.stages.GeometricDenoiser", "init_args": {"num_points": 64, "k": 8, "outlier_ratio": 3.0}},
        augmentation=AUGMENTATION, **kw))


@pytest.mark.parametrize("per_history", [False, True])
def test_cached_variants_are_the_denoised_augmentations_of_each_frame(store: Path, tmp_path: Path, per_history: bool) -> None:
    policy = _policy()
    aug = policy.augmentation
    aug.per_history = per_history
    zstore = ZarrEpisodeStore(store, keys=["point_cloud"])
    cache = DenoiseCache(zstore, get_schema("mimicgen"), policy.stages.denoiser, tmp_path / "c", chunk_frames=16,
                         augmentation=aug)
    frames = cache.load()
    assert frames.shape == (60, 3, 64, 3)
    raw = torch.as_tensor(np.asarray(zstore.read("point_cloud", 0, 60))[..., :3], dtype=torch.float32)
    for f in (0, 19, 20, 59):
        owner = int(np.searchsorted(zstore.episode_ends, f, side="right")) if per_history else f
        for v in range(3):
            draw = aug.seeded_draw(np.array([[owner, v]]), raw.shape[1])
            expected = policy.stages.denoiser(aug.apply(raw[f : f + 1], draw))
            assert torch.equal(torch.from_numpy(frames[f, v]), expected[0])
    if per_history:  # one draw per episode: the same crop centre in every frame of it
        d0, d1 = aug.seeded_draw(np.array([[0, 1]]), 200), aug.seeded_draw(np.array([[1, 1]]), 200)
        assert not torch.equal(d0.drop_score, d1.drop_score)
    clean = DenoiseCache(zstore, get_schema("mimicgen"), policy.stages.denoiser, tmp_path / "c", chunk_frames=16)
    assert clean.path != cache.path  # the augmentation's settings are part of the key


def test_training_sees_variants_and_validation_the_clean_frames(store: Path) -> None:
    policy = _policy()
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.34, denoise_cache="auto")
    dm.setup("fit")
    dm.attach_denoiser(policy.stages.denoiser, augmentation=policy.augmentation)
    train = next(iter(dm.train_dataloader()))
    val = next(iter(dm.val_dataloader()))
    assert train["obs"][AUGMENTED_KEY].shape == (4, 2, 3, 64, 3) and DENOISED_KEY not in train["obs"]
    assert val["obs"][DENOISED_KEY].shape == (4, 2, 64, 3) and AUGMENTED_KEY not in val["obs"]
    policy.fit_normalizer(dm.normalizer_samples(16))  # reads clean frames (an augmented window would fail here)
    policy.train()
    seen = policy._training_obs(train["obs"])[DENOISED_KEY]
    variants = train["obs"][AUGMENTED_KEY]
    assert seen.shape == (4, 2, 64, 3) and AUGMENTED_KEY not in policy._training_obs(train["obs"])
    for b in range(4):
        for s in range(2):
            assert any(torch.equal(seen[b, s], variants[b, s, v]) for v in range(3))
    policy.augmentation.per_history = True
    torch.manual_seed(0)
    picked = policy._training_obs(train["obs"])[DENOISED_KEY]
    for b in range(4):
        index = [next(v for v in range(3) if torch.equal(picked[b, s], variants[b, s, v])) for s in range(2)]
        assert index[0] == index[1]


def test_augmentation_never_runs_in_validation_or_at_inference(store: Path, monkeypatch) -> None:
    policy = _policy()
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.34, denoise_cache=None)
    dm.setup("fit")
    policy.fit_normalizer(dm.normalizer_samples(16))
    calls = []
    monkeypatch.setattr(type(policy.augmentation), "apply", lambda self, *a: calls.append(1) or a[0])
    policy.train()
    batch = next(iter(dm.train_dataloader()))
    policy._training_obs(batch["obs"])  # inline (no cache): drawn on the raw clouds
    assert calls == [1]
    policy.eval()
    with torch.no_grad():
        policy._eval_losses(batch, 0, "val")  # validation path
        policy.predict_chunk(batch["obs"])
    assert calls == [1]
