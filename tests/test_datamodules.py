"""Episode store, sampler and datamodule: DP window semantics, formats, splits, workers, errors."""

from __future__ import annotations

import json
import pickle
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from helpers import write_synthetic_store
from rich.console import Console

from datamodules import (
    EpisodeDataModule,
    EpisodeStoreWriter,
    SequenceSampler,
    ZarrEpisodeStore,
    print_store_info,
    store_info,
)
from equiform.errors import DatasetError
from equiform.model.processor import Window, action_from_raw, raw_to_roles
from equiform.model.schema import get_schema

LENGTHS = (10, 12, 20)  # the hand-built store: rows 0-9, 10-21, 22-41
IDENTITY_6D = np.array([1, 0, 0, 0, 1, 0], dtype=np.float32)
MIMICGEN_KEYS = get_schema("mimicgen").keys()


# ----------------------------------------------------------------------------------------------
# hand-built stores whose every value is its global row index (frames are identifiable)
# ----------------------------------------------------------------------------------------------


def frame_episode(first_row: int, length: int, n_points: int = 4) -> dict[str, np.ndarray]:
    t = np.arange(first_row, first_row + length, dtype=np.float32)
    col = t[:, None]
    return {
        "point_cloud": np.broadcast_to(t[:, None, None], (length, n_points, 6)).copy(),
        "robot0_eef_pos": np.concatenate([col, col + 0.25, col + 0.5], axis=1),
        "robot0_eef_quat": np.tile(np.array([0, 0, 0, 1], dtype=np.float32), (length, 1)),
        "robot0_gripper_qpos": np.concatenate([col, -col], axis=1),
        "action": np.concatenate([col, col + 0.25, col + 0.5, np.tile(IDENTITY_6D, (length, 1)), col], axis=1),
    }


def write_frame_store(path: Path, lengths: tuple[int, ...] = LENGTHS, zarr_format: int = 2, edit=None) -> Path:
    """Write the frame store; ``edit(episode_index, arrays)`` may modify an episode before writing."""
    writer = EpisodeStoreWriter(path, zarr_format=zarr_format, overwrite=True)
    first = 0
    for i, length in enumerate(lengths):
        episode = frame_episode(first, length)
        if edit is not None:
            edit(i, episode)
        writer.append(episode)
        first += length
    return path


def write_raw_store(path: Path, data: Mapping[str, np.ndarray], episode_ends: np.ndarray | None) -> Path:
    """A store written with zarr directly (not by us), to build inconsistent ones."""
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for key, value in data.items():
        root.create_array(f"data/{key}", data=value, chunks=(100, *value.shape[1:]))
    if episode_ends is not None:
        root.create_array("meta/episode_ends", data=np.asarray(episode_ends))
    return path


@pytest.fixture(scope="module")
def frame_store(tmp_path_factory) -> Path:
    return write_frame_store(tmp_path_factory.mktemp("frames") / "frames.zarr")


@pytest.fixture(scope="module")
def small_store(tmp_path_factory) -> Path:
    """10 synthetic episodes of 12 steps (5 windows each)."""
    return write_synthetic_store(tmp_path_factory.mktemp("small") / "small.zarr", n_episodes=10, episode_length=12, n_points=8)


def frames_of(x: torch.Tensor) -> list[float]:
    """The global row index each frame of a frame-store tensor came from (its first entry)."""
    return x.reshape(x.shape[0], -1)[:, 0].tolist()


# ----------------------------------------------------------------------------------------------
# windows: diffusion_policy semantics
# ----------------------------------------------------------------------------------------------


def test_window_count_is_length_minus_7_per_episode():
    sampler = SequenceSampler(np.cumsum(LENGTHS), Window(16, 2, 8))
    assert sampler.windows_per_episode.tolist() == [L - 7 for L in LENGTHS] == [3, 5, 13]
    assert len(sampler) == 21
    # too-short episodes contribute no window (DP's max(0, ...)); a masked-out episode neither
    short = SequenceSampler(np.cumsum([5, 7, 8, 9]), episode_mask=[True, True, True, False])
    assert short.windows_per_episode.tolist() == [0, 0, 1, 0]


