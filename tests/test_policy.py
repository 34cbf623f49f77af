"""EquiFormPolicy with the DP3 stages: training, checkpoints, resume, inference contract."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from helpers import write_synthetic_store
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule, ZarrEpisodeStore
from equiform import EquiFormPolicy
from equiform.model.processor import split_action


class LossRecorder(Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []
        self.first_step: int | None = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.first_step is None:
            self.first_step = trainer.global_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


def _trainer(tmp: Path, max_steps: int, callbacks: list[Callback] | None = None, **kw) -> L.Trainer:
    return L.Trainer(
        accelerator="cpu",
        max_steps=max_steps,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        default_root_dir=str(tmp),
        callbacks=callbacks or [],
        **kw,
    )


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    return write_synthetic_store(tmp_path_factory.mktemp("store") / "synthetic.zarr", n_episodes=6, episode_length=40, n_points=128)


def _datamodule(path: Path, batch_size: int = 32) -> EpisodeDataModule:
    return EpisodeDataModule(str(path), batch_size=batch_size, val_ratio=0.2, seed=0)


def _obs_window(path: Path, step: int = 10) -> dict[str, np.ndarray]:
    store = ZarrEpisodeStore(path)
    keys = ["point_cloud", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    return {k: store.read(k, step - 1, step + 1) for k in keys}


@pytest.fixture(scope="module")
def trained(store_path, tmp_path_factory):
    """A DP3 policy fit for 150 steps; returns (policy, losses, checkpoint path)."""
    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("fit")
    policy = EquiFormPolicy.from_config(small_model_config())
    rec = LossRecorder()
    trainer = _trainer(tmp, max_steps=150, callbacks=[rec])
    trainer.fit(policy, datamodule=_datamodule(store_path))
    ckpt = tmp / "final.ckpt"
    trainer.save_checkpoint(ckpt)
    return policy, rec.losses, ckpt


def test_dp3_fit_halves_loss(trained):
    _, losses, _ = trained
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert last <= 0.5 * first, f"loss went from {first:.4f} to {last:.4f} (need a 50% drop)"


def test_normalizer_fitted_on_train_split_in_unit_range(trained, store_path):
    policy, _, _ = trained
    assert bool(policy.normalizer.fitted)
    dm = _datamodule(store_path)
    dm.setup("fit")
    windows = dm.normalizer_samples(512)["windows"]
    norm = policy.normalizer
    points = policy.stages.denoiser(windows["obs"]["point_cloud"])
    # dataset mode (DP3): every role about the fixed centre, each with its own isotropic scale
    for x, fn in ((points, norm.normalize_points), (windows["obs"]["eef_pos"], norm.normalize_eef),
                  (windows["action"][..., :3], norm.normalize_action_position)):
        assert 0.5 < float(fn(x.double()).norm(dim=-1).max()) <= 1.0 + 1e-6
    assert all(getattr(norm, f"{r}_scale").dim() == 0 for r in ("points", "eef", "action"))


def test_ema_weights_are_used_and_differ_from_raw(trained):
    policy, _, _ = trained
    assert policy.inference_stages is policy.ema_stages
    raw = torch.cat([p.flatten() for p in policy.stages.parameters()])
    ema = torch.cat([p.flatten() for p in policy.ema_stages.parameters()])
    assert (raw - ema).abs().max() > 1e-6
    assert int(policy.ema_step) == 150
    assert policy.ema_decay(1) == 0.0 and 0.0 < policy.ema_decay(150) < policy.ema_max_decay


def test_save_load_reproduces_predict_action_exactly(trained, store_path):
    policy, _, ckpt = trained
    obs = _obs_window(store_path)
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    loaded = EquiFormPolicy.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True)
    loaded.eval()
    b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(7))
    assert isinstance(a, np.ndarray) and a.shape == (8, 10)
    assert np.array_equal(a, b)
    c = loaded.predict_action(obs, generator=torch.Generator().manual_seed(8))
    assert np.abs(a - c).max() > 0  # the generator is really the noise source


def test_predict_action_batched_matches_single_and_tracks_data(trained, store_path):
    policy, _, _ = trained
    obs = _obs_window(store_path, step=10)
    single = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    batched = policy.predict_action({k: torch.from_numpy(v)[None] for k, v in obs.items()}, generator=torch.Generator().manual_seed(0))
    assert isinstance(batched, torch.Tensor) and batched.shape == (1, 8, 10)
    assert np.abs(batched[0].numpy() - single).max() < 1e-5
    # the two predicted 6D vectors are close to unit vectors after training (in either convention)
    _, six, _ = split_action(torch.from_numpy(single), policy.schema.action_layout)
    assert np.abs(np.linalg.norm(six.numpy(), axis=-1) - 1).max() < 0.3


def test_predict_action_rejects_bad_input(trained, store_path):
    policy, _, _ = trained
    obs = _obs_window(store_path)
    bad = dict(obs, point_cloud=obs["point_cloud"][0])
    with pytest.raises(ValueError, match=r"'point_cloud' must be \(To, N, C\) or \(B, To, N, C\)"):
        policy.predict_action(bad)
    nan = dict(obs, robot0_eef_pos=np.full_like(obs["robot0_eef_pos"], np.nan))
    with pytest.raises(ValueError, match="robot0_eef_pos.*NaN"):
        policy.predict_action(nan)
    with pytest.raises(KeyError, match="robot0_gripper_qpos"):
        policy.predict_action({k: v for k, v in obs.items() if k != "robot0_gripper_qpos"})
    short = {k: v[:1] for k, v in obs.items()}
    with pytest.raises(ValueError, match="needs 2"):
        policy.predict_action(short)


def test_resume_continues_step_optimizer_ema_and_normalizer(store_path, tmp_path):
    torch.manual_seed(0)
    ckpt_dir = tmp_path / "ckpt"
    policy = EquiFormPolicy.from_config(small_model_config())
    _trainer(tmp_path, 12, [ModelCheckpoint(dirpath=ckpt_dir, save_last=True)]).fit(policy, datamodule=_datamodule(store_path, 16))
    last = ckpt_dir / "last.ckpt"
    assert last.exists()
    state = torch.load(last, map_location="cpu", weights_only=True)
    assert state["global_step"] == 12

    resumed = EquiFormPolicy.from_config(small_model_config())
    rec = LossRecorder()
    trainer = _trainer(tmp_path, 20, [rec])
    trainer.fit(resumed, datamodule=_datamodule(store_path, 16), ckpt_path=str(last))
    assert rec.first_step == 12
    assert trainer.global_step == 20
    assert int(resumed.ema_step) == 20
    assert torch.equal(resumed.normalizer.pos_center, policy.normalizer.pos_center)
    opt_state = trainer.optimizers[0].state_dict()["state"]
    assert int(next(iter(opt_state.values()))["step"]) == 20
    assert trainer.lr_scheduler_configs[0].scheduler.last_epoch == 20


def test_the_cosine_runs_over_lr_schedule_steps_when_set_else_over_the_run(store_path, tmp_path):
    import math

    lrs = {}
    for steps in (None, 100):
        policy = EquiFormPolicy.from_config(small_model_config(lr_schedule_steps=steps))
        trainer = _trainer(tmp_path / str(steps), 20)
        trainer.fit(policy, datamodule=_datamodule(store_path, 16))
        lrs[steps] = trainer.optimizers[0].param_groups[0]["lr"]
    # warm-up 10 steps, then the cosine: at step 20 it is at its end over the 20-step run, at
    # (20 - 10) / (100 - 10) of the way over a 100-step schedule
    assert lrs[None] == pytest.approx(0.0, abs=1e-12)
    assert lrs[100] == pytest.approx(1e-3 * 0.5 * (1 + math.cos(math.pi * 10 / 90)), rel=1e-6)
    with pytest.raises(ValueError, match="lr_schedule_steps"):
        EquiFormPolicy.from_config(small_model_config(lr_schedule_steps=0))


def test_unknown_schema_preset_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown schema preset 'mimicgem'.*mimicgen"):
        EquiFormPolicy.from_config(small_model_config(schema="mimicgem"))


def test_horizon_must_fit_unet():
    with pytest.raises(ValueError, match="divisible"):
        EquiFormPolicy.from_config(small_model_config(window={"horizon": 10, "n_obs_steps": 2, "n_action_steps": 4}))


def test_too_small_cloud_names_the_stage():
    from equiform.stages import FarthestPointSampler

    with pytest.raises(ValueError, match=r"FarthestPointSampler: clouds have N=100 points, fewer than num_points=256"):
        FarthestPointSampler(256)(torch.rand(1, 2, 100, 3))
