"""Small policy configs for tests (same stages as the zoo, smaller widths)."""

from __future__ import annotations

from typing import Any


def small_model_config(num_points: int = 64, down_dims: tuple[int, ...] = (32, 64, 128), **overrides: Any) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "denoiser": {"class_path": "equiform.stages.FarthestPointSampler", "init_args": {"num_points": num_points}},
        "encoder": {"class_path": "equiform.stages.MLPPointEncoder"},
        "head": {
            "class_path": "equiform.stages.DDIMHead",
            "init_args": {
                "noise_net": {"class_path": "equiform.stages.ConditionalUnet1D", "init_args": {"down_dims": list(down_dims)}},
            },
        },
        "lr": 1e-3,
        "warmup_steps": 10,
    }
    cfg.update(overrides)
    return cfg


SMALL_YAML = """\
trainer:
  max_epochs: 1
  log_every_n_steps: 1
  enable_model_summary: false
model:
  denoiser:
    class_path: equiform.stages.FarthestPointSampler
    init_args:
      num_points: 64
  head:
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [32, 64, 128]
  warmup_steps: 5
data:
  batch_size: 16
  num_workers: 0
  n_demo: null
  val_ratio: 0.2
"""



from equiform.testing import box_normalizer_samples as box_samples  # noqa: E402, F401  (re-exported for the tests)
