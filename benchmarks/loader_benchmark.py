"""Train-dataloader throughput of EpisodeDataModule on a realistic-size synthetic store.

Builds (in a temp dir, or ``--store PATH``) a zarr format-2 store, Blosc zstd clevel 3 + shuffle,
chunks of 100 steps, like DP3 writes, then measures samples/s of ``train_dataloader()`` for each
``--workers`` count, streamed from zarr and with ``in_memory=True``. Every configuration runs in a
fresh subprocess so its peak RSS (``resource.getrusage``; workers counted separately, as
``RUSAGE_CHILDREN`` = the largest finished worker) is its own.

    python benchmarks/loader_benchmark.py                     # 50 episodes x 120 steps x 1024 points
    python benchmarks/loader_benchmark.py --seconds 5 --episodes 10   # quick look

Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # the repo's packages and the synthetic-store helper


def _maxrss_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024  # Linux reports KiB


def run_one(store: str, workers: int, in_memory: bool, batch_size: int, max_batches: int, seconds: float) -> dict[str, Any]:
    """Measure one configuration in this process (called in a child process)."""
    from datamodules import EpisodeDataModule

    rss_imports = _maxrss_mib(resource.RUSAGE_SELF)  # torch + lightning + zarr, before any data
    t0 = time.perf_counter()
    dm = EpisodeDataModule(store, batch_size=batch_size, num_workers=workers, in_memory=in_memory)
    dm.setup("fit")
    setup_s = time.perf_counter() - t0

    loader = dm.train_dataloader()
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)  # worker start-up and the first batch are reported apart from the steady rate
    first_batch_s = time.perf_counter() - t0

    samples, batches = 0, 0
    t0 = time.perf_counter()
    while batches < max_batches and time.perf_counter() - t0 < seconds:
        try:
            batch = next(it)
        except StopIteration:  # next epoch (persistent workers are reused)
            it = iter(loader)
            continue
        samples += batch["action"].shape[0]
        batches += 1
    elapsed = time.perf_counter() - t0
    del it, loader  # shut the workers down so RUSAGE_CHILDREN includes them
    import gc

    gc.collect()
    return {
        "workers": workers,
        "in_memory": in_memory,
        "samples_per_s": samples / elapsed,
        "batches": batches,
        "seconds": elapsed,
        "setup_s": setup_s,
        "first_batch_s": first_batch_s,
        "train_windows": len(dm.train_dataset),
        "rss_imports_mib": rss_imports,
        "rss_main_mib": _maxrss_mib(resource.RUSAGE_SELF),
        "rss_worker_mib": _maxrss_mib(resource.RUSAGE_CHILDREN) if workers else 0.0,
    }


def build_store(path: Path, episodes: int, steps: int, points: int) -> dict[str, Any]:
    from helpers import write_synthetic_store

    from datamodules import store_info

    t0 = time.perf_counter()
    write_synthetic_store(path, n_episodes=episodes, episode_length=steps, n_points=points, zarr_format=2, seed=0)
    write_s = time.perf_counter() - t0
    info = store_info(path, stats=False)
    raw = sum(k["nbytes"] for k in info["keys"].values())
    stored = sum(k["stored_bytes"] for k in info["keys"].values())
    return {"write_s": write_s, "raw_mib": raw / 2**20, "stored_mib": stored / 2**20, "steps": info["steps"]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--steps", type=int, default=120, help="steps per episode")
    parser.add_argument("--points", type=int, default=1024, help="points per cloud (xyz+rgb)")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--modes", nargs="+", choices=["stream", "memory"], default=["stream", "memory"])
    parser.add_argument("--batches", type=int, default=300, help="stop a configuration after this many batches")
    parser.add_argument("--seconds", type=float, default=20.0, help="... or after this many seconds")
    parser.add_argument("--store", type=str, default=None, help="use (or create) this store instead of a temp one")
    parser.add_argument("--child", type=str, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.child is not None:  # one measurement, in its own process
        spec = json.loads(args.child)
        print(json.dumps(run_one(**spec)))
        return

    with tempfile.TemporaryDirectory(prefix="loader_bench_") as tmp:
        store = Path(args.store) if args.store else Path(tmp) / "bench.zarr"
        if store.exists():
            built = {"write_s": float("nan"), "raw_mib": float("nan"), "stored_mib": float("nan"), "steps": "?"}
        else:
            built = build_store(store, args.episodes, args.steps, args.points)
        rows = []
        for mode in args.modes:
            for workers in args.workers:
                spec = {
                    "store": str(store),
                    "workers": workers,
                    "in_memory": mode == "memory",
                    "batch_size": args.batch_size,
                    "max_batches": args.batches,
                    "seconds": args.seconds,
                }
                out = subprocess.run(
                    [sys.executable, __file__, "--child", json.dumps(spec)], check=True, capture_output=True, text=True
                )
                rows.append(json.loads(out.stdout.strip().splitlines()[-1]))

    print(
        f"store: {args.episodes} episodes x {args.steps} steps x {args.points} points x 6 (float32), zarr format 2, "
        f"Blosc zstd clevel 3 + shuffle, chunks of 100 steps; {built['raw_mib']:.0f} MiB raw, "
        f"{built['stored_mib']:.0f} MiB stored, written in {built['write_s']:.1f} s"
    )
    print(f"batch size {args.batch_size}; each row ran for up to {args.batches} batches or {args.seconds:.0f} s\n")
    print(
        "| source | workers | samples/s | batches | setup (s) | first batch (s) | RSS after imports (MiB) "
        "| peak RSS main (MiB) | peak RSS per worker (MiB) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        source = "in_memory" if r["in_memory"] else "zarr stream"
        worker_rss = f"{r['rss_worker_mib']:.0f}" if r["workers"] else "-"
        print(
            f"| {source} | {r['workers']} | {r['samples_per_s']:.0f} | {r['batches']} | {r['setup_s']:.1f} | "
            f"{r['first_batch_s']:.2f} | {r['rss_imports_mib']:.0f} | {r['rss_main_mib']:.0f} | {worker_rss} |"
        )


if __name__ == "__main__":
    main()
