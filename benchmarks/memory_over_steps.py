"""Resident memory of a real training run over many steps (Lightning, the episode datamodule, the
denoiser cache, EMA, checkpoints off), sampled every ``--every`` steps from /proc/self/status.

Usage: python benchmarks/memory_over_steps.py STORE.zarr [--config paper|small] [--steps 2000]
           [--batch 32] [--every 100] [--out memory.json]
Prints the RSS samples (MB), the peak, and the spread of the samples after warm-up (the first
10 % of the steps) relative to their mean.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_step import model_config  # noqa: E402

from datamodules import EpisodeDataModule  # noqa: E402
from equiform import EquiFormPolicy  # noqa: E402
from equiform.runtime import configure_allocator  # noqa: E402


def status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        return int(next(x for x in f if x.startswith(field + ":")).split()[1]) / 1024


class RSSSampler(L.Callback):
    def __init__(self, every: int) -> None:
        self.every, self.samples = every, []  # (step, MB, seconds)
        self.start = time.perf_counter()

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        step = trainer.global_step
        if step % self.every == 0:
            self.samples.append((step, round(status_mb("VmRSS")), round(time.perf_counter() - self.start, 1)))
            print(f"step {step}: RSS {self.samples[-1][1]} MB, {self.samples[-1][2]} s", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store")
    ap.add_argument("--config", default="small", choices=["paper", "small"])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    configure_allocator()  # as `equiform fit`
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(model_config(args.config))
    sampler = RSSSampler(args.every)
    trainer = L.Trainer(accelerator="cpu", max_steps=args.steps, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, limit_val_batches=0, callbacks=[sampler])
    trainer.fit(policy, datamodule=EpisodeDataModule(args.store, batch_size=args.batch, val_ratio=0.0, num_workers=2))
    after = [mb for step, mb, _ in sampler.samples if step >= args.steps // 10]
    mean = sum(after) / len(after)
    result = {"config": args.config, "steps": args.steps, "batch": args.batch, "samples": sampler.samples,
              "peak_mb": status_mb("VmHWM"), "spread_after_warmup": (max(after) - min(after)) / mean}
    print(json.dumps(result))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
