"""The README's quick path (zoo/lift_quick.yaml) in a small form: the recipe simulates the missing
demonstrations, fit trains and checkpoints, eval rolls the checkpoint out. Real robosuite."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import REPO, run_equiform

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")

from datamodules.store import ZarrEpisodeStore  # noqa: E402

QUICK = str(REPO / "zoo" / "lift_quick.yaml")


@pytest.mark.slow  # two demonstrations, three steps and one short rollout, all in subprocesses
def test_the_quick_path_generates_fits_and_evaluates(tmp_path: Path) -> None:
    fit = run_equiform("fit", "--config", QUICK, "--data.path", "demos.zarr", "--trainer.default_root_dir", "out",
                       "--data.recipe.init_args.episodes", "2", "--data.recipe.init_args.workers", "1",
                       "--data.val_ratio", "0.0", "--trainer.max_steps", "3", "--trainer.val_check_interval", "3",
                       "--trainer.enable_progress_bar", "false", cwd=tmp_path, timeout=900)
    assert fit.returncode == 0, fit.stderr[-3000:]
    assert ZarrEpisodeStore(tmp_path / "demos.zarr").num_episodes == 2  # created by data.recipe
    ckpt = tmp_path / "out" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()

    ev = run_equiform("eval", "--checkpoint", str(ckpt), "--task", "lift", "--episodes", "1", "--max-steps", "8",
                      "--out", "eval.json", cwd=tmp_path, timeout=600)
    assert ev.returncode == 0, ev.stderr[-3000:]
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["task"] == "lift" and len(result["results"]) == 1
    assert result["results"][0]["steps"] <= 8 and 0.0 <= result["success_rate"] <= 1.0
