"""The observation/action processor: one conversion path, per-role normalization, rotation conventions."""

from __future__ import annotations

import os
import zipfile

import numpy as np
import pytest
import torch
import zarr
from helpers import write_synthetic_store
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule, ZarrEpisodeStore
from equiform import EquiFormPolicy
from equiform.errors import DatasetError
from equiform.geometry.rotations import matrix_from, random_rotation
from equiform.model.canonical import points_to_frame
from equiform.model.processor import (
    Window,
    action_from_raw,
    action_to_raw,
    example_observation,
    transform_action,
    transform_observation,
    validate_observation,
)
from equiform.model.schema import ROTATION_ENCODINGS_ATTR, SCHEMA_PRESETS, get_schema


def vn_config() -> dict:
    enc = {"class_path": "equiform.stages.VNCanonicalEncoder", "init_args": {"channels": 16, "frame_hidden": [32]}}
    return small_model_config(encoder=enc)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("proc") / "s.zarr", n_episodes=5, episode_length=30, n_points=128)


def test_window_validates_itself_once():
    assert Window(16, 2, 8).first_executed == 1
    chunk = torch.arange(16.0)[None, :, None]
    assert Window(16, 2, 8).executed(chunk)[0, :, 0].tolist() == list(range(1, 9))
    with pytest.raises(ValueError, match=r"n_action_steps \(16\) must be in \[1, horizon - n_obs_steps \+ 1\] = \[1, 15\]"):
        Window(16, 2, 16)
    with pytest.raises(ValueError, match=r"horizon \(2\) must be >= n_obs_steps \(3\)"):
        Window(2, 3, 1)


def test_training_and_predict_action_convert_raw_observations_identically(store):
    """The same raw arrays give bit-identical role tensors in a training item and in predict_action."""
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.0)
    dm.setup("fit")
    policy = EquiFormPolicy.from_config(vn_config())
    raw_store = ZarrEpisodeStore(store)
    for i in (0, 7, len(dm.train_dataset) - 1):
        item = dm.train_dataset[i]
        w = dm.train_dataset.sampler.window(i)
        rows = np.clip(np.arange(w.offset, w.offset + 2), 0, None) + dm.store.episode_range(w.episode)[0]
        raw = {k: raw_store.read_rows(k, rows) for k in policy.schema.observation_keys()}
        roles, batched = policy.observation_roles(raw)
        assert not batched
        for name, value in item["obs"].items():
            assert roles[name].dtype == value.dtype == torch.float32
            assert torch.equal(roles[name][0], value), name


def test_per_role_normalized_values_stay_in_unit_range_under_rotations(store):
    """Normalized points, eef and action positions of the fitted training windows stay in [-1, 1]
    for 100 random rotations of the data, and each role has its own scale."""
    torch.manual_seed(0)
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.0)
    dm.setup("fit")
    policy = EquiFormPolicy.from_config(vn_config())
    samples = dm.normalizer_samples(10_000)
    policy.fit_normalizer(samples)
    norm = policy.normalizer
    scales = [float(norm.points_scale), float(norm.eef_scale), float(norm.action_scale)]
    assert len(set(scales)) == 3 and all(0.01 < s < 1.0 for s in scales), scales
    windows = samples["windows"]
    points = policy.stages.denoiser(windows["obs"]["point_cloud"])
    c = points[:, 0].mean(1)  # the VN frame origin: the reference cloud's centroid
    worst = 0.0
    for R in random_rotation((100,), generator=torch.Generator().manual_seed(1)):
        Rb = R.expand(points.shape[0], 3, 3)
        p = norm.normalize_points(points_to_frame(Rb, c, points))
        e = norm.normalize_eef(points_to_frame(Rb, c, windows["obs"]["eef_pos"]))
        a = norm.normalize_action_position(points_to_frame(Rb, c, windows["action"][..., None, :3]))
        worst = max(worst, float(p.abs().max()), float(e.abs().max()), float(a.abs().max()))
    assert 0.5 < worst <= 1.0, worst


def test_dp3_and_vn_modes_use_the_same_rule(store):
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.0)
    dm.setup("fit")
    samples = dm.normalizer_samples(10_000)
    dp3 = EquiFormPolicy.from_config(small_model_config())
    dp3.fit_normalizer(samples)
    n = dp3.normalizer
    flat = dp3.stages.denoiser(samples["windows"]["obs"]["point_cloud"]).reshape(-1, 3).double()
    centre = (flat.amin(0) + flat.amax(0)) / 2
    assert torch.allclose(n.pos_center.double(), centre, atol=1e-6)
    assert float(n.points_scale) == pytest.approx(float((flat - centre).norm(dim=-1).max()) * 1.05, rel=1e-5)


