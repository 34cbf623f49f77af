"""OmegaConf interpolation in `equiform fit` config files (jsonargparse's omegaconf parser mode)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
LIFT = str(REPO / "zoo" / "lift.yaml")

OVERLAY = """\
seed_everything: 7
trainer:
  default_root_dir: outputs/lift-seed${seed_everything}-bs${data.batch_size}
model:
  warmup_steps: ${data.batch_size}
data:
  batch_size: 16
"""


def equiform(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    env.pop("EQUIFORM_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "equiform.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_a_config_file_interpolates_its_own_keys(tmp_path):
    (tmp_path / "overlay.yaml").write_text(OVERLAY)
    r = equiform("fit", "--config", LIFT, "--config", "overlay.yaml", "--print_config", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = yaml.safe_load(r.stdout)
    assert cfg["trainer"]["default_root_dir"] == "outputs/lift-seed7-bs16"
    assert cfg["model"]["warmup_steps"] == 16  # an int, as the key's type wants
    assert cfg["data"]["batch_size"] == 16
    assert cfg["model"]["head"]["init_args"]["num_inference_steps"] == 10  # the rest of zoo/lift.yaml stays


def test_an_unresolvable_interpolation_is_one_line_naming_the_file(tmp_path):
    (tmp_path / "bad.yaml").write_text("trainer:\n  default_root_dir: outputs/${data.no_such_key}\n")
    r = equiform("fit", "--config", LIFT, "--config", "bad.yaml", "--print_config", cwd=tmp_path)
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, r.stderr[-3000:]
    assert lines[0].startswith("equiform: fit: --config 'bad.yaml': interpolation failed: ")
    assert "data.no_such_key" in lines[0] and "Traceback" not in r.stderr
