"""Every ablation overlay is a one-line swap on the task config that fits end to end."""

from __future__ import annotations

import pytest
import yaml
from helpers import ZOO, write_synthetic_store
from helpers import run_equiform as equiform

SMALL = """\
trainer:
  enable_model_summary: false
model:
  head:
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [32, 64, 128]
data:
  batch_size: 8
  num_workers: 0
  val_ratio: 0.25
  n_demo: null
"""

VARIANTS = {
    # variant: (denoiser, encoder, contrastive)
    "cp": ("FarthestPointSampler", "VNCanonicalEncoder", None),
    "geo": ("GeometricDenoiser", "VNCanonicalEncoder", None),
    "contra": ("FarthestPointSampler", "VNCanonicalEncoder", "EquivariantContrastive"),
    "full": ("GeometricDenoiser", "VNCanonicalEncoder", "EquivariantContrastive"),
    "dp3": ("FarthestPointSampler", "MLPPointEncoder", None),
}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ablation")
    write_synthetic_store(d / "data.zarr", n_episodes=4, episode_length=24, n_points=128)
    (d / "small.yaml").write_text(SMALL)
    return d


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_ablation_overlay_fits(variant, workdir):
    args = ["--config", str(ZOO), "--config", f"{ZOO.parents[1]}/configs/ablation/{variant}.yaml", "--config", "small.yaml",
            "--data.path", "data.zarr", "--model.denoiser.init_args.num_points", "64"]
    printed = equiform("fit", *args, "--print_config", cwd=workdir)
    assert printed.returncode == 0, printed.stderr[-3000:]
    model = yaml.safe_load(printed.stdout)["model"]
    denoiser, encoder, contrastive = VARIANTS[variant]
    assert model["denoiser"]["class_path"].endswith(denoiser)
    assert model["encoder"]["class_path"].endswith(encoder)
    assert (model["contrastive"] or {}).get("class_path", "").endswith(contrastive or "") and (contrastive is None) == (model["contrastive"] is None)
    r = equiform("fit", *args, "--trainer.fast_dev_run=true", cwd=workdir)
    assert r.returncode == 0, r.stderr[-3000:]
