"""The `equiform` command, run as a user runs it: in a subprocess."""

from __future__ import annotations

import pytest
import torch
import yaml
from helpers import ZOO
from helpers import run_equiform as equiform


def test_fit_fast_dev_run_with_zoo_config(workdir):
    r = equiform("fit", "--config", str(ZOO), "--config", "small.yaml", "--data.path", "data.zarr",
                 "--trainer.fast_dev_run=true", cwd=workdir)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr


def test_print_config_merges_configs_and_overrides(workdir):
    r = equiform("fit", "--config", str(ZOO), "--config", "small.yaml", "--data.batch_size", "7",
                 "--model.lr", "0.002", "--print_config", cwd=workdir)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = yaml.safe_load(r.stdout)
    assert cfg["data"]["batch_size"] == 7  # override beats both files
    assert cfg["model"]["lr"] == 0.002
    assert cfg["model"]["warmup_steps"] == 5  # second file beats the first
    assert cfg["model"]["head"]["init_args"]["noise_net"]["init_args"]["down_dims"] == [32, 64, 128]
    assert cfg["model"]["head"]["init_args"]["num_inference_steps"] == 10  # kept from the zoo file
    assert cfg["data"]["path"] == "data/stack_d1.zarr"


def test_missing_dataset_says_how_to_create_one(workdir):
    # no recipe: the zoo config would otherwise simulate 200 demonstrations
    r = equiform("fit", "--config", str(ZOO), "--config", "small.yaml", "--trainer.fast_dev_run=true",
                 "--data.recipe=null", cwd=workdir)
    assert r.returncode == 2
    assert "episode store 'data/stack_d1.zarr' does not exist" in r.stderr
    assert "EpisodeStoreWriter" in r.stderr and "--data.path" in r.stderr
    assert "equiform data generate TASK --episodes N --out PATH.zarr" in r.stderr
    assert "Traceback" not in r.stderr


def test_data_info_prints_store_summary(workdir):
    r = equiform("data", "info", "data.zarr", cwd=workdir)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout
    assert "point_cloud" in out and "robot0_eef_pos" in out
    assert "120" in out  # 4 episodes x 30 steps


@pytest.mark.slow
def test_ddp_two_cpu_processes_fit_and_resume(workdir):
    root = workdir / "ddp_run"
    common = ["fit", "--config", str(ZOO), "--config", "small.yaml", "--data.path", "data.zarr",
              "--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.strategy=ddp",
              f"--trainer.default_root_dir={root}", "--trainer.check_val_every_n_epoch=1",
              "--trainer.enable_progress_bar=false", "--trainer.max_epochs=100"]
    r = equiform(*common, "--trainer.max_steps=3", cwd=workdir, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    last = root / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 3
    r = equiform(*common, "--trainer.max_steps=5", "--ckpt_path", "last", cwd=workdir, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 5