def test_first_and_last_windows_pad_by_repeating_edge_frames(frame_store):
    dm = EpisodeDataModule(str(frame_store), val_ratio=0.0)
    dm.setup()
    ds = dm.train_dataset
    assert len(ds) == 21

    first = ds[0]  # episode 0, window starting at step -1
    assert frames_of(first["obs"]["point_cloud"]) == [0, 0]
    assert frames_of(first["action"]) == [0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 9, 9, 9]

    last_ep0 = ds[2]  # episode 0's last window starts at step 1: the tail repeats frame 9
    assert frames_of(last_ep0["obs"]["eef_pos"]) == [1, 2]
    assert frames_of(last_ep0["action"]) == [1, 2, 3, 4, 5, 6, 7, 8, 9] + [9] * 7

    last = ds[20]  # episode 2 (rows 22-41) starts its last window at step 20 - 16 + 7 = 11
    assert frames_of(last["obs"]["gripper"]) == [33, 34]
    assert frames_of(last["action"]) == list(range(33, 42)) + [41] * 7

    assert first["obs"]["point_cloud"].shape == (2, 4, 3)
    assert first["obs"]["eef_pos"].shape == (2, 1, 3)
    assert first["obs"]["eef_rot"].shape == (2, 1, 3, 3)
    assert first["obs"]["gripper"].shape == (2, 1, 2)
    assert first["action"].shape == (16, 10)
    assert all(v.dtype == torch.float32 for v in [*first["obs"].values(), first["action"]])
    assert torch.equal(first["obs"]["eef_rot"][0, 0], torch.eye(3))
    assert first["obs"]["eef_pos"][1, 0].tolist() == [0.0, 0.25, 0.5]


class RecordingStore:
    """Wraps a store and records every read."""

    def __init__(self, store: ZarrEpisodeStore) -> None:
        self.store = store
        self.episode_ends = store.episode_ends
        self.reads: list[tuple[str, int, int]] = []

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        self.reads.append((key, start, stop))
        return self.store.read(key, start, stop)


@pytest.mark.parametrize("n_obs_steps", [2, 3])
def test_only_the_first_n_obs_steps_observation_frames_are_read(frame_store, n_obs_steps):
    store = RecordingStore(ZarrEpisodeStore(frame_store))
    sampler = SequenceSampler(store.episode_ends, Window(16, n_obs_steps, 8))
    obs_keys = ["point_cloud", "robot0_eef_pos"]
    for i in range(len(sampler)):
        store.reads.clear()
        out = sampler.sample(store, i, obs_keys, ["action"])
        assert [r[0] for r in store.reads] == [*obs_keys, "action"]  # one contiguous read per key
        for key, start, stop in store.reads:
            assert stop - start <= (n_obs_steps if key in obs_keys else 16)
        assert out["point_cloud"].shape[0] == out["robot0_eef_pos"].shape[0] == n_obs_steps
        assert out["action"].shape[0] == 16
        # the observations are the window's first frames
        np.testing.assert_array_equal(out["robot0_eef_pos"][:, 0], out["action"][:n_obs_steps, 0])


# ----------------------------------------------------------------------------------------------
# formats, splits, workers, encodings, normalizer samples
# ----------------------------------------------------------------------------------------------


