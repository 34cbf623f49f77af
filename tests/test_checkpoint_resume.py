"""Atomic checkpoint writes, preemption (SIGTERM), exact resume after SIGKILL, `--ckpt_path last|auto`.

The fit runs are real `equiform fit` subprocesses on a synthetic store, killed with real signals.
A fault injection that lives in the tests (`tests/slow_checkpoint_write.py`, which runs the CLI with
a patched `torch.save`) pauses the N-th checkpoint write of the process half-way, so a kill lands in
the middle of a write.
"""

from __future__ import annotations

import errno
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import write_synthetic_store
from policy_helpers import SMALL_YAML

from equiform.errors import CheckpointError, UserInputError
from equiform.rng import capture_rng_state, restore_rng_state
from equiform.training.checkpointing import AtomicCheckpointIO, newest_last_checkpoint, resolve_ckpt_path

REPO = Path(__file__).resolve().parents[1]
STEPS = 8  # 5 training batches per epoch here: the runs cross an epoch end and its validation


def tiny_config() -> dict:
    cfg = yaml.safe_load(SMALL_YAML)
    cfg["model"]["encoder"] = {"class_path": "equiform.stages.MLPPointEncoder"}
    cfg["model"]["head"]["class_path"] = "equiform.stages.DDIMHead"
    cfg["trainer"].update(enable_progress_bar=False, logger=False, max_epochs=10, max_steps=STEPS)
    cfg["seed_everything"] = 7
    return cfg


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("resume")
    write_synthetic_store(d / "data.zarr", n_episodes=4, episode_length=30, n_points=128)
    (d / "tiny.yaml").write_text(yaml.safe_dump(tiny_config()))
    return d


SLOW_WRITER = str(REPO / "tests" / "slow_checkpoint_write.py")


def cli(slow_write: str | None) -> list[str]:
    """The `equiform` command; ``slow_write="N:SECONDS"`` pauses the N-th checkpoint write half-way."""
    return [sys.executable, SLOW_WRITER, slow_write] if slow_write else [sys.executable, "-m", "equiform.cli"]


def fit(workdir: Path, root: str, *extra: str, env: dict[str, str] | None = None, slow_write: str | None = None) -> subprocess.Popen:
    args = [*cli(slow_write), "fit", "--config", "tiny.yaml", "--data.path", "data.zarr",
            f"--trainer.default_root_dir={root}", "--checkpoint.last_every_n_train_steps=1", *extra]
    full_env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", **(env or {}))
    return subprocess.Popen(args, cwd=workdir, env=full_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for_paused_write(proc: subprocess.Popen, timeout: float = 240.0) -> str:
    """Read stderr until the fault injection says the write is paused half-way; return that line."""
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout
    seen: list[str] = []
    for line in proc.stderr:
        seen.append(line)
        if line.startswith("EQUIFORM_TEST: paused writing"):
            return line
        assert time.monotonic() < deadline, "".join(seen[-20:])
    raise AssertionError(f"exited ({proc.wait()}) without pausing a write:\n{''.join(seen[-30:])}")


def finish(proc: subprocess.Popen, timeout: float = 300.0) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def assert_same_weights(a: dict, b: dict) -> None:
    assert a["global_step"] == b["global_step"] == STEPS
    assert a["state_dict"].keys() == b["state_dict"].keys()
    differing = [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])]
    assert differing == [], f"{len(differing)} tensors differ, e.g. {differing[:3]}"


@pytest.fixture(scope="module")
def uninterrupted(workdir: Path) -> dict:
    rc, err = finish(fit(workdir, "run_a"))
    assert rc == 0, err[-3000:]
    return load(workdir / "run_a" / "checkpoints" / "last.ckpt")


