"""Setup-time validation of the data: bad rows, units and cloud sizes
are found when training is set up, not at some training step (or never)."""

from __future__ import annotations

import warnings
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import zarr
from helpers import write_synthetic_store
from lightning.pytorch.callbacks import Callback
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule
from datamodules.validation import PositionUnitsWarning
from equiform import EquiFormPolicy
from equiform.errors import DatasetError, UserInputError
from equiform.model.normalizer import Normalizer

LENGTH = 20  # steps per episode of the small stores: episode e covers global rows 20e..20e+19


def small_store(path: Path, n_points: int = 16, n_episodes: int = 3) -> Path:
    return write_synthetic_store(path, n_episodes=n_episodes, episode_length=LENGTH, n_points=n_points)


def set_row(path: Path, key: str, row: int, value) -> None:
    """Overwrite one row of ``data/<key>`` in place with zarr (as a corrupted export would hold it)."""
    zarr.open_group(str(path), mode="r+")[f"data/{key}"][row] = value


def scale_positions(path: Path, factor: float, round_to_int: bool = False) -> None:
    """Multiply every position (cloud xyz, eef, action position) of a mimicgen store by ``factor``."""
    root = zarr.open_group(str(path), mode="r+")
    for key, cols in (("point_cloud", slice(0, 3)), ("robot0_eef_pos", slice(0, 3)), ("action", slice(0, 3))):
        arr = root[f"data/{key}"]
        data = np.asarray(arr[...])
        data[..., cols] *= factor
        if round_to_int:
            data[..., cols] = np.round(data[..., cols])
        arr[...] = data


# ------------------------------------------------------------------------------ item 3: NaN/inf
def test_nan_eef_pos_on_an_episode_last_row_is_refused_naming_key_episode_step(tmp_path):
    path = small_store(tmp_path / "nan_eef.zarr")
    set_row(path, "robot0_eef_pos", 2 * LENGTH - 1, [0.1, np.nan, 0.9])  # episode 1, last step
    with pytest.raises(DatasetError, match=r"'data/robot0_eef_pos' holds NaN in episode 1 at step 19 \(global row 39\)"):
        EpisodeDataModule(str(path)).setup()
    # only the used episodes are checked: with n_demo=1 the bad episode is not read
    dm = EpisodeDataModule(str(path), n_demo=1, val_ratio=0.0)
    dm.setup()
    assert dm.num_episodes_used == 1


def test_inf_gripper_state_is_refused_naming_key_episode_step(tmp_path):
    path = small_store(tmp_path / "inf_grip.zarr")
    set_row(path, "robot0_gripper_qpos", 2 * LENGTH + 5, [np.inf, -0.04])  # episode 2, step 5
    with pytest.raises(DatasetError, match=r"'data/robot0_gripper_qpos' holds inf in episode 2 at step 5 \(global row 45\)"):
        EpisodeDataModule(str(path)).setup()


def test_normalizer_fit_refuses_non_finite_statistics_and_keeps_its_buffers():
    norm = Normalizer(num_arms=1, state_gripper_dim=2, action_gripper_dim=1)
    points, eef, act = torch.rand(5, 50, 3), torch.rand(5, 2, 3), torch.rand(5, 16, 3)
    origins = points.mean(1)
    grip, action_grip = torch.rand(50, 1, 2), torch.rand(50, 1, 1)
    bad = points.clone()
    bad[3, 7, 1] = float("nan")
    with pytest.raises(DatasetError, match=r"statistic points_scale is not finite \(value nan\).*denoised\) point clouds"):
        norm.fit(bad, eef, act, origins, grip, action_grip, "centroid")
    with pytest.raises(DatasetError, match=r"statistic pos_center is not finite"):
        norm.fit(bad, eef, act, None, grip, action_grip, "dataset")
    inf_grip = grip.clone()
    inf_grip[3, 0, 1] = float("inf")
    with pytest.raises(DatasetError, match=r"statistic state_gripper_high is not finite \(0 NaN and 1 inf of 2 entries\).*gripper state"):
        norm.fit(points, eef, act, origins, inf_grip, action_grip, "centroid")
    # a refused fit writes nothing: still unfitted, default buffers
    assert not bool(norm.fitted)
    assert float(norm.points_scale) == 1.0 and norm.state_gripper_high.tolist() == [[1.0, 1.0]]
    norm.fit(points, eef, act, origins, grip, action_grip, "centroid")  # clean samples fit
    assert bool(norm.fitted) and 0 < float(norm.points_scale) <= 1.05 * 3**0.5


