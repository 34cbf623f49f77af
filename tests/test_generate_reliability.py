"""`equiform data generate`: bit-reproducible stores for a seed, and refused or failed runs that
leave no store blocking the re-run. Real robosuite, `lift`, 2 episodes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from datamodules.store import ZarrEpisodeStore  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.sim.generate import EVAL_SEED_BASE, GenerationError, generate  # noqa: E402

EPISODES = 2


def _arrays(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``meta/episode_ends`` and every ``data/<key>`` read in full."""
    store = ZarrEpisodeStore(path)
    rows = np.arange(int(store.episode_ends[-1]))
    return np.asarray(store.episode_ends), {k: np.asarray(store.read_rows(k, rows)) for k in store.available_keys()}


def _assert_bit_equal(a: Path, b: Path) -> None:
    ends_a, data_a = _arrays(a)
    ends_b, data_b = _arrays(b)
    assert ends_a.tolist() == ends_b.tolist()
    assert sorted(data_a) == sorted(data_b)
    for key in data_a:
        assert data_a[key].dtype == data_b[key].dtype, key
        # bit equality (not allclose): the same seed must give the same bytes
        assert data_a[key].tobytes() == data_b[key].tobytes(), (
            f"{key}: max |diff| {np.abs(data_a[key].astype(np.float64) - data_b[key]).max():.3g}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """Seed 0, 1 worker, written where a refused ``--seed`` was tried first (the re-run must work)."""
    path = tmp_path_factory.mktemp("ref") / "lift.zarr"
    with pytest.raises(UserInputError, match=r"--seed 99995 .* reach the evaluation seeds \(100000\+"):
        generate("lift", EPISODES, path, seed=EVAL_SEED_BASE - 5, progress=False)
    assert not os.path.lexists(path)  # refused before anything was created
    assert generate("lift", EPISODES, path, seed=0, workers=1, progress=False) == EPISODES
    return path


def test_refused_seed_leaves_no_store_and_the_rerun_with_a_good_seed_works(reference):
    ends, data = _arrays(reference)
    assert len(ends) == EPISODES
    starts = np.concatenate([[0], ends[:-1]])
    assert data["episode_seed"][starts].tolist() == [0, 1]  # lift's expert succeeds on seeds 0 and 1


def test_the_store_records_the_workspace_box_its_clouds_were_cropped_to(reference):
    import zarr

    # lift's table top is 0.8 m: the box above it (equiform.geometry.clouds.WorkspaceBox.above_table)
    crop = zarr.open_group(str(reference), mode="r").attrs["cloud_crop"]
    assert crop == {"low": [-0.3, -0.3, 0.8 + 0.02], "high": [0.3, 0.3, 0.8 + 0.62]}


def test_same_seed_twice_gives_bit_identical_stores(reference, tmp_path):
    again = tmp_path / "again.zarr"
    generate("lift", EPISODES, again, seed=0, workers=1, progress=False)
    _assert_bit_equal(reference, again)


@pytest.mark.slow
def test_one_and_two_workers_give_bit_identical_stores(reference, tmp_path):
    two = tmp_path / "two.zarr"
    generate("lift", EPISODES, two, seed=0, workers=2, progress=False)
    _assert_bit_equal(reference, two)


@pytest.mark.slow
def test_too_few_episodes_keeps_the_store_and_resume_completes_it_identically(reference, tmp_path):
    path = tmp_path / "short.zarr"
    with pytest.raises(GenerationError, match=r"only 1/2 successful episodes .* keeps the 1 episode\(s\): run the same command with --resume"):
        generate("lift", EPISODES, path, seed=0, max_attempts=1, progress=False)
    assert ZarrEpisodeStore(path).num_episodes == 1
    assert generate("lift", EPISODES, path, seed=0, resume=True, progress=False) == EPISODES
    _assert_bit_equal(reference, path)  # interrupted + resumed == uninterrupted


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"episodes": -3}, "--episodes must be >= 1 (successful episodes wanted in the store), got -3"),
        ({"seed": -1}, "--seed must be >= 0"),
        ({"seed": EVAL_SEED_BASE}, "--seed 100000 with up to 13 attempts uses reset seeds 100000..100012"),
        ({"workers": 0}, "--workers must be >= 1"),
        ({"resume": True, "overwrite": True}, "--resume and --overwrite contradict each other"),
    ],
)
def test_refused_arguments_create_nothing(tmp_path, kwargs, message):
    path = tmp_path / "out" / "lift.zarr"
    args = {"episodes": 1, "seed": 0, **kwargs}
    with pytest.raises(UserInputError) as info:
        generate("lift", args.pop("episodes"), path, progress=False, **args)
    assert message in str(info.value)
    assert list(tmp_path.iterdir()) == []  # not even the parent directory


def test_out_inside_a_file_is_refused_before_simulating(tmp_path):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("not a directory\n")
    with pytest.raises(UserInputError, match=r"--out .*notes.txt' is not a directory"):
        generate("lift", 1, blocker / "lift.zarr", progress=False)
    assert blocker.read_text() == "not a directory\n"


def test_existing_out_is_refused_and_left_alone(reference):
    before = {p: p.stat().st_mtime_ns for p in reference.rglob("*")}
    with pytest.raises(FileExistsError, match=r"--out .* already exists; pass --resume to continue it, --overwrite"):
        generate("lift", 1, reference, progress=False)
    assert {p: p.stat().st_mtime_ns for p in reference.rglob("*")} == before