# ------------------------------------------------------------------------------ fast tests
def test_failed_save_leaves_previous_checkpoint_and_no_temp_file(tmp_path, monkeypatch):
    io_plugin = AtomicCheckpointIO()
    target = tmp_path / "last.ckpt"
    io_plugin.save_checkpoint({"global_step": 1, "w": torch.arange(1000.0)}, target)
    before = target.read_bytes()

    def disk_full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(CheckpointError, match=r"last\.ckpt.*No space left on device.*previous checkpoint"):
        io_plugin.save_checkpoint({"global_step": 2, "w": torch.zeros(1000)}, target)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no temp file left
    assert target.read_bytes() == before
    assert load(target)["global_step"] == 1


def test_rng_state_survives_weights_only_round_trip(tmp_path):
    torch.manual_seed(3)
    np.random.seed(4)
    random.seed(5)
    np.random.normal()  # leaves a cached gaussian in numpy's state
    torch.save({"rng": capture_rng_state()}, tmp_path / "s.pt")
    first = (torch.rand(5), np.random.normal(size=5), [random.random() for _ in range(5)])
    restore_rng_state(torch.load(tmp_path / "s.pt", weights_only=True)["rng"])
    again = (torch.rand(5), np.random.normal(size=5), [random.random() for _ in range(5)])
    assert torch.equal(first[0], again[0])
    assert np.array_equal(first[1], again[1])
    assert first[2] == again[2]


def test_ckpt_path_last_refuses_without_checkpoint_and_auto_starts_fresh(tmp_path, capsys):
    empty = tmp_path / "checkpoints"
    with pytest.raises(UserInputError, match=r"--ckpt_path last.*checkpoints.*--ckpt_path auto"):
        resolve_ckpt_path("last", empty)
    assert resolve_ckpt_path("auto", empty) is None
    assert "training from scratch" in capsys.readouterr().err
    empty.mkdir()
    (empty / "last.ckpt.tmp-123").write_bytes(b"partial")  # a killed write is not a checkpoint
    assert resolve_ckpt_path("auto", empty) is None
    (empty / "last.ckpt").write_bytes(b"x")
    assert resolve_ckpt_path("auto", empty) == "last"
    assert resolve_ckpt_path("last", empty) == "last"
    assert resolve_ckpt_path(str(empty / "last.ckpt"), empty) == str(empty / "last.ckpt")  # a file: as given
    with pytest.raises(UserInputError, match=r"--ckpt_path 'some/file.ckpt': no such checkpoint file"):
        resolve_ckpt_path("some/file.ckpt", empty)
    assert resolve_ckpt_path("best", empty) == "best"  # Lightning's own names and URLs are Lightning's to resolve
    assert resolve_ckpt_path("s3://bucket/run.ckpt", empty) == "s3://bucket/run.ckpt"