def test_zarr_format_2_and_3_load_identically_with_metadata_as_written(tmp_path):
    paths = {
        fmt: write_synthetic_store(tmp_path / f"v{fmt}.zarr", n_episodes=3, episode_length=40, n_points=32, zarr_format=fmt)
        for fmt in (2, 3)
    }
    stores = {fmt: ZarrEpisodeStore(p) for fmt, p in paths.items()}
    for fmt, store in stores.items():
        assert store.zarr_format == fmt
        assert store.num_steps == 120  # crosses the 100-step chunk boundary
        assert store.chunks("point_cloud") == (100, 32, 6)
        assert store.chunks("action") == (100, 10)
        (codec,) = store.compressors("point_cloud")
        assert (codec["id"], codec["cname"], codec["clevel"], codec["shuffle"]) == ("blosc", "zstd", 3, "shuffle")
    # and on disk, in each format's own metadata
    zarray = json.loads((paths[2] / "data" / "point_cloud" / ".zarray").read_text())
    assert zarray["chunks"] == [100, 32, 6] and zarray["zarr_format"] == 2
    assert {k: zarray["compressor"][k] for k in ("id", "cname", "clevel", "shuffle")} == {
        "id": "blosc", "cname": "zstd", "clevel": 3, "shuffle": 1,
    }  # fmt: skip
    meta3 = json.loads((paths[3] / "data" / "point_cloud" / "zarr.json").read_text())
    assert meta3["chunk_grid"]["configuration"]["chunk_shape"] == [100, 32, 6]
    blosc = [c["configuration"] for c in meta3["codecs"] if c["name"] == "blosc"]
    assert len(blosc) == 1 and (blosc[0]["cname"], blosc[0]["clevel"], blosc[0]["shuffle"]) == ("zstd", 3, "shuffle")

    for key in MIMICGEN_KEYS:
        np.testing.assert_array_equal(stores[2].read(key, 0, 120), stores[3].read(key, 0, 120))
    datasets = {}
    for fmt, p in paths.items():
        dm = EpisodeDataModule(str(p), val_ratio=0.0)
        dm.setup()
        datasets[fmt] = dm.train_dataset
    assert len(datasets[2]) == len(datasets[3]) == 3 * 33
    for i in range(len(datasets[2])):
        a, b = datasets[2][i], datasets[3][i]
        assert torch.equal(a["action"], b["action"])
        assert all(torch.equal(a["obs"][k], b["obs"][k]) for k in a["obs"])


def _leaves(x):
    if isinstance(x, Mapping):
        for k in sorted(x):
            yield from _leaves(x[k])
    else:
        yield x


def test_in_memory_items_equal_streamed_items(small_store):
    dms = {}
    for in_memory in (False, True):
        dms[in_memory] = EpisodeDataModule(str(small_store), n_demo=6, val_ratio=0.2, in_memory=in_memory)
        dms[in_memory].setup()
    streamed, loaded = dms[False].train_dataset, dms[True].train_dataset
    assert len(streamed) == len(loaded) == 5 * 5
    for i in range(len(streamed)):
        a, b = streamed[i], loaded[i]
        assert torch.equal(a["action"], b["action"]) and all(torch.equal(a["obs"][k], b["obs"][k]) for k in a["obs"])
    a, b = (torch.cat([t.flatten() for t in _leaves(dm.normalizer_samples(16))]) for dm in dms.values())
    assert torch.equal(a, b)


def test_split_is_by_whole_episodes_disjoint_and_seeded(small_store):
    def split(seed: int, ratio: float = 0.2) -> EpisodeDataModule:
        dm = EpisodeDataModule(str(small_store), val_ratio=ratio, seed=seed)
        dm.setup()
        return dm

    dm = split(seed=42)
    train, val = set(dm.train_episodes.tolist()), set(dm.val_episodes.tolist())
    assert len(val) == 2 and len(train) == 8
    assert train.isdisjoint(val) and train | val == set(range(10))
    train_ds, val_ds = dm.train_dataset, dm.val_dataset
    assert {train_ds.sampler.episode(i) for i in range(len(train_ds))} == train
    assert {val_ds.sampler.episode(i) for i in range(len(val_ds))} == val
    assert len(train_ds) == 8 * 5 and len(val_ds) == 2 * 5

    again = split(seed=42)
    assert again.val_episodes.tolist() == dm.val_episodes.tolist()
    others = {tuple(split(seed=s).val_episodes.tolist()) for s in range(5)}
    assert len(others) > 1  # the seed matters
    assert split(seed=0, ratio=0.02).val_episodes.size == 1  # max(1, round(0.2))

    none = split(seed=0, ratio=0.0)
    assert none.val_episodes.size == 0 and none.train_episodes.size == 10
    assert none.val_dataloader() == [] and none.test_dataloader() == []


