"""How many of the points a policy sees are outliers, after the partial-visibility perturbation.

``equiform experiment rigid`` applies partial visibility P per frame (``corrupt_cloud``: a third
of P cropped around a random point, a third dropped, a third replaced by points uniform in the
cloud's bounding box). This measures, on frames of a recorded store, the fraction of points
farther than ``--threshold`` from the clean cloud, in the perturbed input and after the two
samplers the zoo entries use (FPS to 256 points; the paper's geometric denoiser, k = 16, to 256),
each without and with the denoisers' outlier step (``outlier_ratio``, ``outlier_k``:
:mod:`equiform.geometry.outliers`). FPS favours isolated points, so inserted outliers are
over-represented in what the encoder sees unless the step replaces them first.

It also reports the share of clean points the step replaces (points within the threshold of the
clean cloud that it calls isolated) and its cost: milliseconds per cloud, alone and as a share
of the geometric denoiser's time, on one thread and on a batch of 64 clouds.

Usage: python benchmarks/outliers_after_sampling.py --store data/stack_d1.zarr [--frames 20]
       [--partial 0 0.1 0.2] [--threshold 0.02] [--outlier-ratio 3.0] [--outlier-k 4]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from equiform.evaluation.evaluate import corrupt_cloud
from equiform.geometry.neighbors import knn
from equiform.geometry.outliers import replace_isolated
from equiform.stages import FarthestPointSampler, GeometricDenoiser


def far_mask(points: np.ndarray, clean: np.ndarray, threshold: float) -> np.ndarray:
    """Per point of ``points`` (M, 3): farther than ``threshold`` metres from every point of ``clean``."""
    sq_dist, _ = knn(torch.as_tensor(points[None, :, :3], dtype=torch.float64),
                     torch.as_tensor(clean[None, :, :3], dtype=torch.float64), k=1)
    return (sq_dist[0, :, 0] > threshold**2).numpy()


def _per_cloud_ms(fn, batch: torch.Tensor, repeats: int = 3) -> float:
    fn(batch)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn(batch)
        best = min(best, time.perf_counter() - start)
    return 1000 * best / batch.shape[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--frames", type=int, default=20, help="frames, evenly spaced over the store")
    parser.add_argument("--partial", type=float, nargs="+", default=[0.0, 0.1, 0.2])
    parser.add_argument("--threshold", type=float, default=0.02, help="metres from the clean cloud")
    parser.add_argument("--outlier-ratio", type=float, default=3.0)
    parser.add_argument("--outlier-k", type=int, default=4)
    ns = parser.parse_args()

    import zarr

    clouds = zarr.open(ns.store, mode="r")["data"]["point_cloud"]
    idx = np.linspace(0, clouds.shape[0] - 1, ns.frames).astype(int)
    step = {"outlier_ratio": ns.outlier_ratio, "outlier_k": ns.outlier_k}
    samplers = {"FPS": FarthestPointSampler(256), "FPS + step": FarthestPointSampler(256, **step),
                "geometric": GeometricDenoiser(k=16, num_points=256),
                "geometric + step": GeometricDenoiser(k=16, num_points=256, **step)}
    print(f"{ns.store}: {ns.frames} frames, {clouds.shape[1]} points each; fraction of points > "
          f"{ns.threshold * 1000:g} mm from the clean cloud (step: outlier_ratio {ns.outlier_ratio:g}, k {ns.outlier_k})")
    print("| P | perturbed input | " + " | ".join(f"{name} (256)" for name in samplers) + " | clean points replaced by the step |")
    print("|---|---|" + "---|" * len(samplers) + "---|")
    for p in ns.partial:
        rows: dict[str, list[float]] = {"input": [], **{name: [] for name in samplers}, "replaced": []}
        for i in idx:
            clean = np.asarray(clouds[i], dtype=np.float32)[:, :3]
            seen = corrupt_cloud(clean, 0.0, p, np.random.default_rng(int(i))) if p > 0 else clean
            x = torch.as_tensor(seen)[None]
            far = far_mask(seen, clean, ns.threshold)
            rows["input"].append(far.mean())
            for name, sampler in samplers.items():
                with torch.no_grad():
                    rows[name].append(far_mask(sampler(x)[0].numpy(), clean, ns.threshold).mean())
            _, replaced = replace_isolated(x, ns.outlier_k, ns.outlier_ratio)
            rows["replaced"].append((replaced[0].numpy() & ~far).mean())
        print(f"| {p:g} | " + " | ".join(f"{np.mean(v):.1%}" for v in rows.values()) + " |")

    batch = torch.as_tensor(np.stack([np.asarray(clouds[i], dtype=np.float32)[:, :3] for i in np.resize(idx, 64)]))
    torch.set_num_threads(1)
    step_ms = _per_cloud_ms(lambda b: replace_isolated(b, ns.outlier_k, ns.outlier_ratio), batch)
    geo_ms = _per_cloud_ms(samplers["geometric"], batch)
    print(f"\ncost, one thread, a batch of 64 clouds of {batch.shape[1]} points ({platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}): outlier step {step_ms:.2f} ms per cloud, geometric denoiser {geo_ms:.2f} ms per cloud "
          f"(the step adds {step_ms / geo_ms:.0%})")


if __name__ == "__main__":
    main()