# ------------------------------------------------------------------------------ real kills
@pytest.mark.slow
def test_sigkill_during_checkpoint_write_keeps_previous_and_resume_is_exact(workdir, uninterrupted):
    # the 4th write is step 4's last.ckpt: kill it half-written
    proc = fit(workdir, "run_b", slow_write="4:120")
    line = wait_for_paused_write(proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    ckpt_dir = workdir / "run_b" / "checkpoints"
    temps = [p for p in ckpt_dir.iterdir() if ".tmp-" in p.name]
    assert len(temps) == 1 and temps[0].name in line and not temps[0].name.endswith(".ckpt")
    previous = load(ckpt_dir / "last.ckpt")  # the previous checkpoint is whole and loadable
    assert previous["global_step"] == 3

    rc, err = finish(fit(workdir, "run_b", "--ckpt_path", "last"))
    assert rc == 0, err[-3000:]
    assert_same_weights(uninterrupted, load(ckpt_dir / "last.ckpt"))  # bit-equal on CPU


@pytest.mark.slow
def test_sigterm_saves_resumable_checkpoint_exits_143_and_resume_is_exact(workdir, uninterrupted):
    # SIGTERM arrives while step 2's checkpoint is being written (paused 3 s): that write completes,
    # the run stops at that step boundary instead of training on
    proc = fit(workdir, "run_c", slow_write="2:3")
    wait_for_paused_write(proc)
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc, err = finish(proc, timeout=120)
    took = time.monotonic() - sent
    assert rc == 143, err[-3000:]
    assert "received SIGTERM" in err and "Traceback" not in err
    assert took < 30, f"took {took:.1f} s to stop after SIGTERM"
    ckpt_dir = workdir / "run_c" / "checkpoints"
    assert load(ckpt_dir / "last.ckpt")["global_step"] == 2
    assert not [p for p in ckpt_dir.iterdir() if ".tmp-" in p.name]

    rc, err = finish(fit(workdir, "run_c", "--ckpt_path", "last"))
    assert rc == 0, err[-3000:]
    assert_same_weights(uninterrupted, load(ckpt_dir / "last.ckpt"))


@pytest.mark.slow
def test_a_moved_run_folder_resumes_into_its_one_last_ckpt(workdir, uninterrupted):
    # the callback state restored from last.ckpt names the folder it was written in; Lightning then
    # writes last-v1.ckpt beside the stale last.ckpt, the file every reader of the folder expects
    proc = fit(workdir, "run_moving", slow_write="2:3")
    wait_for_paused_write(proc)
    proc.send_signal(signal.SIGTERM)
    rc, err = finish(proc, timeout=120)
    assert rc == 143, err[-3000:]
    (workdir / "run_moving").rename(workdir / "run_moved")
    rc, err = finish(fit(workdir, "run_moved", "--ckpt_path", "last"))
    assert rc == 0, err[-3000:]
    ckpt_dir = workdir / "run_moved" / "checkpoints"
    assert sorted(p.name for p in ckpt_dir.glob("last*.ckpt")) == ["last.ckpt"]
    assert_same_weights(uninterrupted, load(ckpt_dir / "last.ckpt"))
    assert newest_last_checkpoint(ckpt_dir) == ckpt_dir / "last.ckpt"


def test_newest_last_checkpoint_is_the_newest_last_file_as_lightning_resumes(tmp_path):
    assert newest_last_checkpoint(tmp_path / "nothing") is None
    (tmp_path / "epoch0-step5.ckpt").write_bytes(b"")
    assert newest_last_checkpoint(tmp_path) is None  # a kept checkpoint is not a resume point
    for name, mtime in (("last-v1.ckpt", 2_000_000), ("last.ckpt", 1_000_000)):  # a folder from before the one-last.ckpt rule
        (tmp_path / name).write_bytes(b"")
        os.utime(tmp_path / name, (mtime, mtime))
    assert newest_last_checkpoint(tmp_path) == tmp_path / "last-v1.ckpt"


def test_a_signal_before_the_first_training_step_exits_at_once(tmp_path, capsys):
    # during setup (the denoiser cache fill can take minutes) there is nothing to save: waiting for
    # a step boundary would let a preempted process train on, and write into a run folder meanwhile reused
    from equiform.training.checkpointing import EquiFormCheckpoint, PreemptedExit

    callback = EquiFormCheckpoint(dirpath=str(tmp_path))
    with pytest.raises(PreemptedExit) as exited:
        callback._on_signal(signal.SIGTERM, None)
    assert exited.value.code == 143 and "before training started: nothing to save" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_sigterm_to_the_whole_process_group_with_loader_workers_still_saves_and_exits_143(workdir):
    # SLURM's scancel and Ctrl+C signal every process of the job, DataLoader workers included
    args = [*cli("2:3"), "fit", "--config", "tiny.yaml", "--data.path", "data.zarr",
            "--trainer.default_root_dir=run_group", "--checkpoint.last_every_n_train_steps=1", "--data.num_workers=2"]
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    proc = subprocess.Popen(args, cwd=workdir, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    wait_for_paused_write(proc)
    os.killpg(proc.pid, signal.SIGTERM)
    rc, err = finish(proc, timeout=120)
    assert rc == 143, err[-3000:]
    assert "killed by signal" not in err and "Traceback" not in err
    assert load(workdir / "run_group" / "checkpoints" / "last.ckpt")["global_step"] == 2
