"""kNN and farthest point sampling on CPU: today's compiled search next to main at 18110a8's
(``benchmarks/knn_18110a8.py``), interleaved in one process, at the sizes the project runs.

Clouds: the denoiser's input at inference (2 clouds of 1,024 points, k = 16; a Stack D1 store's
frames when ``--store`` is given, else noisy box surfaces), the VN encoder's in training (32 x 256,
k = 10), and single flat scenes of 8,192 and 32,768 points. Every row checks that both searches
return the same indices. FPS: today's numba kernel next to the torch loop (the reference of its
indices). Prints Markdown tables of median milliseconds.

Usage: python benchmarks/knn_benchmark.py [--threads 1 2] [--reps 20] [--store data/stack_d1.zarr]
"""

from __future__ import annotations

import argparse
import os

import torch

# sibling modules: the script's folder is on sys.path
from knn_18110a8 import knn_numba_18110a8
from train_step import interleaved

from equiform.geometry import neighbors
from equiform.geometry.sampling import farthest_point_sample
from equiform.runtime import cpu_model


def surfaces(b: int, n: int, g: torch.Generator) -> torch.Tensor:
    """Points on the faces of a box of random size on a table, 2 mm noise: ``(b, n, 3)``."""
    half = 0.03 + 0.08 * torch.rand(b, 1, 3, generator=g)
    p = (torch.rand(b, n, 3, generator=g) * 2 - 1) * half
    axis = torch.randint(0, 3, (b, n, 1), generator=g)
    sign = torch.randint(0, 2, (b, n, 1), generator=g) * 2 - 1
    p = torch.where(torch.arange(3) == axis, sign * half, p)
    table = torch.rand(b, n, 3, generator=g) * torch.tensor([0.6, 0.6, 0.0]) - torch.tensor([0.3, 0.3, 0.0])
    cloud = torch.where(torch.rand(b, n, 1, generator=g) < 0.5, p + torch.tensor([0.0, 0.0, 0.1]), table)
    return cloud + 0.002 * torch.randn(b, n, 3, generator=g)


def clouds(store: str | None) -> list[tuple[str, torch.Tensor, int]]:
    g = torch.Generator().manual_seed(0)
    if store:
        import zarr

        frames = zarr.open(store, mode="r")["data/point_cloud"]
        scene = torch.from_numpy(frames[100:102][..., :3].copy()).float()
        picks = [torch.from_numpy(frames[i][..., :3].copy()).float() for i in range(0, 3200, 100)]
        small = torch.stack([f[torch.randperm(f.shape[0], generator=g)[:256]] for f in picks])
        where = f"frames of {store}"
    else:
        scene, small = surfaces(2, 1024, g), surfaces(32, 256, g)
        where = "box surfaces on a table"
    flat = torch.rand(1, 32768, 3, generator=g) * torch.tensor([0.8, 0.8, 0.02])
    return [(f"2 x 1,024, k = 16 (denoiser at inference; {where})", scene, 16),
            (f"32 x 256, k = 10 (VN encoder in training; {where})", small, 10),
            ("1 x 8,192, k = 16 (flat scene)", flat[:, :8192].contiguous(), 16),
            ("1 x 32,768, k = 16 (flat scene)", flat, 16)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--store", default=None, help="a Stack D1 store whose frames are the clouds (default: synthetic)")
    args = ap.parse_args()
    print(f"{cpu_model()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"load average {os.getloadavg()[0]:.2f} at the start\n")
    cases = clouds(args.store)
    print("| clouds | threads | 18110a8 ms | today ms | speed-up | same indices |\n|---|---:|---:|---:|---:|---|")
    for name, x, k in cases:
        reps = max(3, args.reps // 5) if x.shape[1] > 10000 else args.reps
        same = torch.equal(knn_numba_18110a8(x, x, k)[1], neighbors.knn(x, x, k)[1])
        for threads in args.threads:
            torch.set_num_threads(threads)
            ms = interleaved({"old": lambda: knn_numba_18110a8(x, x, k), "new": lambda: neighbors.knn(x, x, k)}, reps)  # noqa: B023
            print(f"| {name} | {threads} | {ms['old']:.2f} | {ms['new']:.2f} | {ms['old'] / ms['new']:.2f}x | {same} |", flush=True)
    print("\n| FPS | threads | torch loop ms | numba ms | speed-up | same indices |\n|---|---:|---:|---:|---:|---|")
    for name, x, m in (("2 x 1,024 -> 256 (denoiser)", cases[0][1], 256), ("32 x 256 -> 64 (aggregation encoder)", cases[1][1], 64)):
        same = torch.equal(farthest_point_sample(x, m, backend="torch"), farthest_point_sample(x, m, backend="numba"))
        for threads in args.threads:
            torch.set_num_threads(threads)
            ms = interleaved({"torch": lambda: farthest_point_sample(x, m, backend="torch"),  # noqa: B023
                            "numba": lambda: farthest_point_sample(x, m, backend="numba")}, args.reps)  # noqa: B023
            print(f"| {name} | {threads} | {ms['torch']:.2f} | {ms['numba']:.2f} | {ms['torch'] / ms['numba']:.1f}x | {same} |", flush=True)


if __name__ == "__main__":
    main()