def test_n_demo_takes_the_first_episodes(small_store):
    dm = EpisodeDataModule(str(small_store), n_demo=4, val_ratio=0.25, seed=3)
    dm.setup()
    assert sorted([*dm.train_episodes.tolist(), *dm.val_episodes.tolist()]) == [0, 1, 2, 3]
    assert dm.val_episodes.size == 1
    assert len(dm.train_dataset) + len(dm.val_dataset) == 4 * 5
    with pytest.raises(ValueError, match=r"n_demo=11 but .*small\.zarr' holds only 10 episodes"):
        EpisodeDataModule(str(small_store), n_demo=11).setup()


def _item_signatures(loader) -> list[tuple[float, ...]]:
    out = []
    for batch in loader:
        flat = [batch["action"].flatten(1), *(v.flatten(1) for v in batch["obs"].values())]
        out += [tuple(row) for row in torch.cat(flat, dim=1).tolist()]
    return sorted(out)


def test_two_workers_yield_the_same_items_as_zero(small_store):
    def loader(workers: int):
        dm = EpisodeDataModule(str(small_store), batch_size=7, num_workers=workers, val_ratio=0.2, persistent_workers=False)
        dm.setup()
        return dm.train_dataloader()

    zero, two = _item_signatures(loader(0)), _item_signatures(loader(2))
    assert len(zero) == len(two) == 8 * 5
    assert zero == two


def test_axis_angle_actions_equal_the_rot6d_version(tmp_path):
    dms = {}
    for enc in ("rot6d_rows", "axis_angle"):
        p = write_synthetic_store(tmp_path / f"{enc}.zarr", n_episodes=3, episode_length=30, n_points=16, action_encoding=enc)
        dms[enc] = EpisodeDataModule(str(p), val_ratio=0.0)
        dms[enc].setup()
    assert dms["rot6d_rows"].store.shape("action") == (90, 10)
    assert dms["axis_angle"].store.shape("action") == (90, 7)
    a, b = dms["rot6d_rows"].train_dataset, dms["axis_angle"].train_dataset
    assert len(a) == len(b) == 3 * 23
    worst = max((a[i]["action"] - b[i]["action"]).abs().max().item() for i in range(len(a)))
    assert b[0]["action"].shape == (16, 10)
    assert worst < 1e-6
    assert torch.equal(a[5]["obs"]["point_cloud"], b[5]["obs"]["point_cloud"])


def test_normalizer_samples_cover_only_training_episodes(frame_store):
    dm = EpisodeDataModule(str(frame_store), val_ratio=0.34, seed=0)
    dm.setup()
    assert dm.val_episodes.size == 1 and dm.train_episodes.size == 2
    rows = sorted(r for e in dm.train_episodes for r in range(*dm.store.episode_range(int(e))))
    samples = dm.normalizer_samples(max_windows=5)
    assert samples["gripper"].shape == (len(rows), 1, 2)
    assert samples["action"].shape == (len(rows), 10)
    assert frames_of(samples["action"]) == rows
    windows = samples["windows"]
    assert windows["obs"]["point_cloud"].shape == (5, 2, 4, 3) and windows["action"].shape == (5, 16, 10)
    clouds = [f for w in windows["obs"]["point_cloud"] for f in frames_of(w)]
    assert set(clouds) <= set(rows) and clouds[0] == rows[0]
    n_windows = len(dm.train_dataset)
    assert dm.normalizer_samples(max_windows=10_000)["windows"]["action"].shape[0] == n_windows


# ----------------------------------------------------------------------------------------------
# the store and writer
# ----------------------------------------------------------------------------------------------


def test_store_api_and_pickling(frame_store):
    store = ZarrEpisodeStore(frame_store, keys=["action", "point_cloud"])
    assert store.num_episodes == 3 and store.num_steps == 42
    assert store.episode_ends.dtype == np.int64 and store.episode_ends.tolist() == [10, 22, 42]
    assert store.episode_range(1) == (10, 22)
    assert store.keys == ("action", "point_cloud")
    assert store.shape("point_cloud") == (42, 4, 6) and store.dtype("action") == np.float32
    assert store.read("action", 20, 23)[:, 0].tolist() == [20, 21, 22]
    clone = pickle.loads(pickle.dumps(store))
    np.testing.assert_array_equal(clone.read("point_cloud", 0, 42), store.read("point_cloud", 0, 42))
    with pytest.raises(KeyError, match="'robot0_eef_pos' is not among the keys"):
        store.read("robot0_eef_pos", 0, 1)