def _rows_to_columns_store(src, dst, declare: str | None):
    """Copy of ``src`` with the rot6d action re-encoded as columns; optionally record the encoding."""
    root = zarr.open_group(str(src), mode="r")
    out = zarr.open_group(str(dst), mode="w", zarr_format=2)
    out.create_group("data"), out.create_group("meta")
    out["meta"].create_array("episode_ends", data=np.asarray(root["meta/episode_ends"][...]))
    for key in root["data"].array_keys():
        a = np.asarray(root[f"data/{key}"][...])
        if key == "action":
            R = matrix_from(torch.from_numpy(a[:, 3:9].astype(np.float64)), "rot6d_rows")
            a = a.copy()
            a[:, 3:9] = torch.cat([R[..., :, 0], R[..., :, 1]], -1).numpy()
        out["data"].create_array(key, data=a)
    if declare is not None:
        out.attrs[ROTATION_ENCODINGS_ATTR] = {"action": declare, "robot0_eef_quat": "quat_xyzw"}
    return dst


def test_rows_store_with_mimicgen_preset_matches_columns_store_declared_as_such(store, tmp_path):
    rows_store = write_synthetic_store(tmp_path / "rows.zarr", n_episodes=3, episode_length=30, n_points=96,
                                       record_encodings=False)  # as Diffusion Policy's stores: rows, no attribute
    cols_store = _rows_to_columns_store(rows_store, tmp_path / "cols.zarr", declare="rot6d_columns")
    dms = [EpisodeDataModule(str(p), batch_size=4, val_ratio=0.0) for p in (rows_store, cols_store)]
    for dm in dms:
        dm.setup("fit")
    assert dms[0].schema.action_rot_encoding == "rot6d_rows" and dms[1].schema.action_rot_encoding == "rot6d_columns"
    raw = [np.asarray(zarr.open_group(str(p))["data/action"][...]) for p in (rows_store, cols_store)]
    assert np.abs(raw[0][:, 3:9] - raw[1][:, 3:9]).max() > 0.1  # the stores really differ on disk
    policy = EquiFormPolicy.from_config(vn_config())
    policy.fit_normalizer(dms[0].normalizer_samples(64))
    for i in (0, 11, 40):
        a, b = dms[0].train_dataset[i], dms[1].train_dataset[i]
        assert (a["action"] - b["action"]).abs().max() < 1e-6
        frame = policy.stages.encoder.frame(a["obs"]["point_cloud"][None], 0)
        ta = policy.processor.action_to_model(frame.rotation, frame.translation, a["action"][None])
        tb = policy.processor.action_to_model(frame.rotation, frame.translation, b["action"][None])
        assert (ta - tb).abs().max() < 1e-5


def test_transposed_declared_convention_is_refused(tmp_path):
    rows_store = write_synthetic_store(tmp_path / "rows.zarr", n_episodes=3, episode_length=30, n_points=96,
                                       record_encodings=False)
    dm = EpisodeDataModule(str(rows_store), schema={**_schema_dict("rot6d_columns")}, val_ratio=0.0)
    with pytest.raises(DatasetError, match=r"look like rot6d_rows, not the declared rot6d_columns: decoded as "
                                           r"rot6d_columns they are a median [0-9.]+ deg .*action_rot_encoding: rot6d_rows"):
        dm.setup("fit")
    # the same store declared right loads
    EpisodeDataModule(str(rows_store), schema=_schema_dict("rot6d_rows"), val_ratio=0.0).setup("fit")


def _schema_dict(action_rot_encoding: str) -> dict:
    import dataclasses

    return {**dataclasses.asdict(get_schema("mimicgen")), "action_rot_encoding": action_rot_encoding}


