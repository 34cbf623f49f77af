"""Store integrity and non-destructive repair.

Every test writes a real store with :class:`EpisodeStoreWriter`, damages it on disk the way a crash,
a foreign tool or a bad disk would, and checks what the readers, ``resume``, ``equiform data info``
/ ``repair`` and the datamodule do. Refusals must leave the store byte-identical.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import zarr
from helpers import synthetic_episode, write_synthetic_store
from rich.console import Console

from datamodules import EpisodeDataModule
from datamodules.info import print_store_info, store_info
from datamodules.store import REPAIR_HINT, WRITER_ATTR, ZarrEpisodeStore
from datamodules.store_repair import plan_repair
from datamodules.store_writer import EpisodeStoreWriter
from equiform.cli import main
from equiform.errors import DatasetError
from equiform.model.schema import ROTATION_ENCODINGS_ATTR, get_schema

LENGTHS = (60, 45, 95)  # episode_ends [60, 105, 200]
N_POINTS = 16


def _hashes(path: Path) -> dict[str, str]:
    """sha256 of every file under ``path`` by relative name: equal dicts = byte-identical store."""
    out = {}
    for root, _, names in os.walk(path):
        for name in names:
            f = Path(root) / name
            out[f.relative_to(path).as_posix()] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def _episode(i: int, length: int, seed: int | None = None) -> dict[str, np.ndarray]:
    episode = synthetic_episode(np.random.default_rng([3, i]), length, N_POINTS)
    if seed is not None:
        episode["episode_seed"] = np.full(length, seed, dtype=np.int64)
    return episode


def _store(path: Path, lengths=LENGTHS, generated: bool = False, zarr_format: int = 2) -> Path:
    """A store of ours; ``generated`` makes it look like ``equiform data generate`` output (task lift)."""
    writer = EpisodeStoreWriter(path, zarr_format=zarr_format, chunk_steps=50, overwrite=True)
    for i, n in enumerate(lengths):
        writer.append(_episode(i, n, seed=10 + 2 * i if generated else None))
    if generated:
        zarr.open_group(str(path), mode="r+").attrs.update(
            {"task": "lift", "schema": "mimicgen", "seed": 10, "generator": "equiform data generate",
             ROTATION_ENCODINGS_ATTR: get_schema("mimicgen").rotation_encodings()})
    return path


def _shrink_data(path: Path, rows: int) -> None:
    """Damage: every data/* holds ``rows`` rows (fewer than episode_ends[-1]; our writer never does this)."""
    group = zarr.open_group(str(path), mode="r+")
    for key in group["data"].array_keys():
        arr = group["data"][key]
        arr.resize((rows, *arr.shape[1:]))


def _interrupted_append(path: Path, episode: dict[str, np.ndarray], keys: list[str], grow_ends: bool) -> None:
    """What a kill inside ``EpisodeStoreWriter.append`` leaves: the rows of ``keys`` written (the
    writer's first phase), ``episode_ends`` grown by one entry that was never written (reads 0)."""
    group = zarr.open_group(str(path), mode="r+")
    ends = group["meta/episode_ends"]
    start = int(ends[-1])
    for key in keys:
        arr = group[f"data/{key}"]
        stop = start + episode[key].shape[0]
        arr.resize((stop, *arr.shape[1:]))
        arr[start:stop] = episode[key]
    if grow_ends:
        ends.resize((ends.shape[0] + 1,))


def _make_foreign(path: Path) -> None:
    """A store another tool wrote: no equiform writer/generator attribute."""
    group = zarr.open_group(str(path), mode="r+")
    for name in (WRITER_ATTR, "generator"):
        if name in group.attrs:
            del group.attrs[name]


def _simulator_spy(monkeypatch) -> list[tuple]:
    """Replace the simulator module: building a SimEnv is recorded and stops the run."""
    built: list[tuple] = []

    class SimEnvSpy:
        def __init__(self, *args, **kwargs):
            built.append(args)
            raise RuntimeError("simulator started")

    fake = types.ModuleType("equiform.sim.env")
    fake.SimEnv = SimEnvSpy
    monkeypatch.setitem(sys.modules, "equiform.sim.env", fake)
    return built


def _generate():
    pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
    from equiform.sim.generate import generate

    return generate


# -------------------------------------------------------------------------------------------------
# item 1: resume never destroys data it did not write or cannot explain
# -------------------------------------------------------------------------------------------------


def test_writer_resume_refuses_ends_beyond_the_data_and_leaves_the_store_byte_identical(tmp_path):
    path = _store(tmp_path / "s.zarr")
    _shrink_data(path, 185)  # episode_ends [60, 105, 200] over 185-row arrays
    before = _hashes(path)
    with pytest.raises(DatasetError, match=r"meta/episode_ends\[2\] = 200 but data/action has 185 rows.*nothing was changed"):
        EpisodeStoreWriter(path, resume=True)
    assert _hashes(path) == before  # the old code had truncated it to [60, 105] / 105 rows here
    group = zarr.open_group(str(path), mode="r")
    assert group["meta/episode_ends"][...].tolist() == [60, 105, 200]
    assert group["data/action"].shape == (185, 10)
    # the readers refuse it and point at inspection, not at a destructive command
    with pytest.raises(DatasetError, match="has 185 steps but meta/episode_ends") as err:
        ZarrEpisodeStore(path)
    assert "equiform data info" in str(err.value) and "equiform data info" in REPAIR_HINT
    assert "--truncate" not in REPAIR_HINT.split("before you add")[0]


def test_generate_resume_refuses_inconsistent_store_before_building_the_simulator(tmp_path, monkeypatch):
    generate = _generate()
    built = _simulator_spy(monkeypatch)
    path = _store(tmp_path / "lift.zarr", generated=True)
    _shrink_data(path, 185)
    before = _hashes(path)
    with pytest.raises(DatasetError, match=r"meta/episode_ends\[2\] = 200 but data/action has 185 rows"):
        generate("lift", 5, path, resume=True, progress=False)
    assert built == []  # refused during validation, no simulator was started
    assert _hashes(path) == before


def test_generate_resume_refuses_foreign_stores_unchanged(tmp_path, monkeypatch):
    generate = _generate()
    built = _simulator_spy(monkeypatch)
    # a foreign store (no generator attribute, no data/episode_seed) with rows beyond episode_ends
    foreign = _store(tmp_path / "foreign.zarr", lengths=(30, 30))
    _interrupted_append(foreign, _episode(9, 20), ["action", "point_cloud"], grow_ends=False)
    _make_foreign(foreign)
    before = _hashes(foreign)
    with pytest.raises(DatasetError, match="not written by `equiform data generate`.*Nothing was changed"):
        generate("lift", 5, foreign, resume=True, progress=False)
    with pytest.raises(DatasetError, match="not written by equiform .*changes nothing in a store it did not write"):
        EpisodeStoreWriter(foreign, resume=True)
    with pytest.raises(DatasetError, match="not written by equiform"):
        EpisodeStoreWriter(foreign, resume=True, repair="truncate")
    assert _hashes(foreign) == before
    assert zarr.open_group(str(foreign), mode="r")["data/action"].shape[0] == 80
    # generator attribute but no data/episode_seed: cannot say where to continue
    no_seeds = _store(tmp_path / "noseed.zarr", lengths=(30,))
    zarr.open_group(str(no_seeds), mode="r+").attrs.update({"generator": "equiform data generate", "task": "lift"})
    before = _hashes(no_seeds)
    with pytest.raises(DatasetError, match="no data/episode_seed"):
        generate("lift", 5, no_seeds, resume=True, progress=False)
    assert _hashes(no_seeds) == before and built == []


def test_non_monotonic_episode_ends_are_refused_unchanged(tmp_path):
    path = _store(tmp_path / "s.zarr")
    zarr.open_group(str(path), mode="r+")["meta/episode_ends"][:] = [60, 200, 105]
    before = _hashes(path)
    with pytest.raises(DatasetError, match=r"entry 2 is 105 after 200 \(not strictly increasing\).*nothing was changed"):
        EpisodeStoreWriter(path, resume=True)
    assert _hashes(path) == before


def test_interrupted_write_of_ours_resumes_and_reports_the_dropped_rows(tmp_path, caplog):
    path = _store(tmp_path / "s.zarr")
    kept = {key: ZarrEpisodeStore(path).read(key, 0, 200) for key in ZarrEpisodeStore(path).keys}
    # killed after writing 2 of 5 keys of a 30-step episode, after growing episode_ends
    _interrupted_append(path, _episode(7, 30), ["action", "point_cloud"], grow_ends=True)
    with pytest.raises(DatasetError, match=r"entry 3 is 0 after 200"):
        ZarrEpisodeStore(path)
    with caplog.at_level(logging.WARNING, logger="equiform.store"):
        writer = EpisodeStoreWriter(path, resume=True)
    assert writer.num_episodes == 3 and writer.num_steps == 200
    assert writer.repairs == [
        "dropping a half-written trailing meta/episode_ends entry (0)",
        "dropping 30 rows of a partial episode beyond episode_ends[-1]=200 from 'data/action' (rows [200, 230))",
        "dropping 30 rows of a partial episode beyond episode_ends[-1]=200 from 'data/point_cloud' (rows [200, 230))",
    ]
    assert [r.getMessage().split(": ", 1)[1] for r in caplog.records] == writer.repairs
    store = ZarrEpisodeStore(path)
    for key, value in kept.items():  # the complete episodes are untouched
        np.testing.assert_array_equal(store.read(key, 0, 200), value)
    writer.append(_episode(8, 12))
    assert ZarrEpisodeStore(path).episode_ends.tolist() == [60, 105, 200, 212]
    np.testing.assert_array_equal(ZarrEpisodeStore(path).read("action", 200, 212), _episode(8, 12)["action"])


def test_generate_resume_drops_a_partial_episode_then_continues_after_the_last_seed(tmp_path, monkeypatch, caplog):
    generate = _generate()
    built = _simulator_spy(monkeypatch)
    path = _store(tmp_path / "lift.zarr", lengths=(30, 25), generated=True)  # seeds 10, 12
    _interrupted_append(path, _episode(5, 20, seed=13), ["action", "episode_seed"], grow_ends=False)
    with caplog.at_level(logging.WARNING, logger="equiform.store"):
        # a store without a `cloud_backend` attribute was rendered (written before ray casting)
        assert generate("lift", 2, path, resume=True, progress=False, cloud_backend="render") == 2  # no simulation
    assert "dropping 20 rows of a partial episode beyond episode_ends[-1]=55 from 'data/action'" in caplog.text
    assert built == [] and ZarrEpisodeStore(path).shape("episode_seed") == (55,)
    # more episodes wanted: validation passes and the simulator is built (the spy stops it there)
    with pytest.raises(RuntimeError, match="simulator started"):
        generate("lift", 3, path, resume=True, progress=False, cloud_backend="render")
    assert len(built) == 1


def test_repair_command_dry_run_changes_nothing_and_truncate_repairs_our_store(tmp_path, capsys):
    path = _store(tmp_path / "s.zarr")
    _shrink_data(path, 185)
    before = _hashes(path)
    with pytest.raises(SystemExit) as exit_:
        main(["data", "repair", str(path)])
    out = capsys.readouterr().out
    assert exit_.value.code == 1 and _hashes(path) == before
    assert "would remove: dropping meta/episode_ends entry 2 (values [200]): 1 episode(s)" in out
    assert "would remove: dropping 80 rows beyond episode_ends[1]=105 from 'data/point_cloud' (rows [105, 185))" in out
    with pytest.raises(SystemExit) as exit_:
        main(["data", "repair", str(path), "--truncate"])
    assert exit_.value.code == 0
    store = ZarrEpisodeStore(path)
    assert store.episode_ends.tolist() == [60, 105] and store.shape("action") == (105, 10)
    np.testing.assert_array_equal(store.read("action", 60, 105), _episode(1, 45)["action"])
    # a foreign store is never repaired: one-line error, exit 2, unchanged
    _shrink_data(path, 90)
    _make_foreign(path)
    before = _hashes(path)
    with pytest.raises(SystemExit) as exit_:
        main(["data", "repair", str(path), "--truncate"])
    assert exit_.value.code == 2 and "not written by equiform" in capsys.readouterr().err
    assert _hashes(path) == before


def test_data_info_describes_an_inconsistent_store(tmp_path):
    path = _store(tmp_path / "s.zarr")
    _shrink_data(path, 185)
    console = Console(record=True, width=200)
    with pytest.raises(DatasetError, match="has 185 steps"):
        print_store_info(path, console=console)
    text = console.export_text()
    assert "INCONSISTENT episode store" in text and "meta/episode_ends[2] = 200 but data/action has 185 rows" in text
    assert "3 entries, last [60, 105, 200]" in text and "not an interrupted write: resume refuses" in text
    assert not plan_repair(path).partial_tail


# -------------------------------------------------------------------------------------------------
# item 4: missing chunk files (silent zeros)
# -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("zarr_format, chunk_file", [(2, "1.0.0"), (3, "c/1/0/0")])
def test_missing_chunk_is_refused_at_datamodule_setup(tmp_path, zarr_format, chunk_file):
    # 6 episodes x 40 steps, chunks of 100 rows: chunk 1 = rows [100, 200) = episodes 2-4
    path = write_synthetic_store(tmp_path / "s.zarr", n_episodes=6, episode_length=40, zarr_format=zarr_format)
    os.remove(path / "data" / "point_cloud" / chunk_file)
    assert not zarr.open_group(str(path), mode="r")["data/point_cloud"][100:200].any()  # the silent zeros
    dm = EpisodeDataModule(str(path), schema="mimicgen", batch_size=4, val_ratio=0.0, num_workers=0)
    with pytest.raises(DatasetError, match=(
            rf"'data/point_cloud' is missing 1 chunk file\(s\) \('data/point_cloud/{chunk_file}'\): global rows "
            r"\[100, 200\) \(100 rows, episode\(s\) 2-4\) read as the fill value 0")):
        dm.setup("fit")
    # the first two episodes (rows [0, 80)) do not touch the missing chunk
    dm = EpisodeDataModule(str(path), schema="mimicgen", batch_size=4, val_ratio=0.0, num_workers=0, n_demo=2)
    dm.setup("fit")
    assert len(dm.train_dataset) > 0


def test_missing_chunk_is_reported_by_data_info(tmp_path, capsys):
    path = write_synthetic_store(tmp_path / "s.zarr", n_episodes=6, episode_length=40)
    os.remove(path / "data" / "action" / "2.0")  # rows [200, 240) = episode 5
    info = store_info(path, stats=False)
    assert info["keys"]["action"]["missing_chunks"] == {"files": ["2.0"], "rows": [[200, 240]]}
    assert info["keys"]["point_cloud"]["missing_chunks"] is None
    with pytest.raises(SystemExit) as exit_:
        main(["data", "info", str(path)])
    out = capsys.readouterr().out
    assert exit_.value.code == 1
    assert ("MISSING CHUNKS 'data/action' is missing 1 chunk file(s) ('data/action/2.0'): global rows [200, 240) "
            "(40 rows, episode(s) 5)") in out


def test_writer_writes_all_zero_chunks_so_they_are_not_missing(tmp_path):
    # zarr-python 3 skips all-fill-value chunks by default; then zeros would look like a lost file
    path = tmp_path / "z.zarr"
    writer = EpisodeStoreWriter(path, zarr_format=3, chunk_steps=10)
    episode = _episode(0, 25)
    episode["robot0_gripper_qpos"][:] = 0.0
    writer.append(episode)
    assert sorted(os.listdir(path / "data" / "robot0_gripper_qpos" / "c")) == ["0", "1", "2"]
    assert ZarrEpisodeStore(path).missing_chunks() == {}


# -------------------------------------------------------------------------------------------------
# item 14 (store): errors that name the file
# -------------------------------------------------------------------------------------------------


def test_corrupt_chunk_bytes_name_the_key_chunk_and_rows(tmp_path):
    path = write_synthetic_store(tmp_path / "s.zarr", n_episodes=6, episode_length=40)
    chunk = path / "data" / "action" / "1.0"
    chunk.write_bytes(b"\xff" * chunk.stat().st_size)  # overwritten bytes: Blosc cannot decode them
    store = ZarrEpisodeStore(path)
    named = r"cannot decode chunk file 'data/action/1.0' \(global rows \[100, 200\), episode\(s\) 2-4\): RuntimeError"
    with pytest.raises(DatasetError, match=named):
        store.read("action", 90, 110)
    with pytest.raises(DatasetError, match=named):
        store.read_rows("action", np.array([5, 150]))
    with pytest.raises(DatasetError, match=named):
        list(store.iter_blocks("action"))
    np.testing.assert_array_equal(store.read("action", 0, 100)[:3], store.read_rows("action", np.arange(3)))
    dm = EpisodeDataModule(str(path), schema="mimicgen", batch_size=4, val_ratio=0.0, num_workers=0)
    with pytest.raises(DatasetError, match=named):
        dm.setup("fit")  # the low-dim keys are loaded at setup


@pytest.mark.parametrize("zarr_format, chunk_file", [(2, "0"), (3, "c/0")])
def test_deleted_episode_ends_chunk_is_named_and_never_repaired(tmp_path, zarr_format, chunk_file):
    path = write_synthetic_store(tmp_path / "s.zarr", n_episodes=3, episode_length=40, zarr_format=zarr_format)
    os.remove(path / "meta" / "episode_ends" / chunk_file)
    with pytest.raises(DatasetError, match=(
            rf"chunk file\(s\) \['meta/episode_ends/{chunk_file}'\] of meta/episode_ends are missing, so its entries "
            r"\[0, 3\) read as the fill value 0")) as err:
        ZarrEpisodeStore(path)
    assert "must be > 0" not in str(err.value)
    before = _hashes(path)
    with pytest.raises(DatasetError, match="meta/episode_ends are missing.*nothing was changed"):
        EpisodeStoreWriter(path, resume=True, repair="truncate")  # would otherwise drop every row
    assert _hashes(path) == before