def test_interrupted_write_is_reported_and_repaired_by_resume(tmp_path):
    path = write_frame_store(tmp_path / "s.zarr")
    # an append interrupted after some data/* grew, before episode_ends was rewritten
    root = zarr.open_group(str(path), mode="r+")
    root["data/action"].resize((47, 10))
    root["data/point_cloud"].resize((45, 4, 6))
    with pytest.raises(ValueError, match=r"'data/action' has 47 steps but meta/episode_ends\[-1\] = 42.*resume=True"):
        ZarrEpisodeStore(path)
    # ... or interrupted between growing episode_ends and writing its new entry
    root["meta/episode_ends"].resize((4,))
    with pytest.raises(ValueError, match=r"strictly increasing .*entry 3 is 0 after 42.*resume=True"):
        ZarrEpisodeStore(path)

    writer = EpisodeStoreWriter(path, resume=True)
    assert writer.num_episodes == 3 and writer.num_steps == 42
    repaired = ZarrEpisodeStore(path)
    assert repaired.shape("action") == (42, 10) and repaired.episode_ends.tolist() == [10, 22, 42]
    writer.append(frame_episode(42, 9))
    assert ZarrEpisodeStore(path).episode_ends.tolist() == [10, 22, 42, 51]
    assert ZarrEpisodeStore(path).read("action", 40, 44)[:, 0].tolist() == [40, 41, 42, 43]
    # data that no longer covers the last episode is not what an interrupted write leaves: resume
    # refuses it without writing; only the explicit truncating repair drops that episode, and its
    # end reads 0 if episode_ends grows again (a later interrupted append never exposes a stale end)
    root["data/point_cloud"].resize((45, 4, 6))
    with pytest.raises(DatasetError):
        EpisodeStoreWriter(path, resume=True)
    assert root["meta/episode_ends"][...].tolist() == [10, 22, 42, 51]
    EpisodeStoreWriter(path, resume=True, repair="truncate")
    assert ZarrEpisodeStore(path).episode_ends.tolist() == [10, 22, 42]
    root["meta/episode_ends"].resize((4,))
    assert root["meta/episode_ends"][3] == 0


def test_writer_rejects_inconsistent_episodes(tmp_path):
    writer = EpisodeStoreWriter(tmp_path / "w.zarr", zarr_format=3)
    episode = frame_episode(0, 6)
    with pytest.raises(ValueError, match=r"episode key 'action' has 5 steps but 'point_cloud' has 6"):
        writer.append({**episode, "action": episode["action"][:5]})
    writer.append(episode)
    with pytest.raises(ValueError, match=r"episode key 'action' has per-step shape \(7,\) and dtype float32; the store holds per-step shape \(10,\)"):
        writer.append({**episode, "action": episode["action"][:, :7]})
    with pytest.raises(ValueError, match=r"episode key 'robot0_eef_pos' .* dtype float64"):
        writer.append({**episode, "robot0_eef_pos": episode["robot0_eef_pos"].astype(np.float64)})
    with pytest.raises(ValueError, match=r"missing \['action'\]"):
        writer.append({k: v for k, v in episode.items() if k != "action"})
    assert ZarrEpisodeStore(tmp_path / "w.zarr").episode_ends.tolist() == [6]  # failed appends wrote nothing
    with pytest.raises(FileExistsError, match="overwrite=True .* resume=True"):
        EpisodeStoreWriter(tmp_path / "w.zarr")


