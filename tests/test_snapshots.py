"""EMA snapshots of the last K epochs/steps (the paper's evaluation protocol) and `equiform eval`
over a run folder: each snapshot evaluated and their mean."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import write_synthetic_store

from equiform.errors import UserInputError
from equiform.io.weights import inference_tensors, read_weights
from equiform.model.policy import EquiFormPolicy
from equiform.training.snapshots import EMASnapshots, snapshot_files

REPO = Path(__file__).resolve().parents[1]
CONFIG = """\
seed_everything: 3
trainer:
  max_steps: 6
  logger: false
  enable_progress_bar: false
  enable_model_summary: false
  limit_val_batches: 0
  num_sanity_val_steps: 0
  callbacks:
    - class_path: equiform.training.snapshots.EMASnapshots
      init_args: {keep_last: 3, every_n_train_steps: 1}
model:
  encoder: {class_path: equiform.stages.VNCanonicalEncoder, init_args: {channels: 8, num_blocks: 1, frame_hidden: [16]}}
  denoiser: {class_path: equiform.stages.FarthestPointSampler, init_args: {num_points: 32}}
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      noise_net: {class_path: equiform.stages.ConditionalUnet1D, init_args: {down_dims: [8, 16]}}
      num_inference_steps: 2
  warmup_steps: 1
data:
  path: data.zarr
  batch_size: 8
  num_workers: 0
  val_ratio: 0.25
"""


def run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "equiform.cli", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("snapshots")
    write_synthetic_store(d / "data.zarr", n_episodes=4, episode_length=24, n_points=64)
    (d / "cfg.yaml").write_text(CONFIG)
    r = run("fit", "--config", "cfg.yaml", "--trainer.default_root_dir=run", cwd=d)
    assert r.returncode == 0, r.stderr[-3000:]
    return d


def test_exactly_the_last_k_snapshots_are_kept_and_the_newest_is_the_final_ema_weights(trained):
    files = snapshot_files(trained / "run")
    assert [int(f.name.split("-step")[1].removesuffix(".safetensors")) for f in files] == [4, 5, 6]
    newest, _ = read_weights(files[-1])
    final = inference_tensors(EquiFormPolicy.load_checkpoint_safely(str(trained / "run" / "checkpoints" / "last.ckpt")))
    assert newest.keys() == final.keys() and all(torch.equal(newest[k], final[k]) for k in final)
    assert files[-1].stat().st_size < (trained / "run" / "checkpoints" / "last.ckpt").stat().st_size / 2


def test_bad_settings_are_refused():
    with pytest.raises(UserInputError, match="keep_last must be >= 1"):
        EMASnapshots(keep_last=0)
    with pytest.raises(UserInputError, match="every_n_train_steps must be >= 1"):
        EMASnapshots(every_n_train_steps=0)


@pytest.mark.slow
def test_eval_of_a_run_folder_evaluates_each_snapshot_and_reports_the_mean(trained):
    r = run("eval", "--checkpoint", "run", "--task", "lift", "--episodes", "1", "--max-steps", "3", "--out", "many.json",
            cwd=trained)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((trained / "many.json").read_text())
    assert [Path(c).name for c in result["checkpoints"]] == [f.name for f in snapshot_files(trained / "run")]
    assert len(result["runs"]) == 3 and result["pooled"]["episodes"] == 3
    assert result["mean_success_rate"] == pytest.approx(sum(x["success_rate"] for x in result["runs"]) / 3)
    lo, hi = result["bootstrap95"]  # over the one shared initial state
    assert 0.0 <= lo <= result["mean_success_rate"] <= hi <= 1.0
    assert "mean success over 3 checkpoints" in r.stdout
    r = run("eval", "--checkpoint", str(trained), "--task", "lift", "--episodes", "1", cwd=trained)
    assert r.returncode == 2 and "no EMA snapshots" in r.stderr and "Traceback" not in r.stderr
