"""How many of the points a policy sees are outliers, after the partial-visibility perturbation.

``equiform experiment rigid`` applies partial visibility P per frame (``corrupt_cloud``: a third
of P cropped around a random point, a third dropped, a third replaced by points uniform in the
cloud's bounding box). This measures, on frames of a recorded store, the fraction of points
farther than ``--threshold`` from the clean cloud, in the perturbed input and after the two
samplers the zoo entries use (FPS to 256 points; the paper's geometric denoiser, k = 16, to 256):
FPS favours isolated points, so inserted outliers are over-represented in what the encoder sees.

Usage: python benchmarks/outliers_after_sampling.py --store data/stack_d1.zarr [--frames 10]
       [--partial 0 0.1 0.2] [--threshold 0.02]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from equiform.experiments import stability_methods
from equiform.geometry.neighbors import knn
from equiform.sim.evaluate import corrupt_cloud


def far_fraction(points: np.ndarray, clean: np.ndarray, threshold: float) -> float:
    """Fraction of ``points`` (M, 3) farther than ``threshold`` metres from every point of ``clean``."""
    sq_dist, _ = knn(torch.as_tensor(points[None, :, :3], dtype=torch.float64),
                     torch.as_tensor(clean[None, :, :3], dtype=torch.float64), k=1)
    return float((sq_dist > threshold**2).double().mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--frames", type=int, default=10, help="frames, evenly spaced over the store")
    parser.add_argument("--partial", type=float, nargs="+", default=[0.0, 0.1, 0.2])
    parser.add_argument("--threshold", type=float, default=0.02, help="metres from the clean cloud")
    ns = parser.parse_args()

    import zarr

    clouds = zarr.open(ns.store, mode="r")["data"]["point_cloud"]
    idx = np.linspace(0, clouds.shape[0] - 1, ns.frames).astype(int)
    methods = stability_methods(256)
    print(f"{ns.store}: {ns.frames} frames, {clouds.shape[1]} points each; "
          f"fraction of points > {ns.threshold * 1000:g} mm from the clean cloud")
    print("| P | perturbed input | FPS (256) | geometric denoiser (256) |\n|---|---|---|---|")
    for p in ns.partial:
        rows: dict[str, list[float]] = {"input": [], "fps": [], "geometric": []}
        for i in idx:
            clean = np.asarray(clouds[i], dtype=np.float32)
            seen = corrupt_cloud(clean, 0.0, p, np.random.default_rng(int(i))) if p > 0 else clean
            rows["input"].append(far_fraction(seen, clean, ns.threshold))
            rows["fps"].append(far_fraction(methods["fps"](seen), clean, ns.threshold))
            rows["geometric"].append(far_fraction(methods["geometric"](seen), clean, ns.threshold))
        print(f"| {p:g} | " + " | ".join(f"{np.mean(rows[k]):.1%}" for k in ("input", "fps", "geometric")) + " |")


if __name__ == "__main__":
    main()