def test_store_info_reports_counts_and_streamed_min_max(frame_store):
    info = store_info(frame_store)
    assert (info["episodes"], info["steps"], info["zarr_format"]) == (3, 42, 2)
    assert info["episode_length"] == {"min": 10, "mean": 14.0, "max": 20}
    action = info["keys"]["action"]
    assert action["shape"] == (42, 10) and action["dtype"] == "float32" and action["chunks"] == (100, 10)
    assert action["compressor"] == "blosc/zstd/3/shuffle"
    assert (action["min"], action["max"]) == (0.0, 41.5)
    assert (info["keys"]["robot0_gripper_qpos"]["min"], info["keys"]["robot0_gripper_qpos"]["max"]) == (-41.0, 41.0)
    console = Console(record=True, width=120)
    print_store_info(frame_store, console=console)
    text = console.export_text()
    assert "robot0_eef_quat" in text and "42x4x6" in text and "blosc/zstd/3/shuffle" in text


# ----------------------------------------------------------------------------------------------
# bad input: the message says what is wrong where
# ----------------------------------------------------------------------------------------------


def test_missing_key_names_key_and_store(tmp_path):
    path = write_frame_store(tmp_path / "nogrip.zarr", edit=lambda i, ep: ep.pop("robot0_gripper_qpos"))
    with pytest.raises(KeyError, match=r"nogrip\.zarr': missing key 'data/robot0_gripper_qpos'; available keys: \['action'"):
        ZarrEpisodeStore(path, keys=MIMICGEN_KEYS)
    with pytest.raises(KeyError, match=r"nogrip\.zarr'.*robot0_gripper_qpos"):
        EpisodeDataModule(str(path)).setup()


def test_data_length_must_equal_last_episode_end(tmp_path):
    data = {k: v for k, v in frame_episode(0, 42).items()}
    data["robot0_eef_pos"] = data["robot0_eef_pos"][:41]
    path = write_raw_store(tmp_path / "short.zarr", data, np.cumsum(LENGTHS))
    with pytest.raises(ValueError, match=r"short\.zarr': 'data/robot0_eef_pos' has 41 steps but meta/episode_ends\[-1\] = 42"):
        EpisodeDataModule(str(path)).setup()


def test_episode_ends_must_be_valid(tmp_path):
    data = frame_episode(0, 42)
    with pytest.raises(ValueError, match=r"meta/episode_ends must be strictly increasing .*entry 1 is 10 after 10"):
        ZarrEpisodeStore(write_raw_store(tmp_path / "a.zarr", data, np.array([10, 10, 42])))
    with pytest.raises(ValueError, match=r"meta/episode_ends\[0\] must be > 0 .*got 0"):
        ZarrEpisodeStore(write_raw_store(tmp_path / "b.zarr", data, np.array([0, 20, 42])))
    with pytest.raises(ValueError, match=r"meta/episode_ends must hold integers; got dtype float64"):
        ZarrEpisodeStore(write_raw_store(tmp_path / "c.zarr", data, np.array([10.0, 22.0, 42.0])))
    with pytest.raises(KeyError, match=r"d\.zarr': missing 'meta/episode_ends'"):
        ZarrEpisodeStore(write_raw_store(tmp_path / "d.zarr", data, None))


def test_nan_point_cloud_and_inf_action_name_the_episode(tmp_path):
    def nan_cloud(i, ep):
        if i == 1:
            ep["point_cloud"][2, 3, 0] = np.nan  # episode 1, step 2 (row 12)

    def inf_action(i, ep):
        if i == 2:
            ep["action"][3, 4] = np.inf  # episode 2, step 3 (row 25)

    nan_path = write_frame_store(tmp_path / "nan.zarr", edit=nan_cloud)
    with pytest.raises(ValueError, match=r"nan\.zarr': 'data/point_cloud' holds NaN in episode 1 at step 2 \(global row 12\)"):
        EpisodeDataModule(str(nan_path)).setup()
    inf_path = write_frame_store(tmp_path / "inf.zarr", edit=inf_action)
    with pytest.raises(ValueError, match=r"'data/action' holds inf in episode 2 at step 3"):
        EpisodeDataModule(str(inf_path)).setup()
    with pytest.raises(ValueError, match=r"'data/action' holds inf in episode 2 at step 3"):
        ZarrEpisodeStore(inf_path).check_finite(episodes=[2])
    ZarrEpisodeStore(inf_path).check_finite(episodes=[0, 1])  # the other episodes are clean

    # with the setup scan off, the per-item check still names the episode
    dm = EpisodeDataModule(str(nan_path), validate_finite=False, val_ratio=0.0)
    dm.setup()
    with pytest.raises(ValueError, match=r"non-finite 'point_cloud' in episode 1"):
        dm.train_dataset[3 + 2]  # episode 1's window at step 1 observes steps 1 and 2
    dm = EpisodeDataModule(str(inf_path), validate_finite=False, val_ratio=0.0)
    dm.setup()
    with pytest.raises(ValueError, match=r"non-finite 'action' in episode 2"):
        dm.train_dataset[3 + 5]


