"""What the training augmentation costs per step: inline (denoise every step) vs cached variants.

The augmentation corrupts the raw 1,024-point clouds before the denoiser, so the denoiser cache
cannot hold a fresh draw. This times, on one zoo batch's clouds (``--batch`` windows x 2
observation steps, read from a store), interleaved over ``--repeats`` rounds (median):

- ``augment``: ``CloudAugmentation.apply`` on the raw clouds (fresh draw);
- ``denoise``: the zoo's geometric denoiser (k = 16, 256 points, outlier step) on them, what the
  inline path adds to every step;
- ``pick``: choosing one of the cached variants per sample and step
  (:func:`~equiform.stages.augmentation.pick_variants`, what ``EquiFormPolicy`` does), what the
  cached path adds.

Usage: python benchmarks/augmentation_cost.py --store data/stack_d1.zarr [--batch 32] [--threads 2]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch

from equiform.stages import CloudAugmentation, GeometricDenoiser
from equiform.stages.augmentation import pick_variants


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--variants", type=int, default=4)
    ns = parser.parse_args()
    torch.set_num_threads(ns.threads)

    import zarr

    clouds = zarr.open(ns.store, mode="r")["data"]["point_cloud"]
    rows = np.linspace(0, clouds.shape[0] - 1, 2 * ns.batch).astype(int)
    raw = torch.as_tensor(np.stack([np.asarray(clouds[i], dtype=np.float32)[:, :3] for i in rows]))
    aug = CloudAugmentation(crop=0.1, dropout=0.1, outliers=0.1, jitter_std=0.003, cache_variants=ns.variants)
    denoiser = GeometricDenoiser(k=16, num_points=256, outlier_ratio=3.0, outlier_k=4)
    variants = torch.randn(ns.batch, 2, ns.variants, 256, 3)

    def augment() -> None:
        aug.apply(raw, aug.draw(raw.shape[0], raw.shape[1]))

    def denoise() -> None:
        denoiser(raw)

    def pick() -> None:
        pick_variants(variants)

    timings: dict[str, list[float]] = {"augment": [], "denoise": [], "pick": []}
    for fn in (augment, denoise, pick):
        fn()  # warm-up (numba compilation)
    for _ in range(ns.repeats):
        for name, fn in (("augment", augment), ("denoise", denoise), ("pick", pick)):
            start = time.perf_counter()
            fn()
            timings[name].append(time.perf_counter() - start)
    print(f"{raw.shape[0]} clouds of {raw.shape[1]} points (B = {ns.batch}, 2 steps), {ns.threads} thread(s), "
          f"{platform.processor() or platform.machine()}, torch {torch.__version__}; median of {ns.repeats}, interleaved")
    print("| per training step | ms |\n|---|---|")
    for name, label in (("augment", "augmentation of the raw clouds (both paths' work, inline per step)"),
                        ("denoise", "geometric denoiser + outlier step on them (inline path, per step)"),
                        ("pick", f"pick one of {ns.variants} cached variants per sample and step (cached path)")):
        print(f"| {label} | {1000 * statistics.median(timings[name]):.1f} |")


if __name__ == "__main__":
    main()