def test_with_validation_off_the_policy_normalizer_still_refuses_nan_data(tmp_path):
    path = small_store(tmp_path / "nan_off.zarr")
    set_row(path, "robot0_eef_pos", LENGTH - 1, [np.nan, 0.0, 1.0])  # episode 0, last step
    dm = EpisodeDataModule(str(path), validate_finite=False, val_ratio=0.0)
    dm.setup()  # the scan is off: setup passes
    policy = EquiFormPolicy.from_config(small_model_config(num_points=16))
    # the end-effector positions of the last frame hold the NaN (whether or not a sampled window sees it)
    with pytest.raises(DatasetError, match=r"normalizer: the training frames' eef_pos hold NaN or inf \(1 NaN and 0 inf"):
        policy.fit_normalizer(dm.normalizer_samples())
    assert not bool(policy.normalizer.fitted)


# ------------------------------------------------------------------------------ item 8: units
def test_millimetre_store_warns_naming_key_and_extent(tmp_path):
    path = small_store(tmp_path / "mm.zarr")
    metre = EpisodeDataModule(str(path), val_ratio=0.0)
    metre.setup()
    metre_scale = float(_fitted_scale(metre))
    scale_positions(path, 1000.0)
    dm = EpisodeDataModule(str(path), val_ratio=0.0)
    with pytest.warns(PositionUnitsWarning) as record:
        dm.setup()  # a warning, not a refusal: setup completes
    assert dm.train_dataset is not None and len(dm.train_dataset) > 0
    message = str(record[0].message)
    assert "positions look like they are not metres" in message and "expects positions in metres in the world frame" in message
    # every position role is named with its observed extent (in the store's unit)
    for name in ("'data/robot0_eef_pos'", "'data/action'[0:3]", "'data/point_cloud'"):
        assert name in message
    eef = np.asarray(zarr.open_group(str(path), mode="r")["data/robot0_eef_pos"][...], dtype=np.float64)
    extent = np.linalg.norm(eef.max(0) - eef.min(0))
    assert extent > 100 and f"spans {extent:.4g}" in message
    # what the warning is about: the fitted scale is 1000x the metre store's
    assert float(_fitted_scale(dm)) == pytest.approx(1000 * metre_scale, rel=1e-3)


def test_metre_store_does_not_warn(tmp_path):
    path = small_store(tmp_path / "m.zarr")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        EpisodeDataModule(str(path)).setup()
    assert [w for w in record if issubclass(w.category, PositionUnitsWarning)] == []


def test_integer_positions_warn_even_with_a_small_extent(tmp_path):
    path = small_store(tmp_path / "int.zarr")
    scale_positions(path, 5.0, round_to_int=True)  # whole units, extent about 3 (< 5): integer check only
    with pytest.warns(PositionUnitsWarning, match=r"'data/robot0_eef_pos' spans [0-9.]+ \(bounding-box diagonal\), all values integers"):
        EpisodeDataModule(str(path)).setup()


def _fitted_scale(dm: EpisodeDataModule) -> torch.Tensor:
    policy = EquiFormPolicy.from_config(small_model_config(num_points=16))
    policy.fit_normalizer(dm.normalizer_samples())
    return policy.normalizer.points_scale


# ------------------------------------------------------------------------------ item 15a: cloud size
class StepCounter(Callback):
    def __init__(self) -> None:
        self.steps = 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.steps += 1


def _fit_one_step(policy, path: Path, tmp: Path) -> StepCounter:
    counter = StepCounter()
    trainer = L.Trainer(
        accelerator="cpu",
        fast_dev_run=True,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=str(tmp),
        callbacks=[counter],
    )
    trainer.fit(policy, datamodule=EpisodeDataModule(str(path), batch_size=4, val_ratio=0.0))
    return counter