def test_wrong_point_cloud_rank(tmp_path):
    def flatten(i, ep):
        ep["point_cloud"] = ep["point_cloud"][..., :3].reshape(len(ep["point_cloud"]), -1)

    path = write_frame_store(tmp_path / "flat.zarr", edit=flatten)
    with pytest.raises(ValueError, match=r"flat\.zarr: key 'point_cloud' must hold per-step point clouds .*got per-step shape \(12,\)"):
        EpisodeDataModule(str(path)).setup()


def test_unknown_schema_preset(frame_store):
    with pytest.raises(ValueError, match=r"unknown schema preset 'mimicgenn'; known presets: \['mimicgen', 'pusht', 'robotwin'\]"):
        EpisodeDataModule(str(frame_store), schema="mimicgenn")


def test_nonexistent_path_says_how_to_create_a_store(tmp_path):
    missing = tmp_path / "nope.zarr"
    dm = EpisodeDataModule(str(missing))
    with pytest.raises(FileNotFoundError, match=r"nope\.zarr' does not exist; point --data.path at a DP/DP3-layout zarr store"):
        dm.prepare_data()
    with pytest.raises(FileNotFoundError, match=r"EpisodeStoreWriter"):
        dm.setup()
    with pytest.raises(FileNotFoundError, match=r"`equiform data generate TASK --episodes N --out PATH\.zarr`"):
        dm.prepare_data()
    with pytest.raises(FileNotFoundError, match=r"nope\.zarr' does not exist"):
        ZarrEpisodeStore(missing)


def test_window_settings_are_validated(frame_store):
    with pytest.raises(ValueError, match=r"n_action_steps \(16\) must be in \[1, horizon - n_obs_steps \+ 1\] = \[1, 15\]"):
        EpisodeDataModule(str(frame_store), horizon=16, n_obs_steps=2, n_action_steps=16)
    with pytest.raises(ValueError, match=r"horizon \(2\) must be >= n_obs_steps \(3\)"):
        EpisodeDataModule(str(frame_store), horizon=2, n_obs_steps=3, n_action_steps=1)
    with pytest.raises(ValueError, match=r"val_ratio must be in \[0, 1\), got 1.5"):
        EpisodeDataModule(str(frame_store), val_ratio=1.5)


def test_zero_quaternion_is_an_error_not_identity():
    from equiform.model.schema import get_schema

    schema = get_schema("mimicgen")
    raw = {
        "point_cloud": np.zeros((2, 4, 3), np.float32),
        "robot0_eef_pos": np.zeros((2, 3)),
        "robot0_eef_quat": np.array([[0, 0, 0, 1.0], [0, 0, 0, 0]]),
        "robot0_gripper_qpos": np.zeros((2, 2)),
    }
    with pytest.raises(ValueError, match=r"'robot0_eef_quat' holds a quaternion of norm 0"):
        raw_to_roles(schema, raw)


def test_robotwin_preset_rejects_joint_space_actions():
    from equiform.model.schema import get_schema

    schema = get_schema("robotwin")
    assert schema.num_arms == 2 and schema.action_dim == 20
    with pytest.raises(ValueError, match="expected last-axis width 20 \\(rot6d_rows.*got 14"):
        action_from_raw(schema, np.zeros((3, 14)))
