"""The paper denoiser (k=16, 1024 -> 256) at batch 64: the straightforward path next to ours, one process.

Reference ("old"): brute-force torch kNN (``knn(backend="torch")``), PCA normals by batched
``torch.linalg.eigh``, pure-torch FPS. Ours ("new"): ``GeometricDenoiser(variant="paper")`` as
the library runs it (the numba kNN and FPS kernels,
closed-form normals). Prints ms per cloud for each and the max abs difference of the outputs, on
two cloud kinds: the uniform box of ``stages_benchmark.py`` and noisy object surfaces.

Usage: python benchmarks/denoiser_benchmark.py [--batch 64] [--reps 5] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from equiform.geometry.neighbors import knn
from equiform.geometry.normals import average_neighbor_normals, estimate_normals
from equiform.geometry.sampling import farthest_point_sample, gather_points
from equiform.runtime import numba_installed
from equiform.stages.denoisers import (
    GeometricDenoiser,
    _normal_projection,
    _tangent_projection,
)


def reference_paper(den: GeometricDenoiser, points: torch.Tensor) -> torch.Tensor:
    """Algorithm 1 the straightforward way (the implementation before the speed work)."""
    k, x = min(den.k, points.shape[1]), points

    def aggregated(x: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pca = estimate_normals(x, idx, method="eigh")
        return F.normalize(average_neighbor_normals(pca.normals, idx, orient=den.orient_normals), dim=-1), pca.means

    with torch.no_grad():
        for _ in range(den.iterations):
            _, idx = knn(x, x, k, backend="torch")
            normals, means = aggregated(x, idx)
            x = _normal_projection(x, normals, means, den.normal_step)
            _, idx = knn(x, x, k, backend="torch")
            normals, means = aggregated(x, idx)
            x = _tangent_projection(x, normals, means, den.tangent_step)
        return gather_points(x, farthest_point_sample(x, den.num_points, backend="torch"))


def timed(fn: Callable[[], object], reps: int) -> float:
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def clouds(kind: str, b: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    if kind == "box volume":  # stages_benchmark.py's scene
        x = (torch.rand(b, 1024, 3, generator=g) - 0.5) * torch.tensor([0.6, 0.6, 0.3]) + torch.tensor([0.0, 0.0, 0.9])
        return x + 0.005 * torch.randn(b, 1024, 3, generator=g)
    # object surfaces: points on the faces of boxes of random sizes on a table, 5 mm noise
    half = 0.02 + 0.1 * torch.rand(b, 1, 3, generator=g)
    p = (torch.rand(b, 1024, 3, generator=g) * 2 - 1) * half
    axis = torch.randint(0, 3, (b, 1024, 1), generator=g)
    side = torch.where(torch.rand(b, 1024, 1, generator=g) < 0.5, -1.0, 1.0)
    p = p.scatter(-1, axis, side * torch.gather(half.expand(-1, 1024, -1), -1, axis))
    return p + torch.tensor([0.0, 0.0, 0.9]) + 0.005 * torch.randn(b, 1024, 3, generator=g)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    den = GeometricDenoiser(variant="paper")
    print(f"batch {args.batch}, torch {torch.__version__}, threads {torch.get_num_threads()}, nproc {os.cpu_count()}, "
          f"numba kNN {numba_installed()}, load average {os.getloadavg()[0]:.2f}")
    print("\n| clouds | old ms/cloud | new ms/cloud | speed-up | max abs diff (m) | same FPS picks |\n|---|---:|---:|---:|---:|---:|")
    for kind in ("box volume", "object surfaces"):
        x = clouds(kind, args.batch)
        old_ms = timed(lambda: reference_paper(den, x), args.reps) / args.batch
        new_ms = timed(lambda: den(x), args.reps) / args.batch
        old, new = reference_paper(den, x), den(x)
        diff = float((old - new).abs().max())
        same = float(((old - new).norm(dim=-1) < 1e-5).float().mean())
        print(f"| {kind} | {old_ms:.2f} | {new_ms:.2f} | {old_ms / new_ms:.1f}x | {diff:.2e} | {100 * same:.1f}% |")


if __name__ == "__main__":
    main()