def test_predict_action_answers_in_the_training_convention_and_poses_are_explicit(store):
    policy = EquiFormPolicy.from_config(vn_config())
    dm = EpisodeDataModule(str(store), batch_size=4, val_ratio=0.0)
    dm.setup("fit")
    policy.fit_normalizer(dm.normalizer_samples(32))
    raw = {k: np.asarray(v) for k, v in zip(policy.schema.observation_keys(),
                                            [ZarrEpisodeStore(store).read(k, 0, 2) for k in policy.schema.observation_keys()])}
    actions = policy.predict_action(raw, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (8, 10) and policy.schema.action_rot_encoding == "rot6d_rows"
    pos, rot, grip = policy.actions_to_poses(actions)
    assert pos.shape == (8, 1, 3) and rot.shape == (8, 1, 3, 3) and grip.shape == (8, 1, 1)
    # rows on the wire: the first two rows of the returned rotation are the 6D part
    np.testing.assert_allclose(rot[:, 0, :2, :].reshape(8, 6).numpy(), matrix_from(
        torch.from_numpy(actions[:, 3:9].astype(np.float64)), "rot6d_rows")[:, :2, :].reshape(8, 6).numpy(), atol=1e-6)
    assert torch.allclose(rot[:, 0].transpose(-1, -2) @ rot[:, 0], torch.eye(3, dtype=rot.dtype).expand(8, 3, 3), atol=1e-6)
    assert np.allclose(action_to_raw(policy.schema, action_from_raw(policy.schema, actions)).numpy(), actions, atol=1e-6)


def test_transform_helpers_move_observations_and_actions_consistently():
    schema = get_schema("mimicgen")
    gen = torch.Generator().manual_seed(0)
    R = random_rotation((), generator=gen, dtype=torch.float64)
    t = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    Q = random_rotation((2,), generator=gen, dtype=torch.float64)
    from equiform.geometry.rotations import encode_matrix

    obs = {"point_cloud": torch.randn(2, 5, 6, dtype=torch.float64), "robot0_eef_pos": torch.randn(2, 3, dtype=torch.float64),
           "robot0_eef_quat": encode_matrix(Q, "quat_xyzw"), "robot0_gripper_qpos": torch.rand(2, 2, dtype=torch.float64)}
    moved = transform_observation(schema, obs, R, t)
    assert torch.allclose(moved["point_cloud"][..., :3], obs["point_cloud"][..., :3] @ R.T + t)
    assert torch.equal(moved["point_cloud"][..., 3:], obs["point_cloud"][..., 3:])  # rgb untouched
    assert torch.allclose(matrix_from(moved["robot0_eef_quat"], "quat_xyzw"), R @ Q, atol=1e-12)
    assert torch.equal(moved["robot0_gripper_qpos"], obs["robot0_gripper_qpos"])
    a = torch.cat([obs["robot0_eef_pos"], encode_matrix(Q, "rot6d"), torch.ones(2, 1, dtype=torch.float64)], -1)
    b = transform_action(schema, a, R, t)
    assert torch.allclose(b[:, :3], a[:, :3] @ R.T + t) and torch.allclose(matrix_from(b[:, 3:9], "rot6d"), R @ Q, atol=1e-12)


def test_zip_packed_store_loads_read_only(store, tmp_path):
    zipped = tmp_path / "s.zarr.zip"
    with zipfile.ZipFile(zipped, "w") as zf:  # Diffusion Policy's ReplayBuffer cache layout
        for root, _, files in os.walk(store):
            for f in files:
                full = os.path.join(root, f)
                zf.write(full, os.path.relpath(full, store))
    dm, ref = EpisodeDataModule(str(zipped), val_ratio=0.0), EpisodeDataModule(str(store), val_ratio=0.0)
    dm.setup("fit"), ref.setup("fit")
    a, b = dm.train_dataset[5], ref.train_dataset[5]
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["obs"]["point_cloud"], b["obs"]["point_cloud"])
    from datamodules import EpisodeStoreWriter

    with pytest.raises(DatasetError, match="zip-packed store .*read-only"):
        EpisodeStoreWriter(zipped, resume=True)


@pytest.mark.parametrize("preset", sorted(SCHEMA_PRESETS))
def test_the_example_observation_is_valid_for_every_schema_and_has_identity_orientations(preset):
    schema = get_schema(preset)
    obs = example_observation(schema, n_obs_steps=2, num_points=96)
    assert validate_observation(schema, obs, 2, 96) is False  # unbatched, every key and width right
    assert obs[schema.point_cloud.key].shape == (2, 96, 3)
    for arm in schema.arms:
        if arm.eef_rot is not None:
            rot = torch.from_numpy(obs[arm.eef_rot.key][:, arm.eef_rot.start:arm.eef_rot.stop].astype(np.float64))
            assert torch.allclose(matrix_from(rot, arm.eef_rot_encoding), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