def test_cloud_smaller_than_the_sampler_is_refused_at_setup_with_both_numbers(tmp_path):
    path = small_store(tmp_path / "pc128.zarr", n_points=128, n_episodes=2)
    policy = EquiFormPolicy.from_config(small_model_config(num_points=256))
    counter = StepCounter()
    with pytest.raises(
        UserInputError,
        match=r"per-step shape \(128, 6\)\) have 128 points, but the denoiser FarthestPointSampler samples 256 "
        r"\(--model.denoiser.init_args.num_points=256\): set --model.denoiser.init_args.num_points to at most 128",
    ):
        counter = _fit_one_step(policy, path, tmp_path)
    assert counter.steps == 0  # found at setup: no training step ran
    assert not bool(policy.normalizer.fitted)  # and before the normalizer pass over the data


def test_cloud_size_check_passes_a_fitting_sampler_and_a_denoiser_with_k_above_n(tmp_path):
    path = small_store(tmp_path / "pc128.zarr", n_points=128, n_episodes=2)
    # the limit is inclusive: 128 of 128 points trains
    assert _fit_one_step(EquiFormPolicy.from_config(small_model_config(num_points=128)), path, tmp_path).steps == 1
    # k > N is clamped by the denoiser, not an error: it trains one step
    geo = {"class_path": "equiform.stages.GeometricDenoiser", "init_args": {"k": 200, "num_points": 64}}
    policy = EquiFormPolicy.from_config(small_model_config(denoiser=geo))
    assert _fit_one_step(policy, path, tmp_path).steps == 1
    assert bool(policy.normalizer.fitted)


# ------------------------------------------------------------------------------ item 15b: orientations
def test_nan_quaternion_mid_episode_is_refused_at_setup(tmp_path):
    path = small_store(tmp_path / "nan_quat.zarr")
    set_row(path, "robot0_eef_quat", 2 * LENGTH + 11, [np.nan, 0.0, 0.0, 1.0])  # episode 2, step 11
    with pytest.raises(DatasetError, match=r"'data/robot0_eef_quat' holds NaN in episode 2 at step 11 \(global row 51\)"):
        EpisodeDataModule(str(path)).setup()


def test_zero_and_non_unit_quaternions_mid_episode_are_refused_at_setup(tmp_path):
    path = small_store(tmp_path / "zero_quat.zarr")
    set_row(path, "robot0_eef_quat", LENGTH + 9, [0.0, 0.0, 0.0, 0.0])  # episode 1, step 9
    with pytest.raises(
        DatasetError,
        match=r"'data/robot0_eef_quat' \(arm 0 eef_rot, quat_xyzw\) is not a valid rotation in episode 1 at step 9 "
        r"\(global row 29\): \|norm - 1\| = 1 \(each must be <= 0.1\); values \[0., 0., 0., 0.\]",
    ):
        EpisodeDataModule(str(path)).setup()
    set_row(path, "robot0_eef_quat", LENGTH + 9, [0.0, 0.0, 0.0, 1.0])
    set_row(path, "robot0_eef_quat", 4, [0.0, 0.0, 0.0, 1.5])  # episode 0, step 4: norm 1.5
    with pytest.raises(DatasetError, match=r"in episode 0 at step 4 \(global row 4\): \|norm - 1\| = 0.5"):
        EpisodeDataModule(str(path)).setup()
    set_row(path, "robot0_eef_quat", 4, [0.0, 0.0, 0.0, 1.02])  # rounding-sized error: accepted
    EpisodeDataModule(str(path)).setup()


def test_degenerate_rot6d_in_the_action_is_refused_at_setup(tmp_path):
    path = small_store(tmp_path / "bad6d.zarr")
    row = np.asarray(zarr.open_group(str(path), mode="r")["data/action"][33])
    row[6:9] = row[3:6]  # second rot6d vector equal to the first: no rotation
    set_row(path, "action", 33, row)  # episode 1, step 13
    with pytest.raises(
        DatasetError,
        match=r"'data/action'\[3:9\] \(arm 0 action rotation, rot6d_rows\) is not a valid rotation in episode 1 at step 13 "
        r"\(global row 33\): .*\|dot product\| = 1 ",
    ):
        EpisodeDataModule(str(path)).setup()
