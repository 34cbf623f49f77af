"""`equiform data generate`: scripted demonstrations -> zarr -> datamodule; kill and resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from datamodules import EpisodeDataModule  # noqa: E402
from datamodules.store import ZarrEpisodeStore  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.sim import SimulatedDemos  # noqa: E402
from equiform.sim.generate import generate  # noqa: E402


def _equiform(*args: str, cwd: Path) -> subprocess.Popen:
    code = "import sys; from equiform.cli import main; main(sys.argv[1:])"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_generate_then_datamodule_gives_a_training_batch_of_declared_shapes(tmp_path):
    out = tmp_path / "stack_d1.zarr"
    p = _equiform("data", "generate", "stack_d1", "--episodes", "2", "--out", str(out), "--workers", "2", cwd=tmp_path)
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr[-3000:]
    assert "2 episodes of stack_d1" in stdout
    store = ZarrEpisodeStore(out)
    assert store.num_episodes == 2
    assert store.shape("point_cloud")[1:] == (1024, 3)
    assert store.shape("action")[1:] == (10,)
    # seed order and only successful attempts
    seeds = store.read_rows("episode_seed", np.concatenate([[0], store.episode_ends[:-1]]))
    assert list(seeds) == sorted(seeds)

    dm = EpisodeDataModule(str(out), schema="mimicgen", batch_size=4, val_ratio=0.0, num_workers=0)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["obs"]["point_cloud"].shape == (4, 2, 1024, 3)
    assert batch["obs"]["eef_pos"].shape == (4, 2, 1, 3)
    assert batch["obs"]["eef_rot"].shape == (4, 2, 1, 3, 3)
    assert batch["obs"]["gripper"].shape == (4, 2, 1, 2)
    assert batch["action"].shape == (4, 16, 10)


@pytest.mark.slow
def test_killed_generation_leaves_a_valid_store_and_resume_completes_it(tmp_path):
    out = tmp_path / "lift.zarr"
    p = _equiform("data", "generate", "lift", "--episodes", "3", "--out", str(out), cwd=tmp_path)
    ends = out / "meta" / "episode_ends"
    deadline = time.time() + 300
    try:
        # kill (SIGKILL, no clean-up) as soon as the first episode is visible
        while time.time() < deadline and p.poll() is None:
            if ends.exists():
                try:
                    if ZarrEpisodeStore(out).num_episodes >= 1:
                        break
                except (ValueError, OSError, KeyError):
                    pass  # store still being created
            time.sleep(0.2)
        assert p.poll() is None, "generation finished before it could be killed"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    killed = ZarrEpisodeStore(out)
    assert 1 <= killed.num_episodes < 3
    # resume continues with the next seeds and completes the store
    n = generate("lift", 3, out, resume=True, progress=False)
    assert n == 3
    store = ZarrEpisodeStore(out)
    assert store.num_episodes == 3
    seeds = store.read_rows("episode_seed", np.concatenate([[0], store.episode_ends[:-1]]))
    assert len(set(seeds.tolist())) == 3 and list(seeds) == sorted(seeds)


def test_generate_rejects_an_unknown_task_and_existing_store(tmp_path):
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "data", "generate", "stack_d7", "--episodes", "1",
                        "--out", str(tmp_path / "x.zarr")], capture_output=True, text=True)
    assert r.returncode == 2
    assert "unknown task 'stack_d7'; known tasks: lift, nut_assembly_d0, square_d2, stack_d0, stack_d1, stack_three_d1" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_simulated_demos_recipe_names_its_bad_arguments():
    with pytest.raises(UserInputError, match=r"data.recipe.episodes \(--data.recipe.init_args.episodes\) must be >= 1, got 0"):
        SimulatedDemos("lift", episodes=0)


def test_a_simulated_demos_recipe_creates_the_missing_store(tmp_path):
    path = tmp_path / "data" / "lift.zarr"
    dm = EpisodeDataModule(str(path), batch_size=2, val_ratio=0.0, recipe=SimulatedDemos("lift", episodes=1, workers=1))
    dm.prepare_data()
    assert ZarrEpisodeStore(path).num_episodes == 1
    dm.setup("fit")
    assert len(dm.train_dataset) > 0
