"""Per-step cost of whole ``equiform fit`` runs: this checkout against another one, alternating.

Each round runs, for each checkout in turn, ``equiform fit`` for ``--short`` and for ``--long``
optimizer steps on the same store and config (fresh run folders, nothing resumed), and takes
``(wall(long) - wall(short)) / (long - short)`` as that checkout's cost per step: start-up, the
normalizer fit, the denoiser cache and the final checkpoint cancel out. The checkouts alternate
within every round, so a change in machine load falls on both.

The other checkout is imported through ``PYTHONPATH`` (same virtual environment), e.g. a
``git worktree add /tmp/ref 18110a8``.

Usage:
  python benchmarks/fit_step_time.py --store data/stack_d1_12.zarr --reference /tmp/ref \\
      [--config zoo/stack_d1/full/config.yaml] [--short 20] [--long 120] [--rounds 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def fit_seconds(checkout: Path, config: Path, store: Path, steps: int, workers: int, root: Path) -> float:
    """Wall seconds of one ``equiform fit`` of ``steps`` steps run from ``checkout``."""
    shutil.rmtree(root, ignore_errors=True)
    cmd = [sys.executable, "-c", "from equiform.cli import main; main()", "fit", "--config", str(config),
           "--data.path", str(store), "--data.n_demo", "null", "--data.recipe", "null",
           "--data.num_workers", str(workers), "--trainer.max_steps", str(steps),
           "--trainer.default_root_dir", str(root), "--trainer.enable_progress_bar", "false"]
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    start = time.perf_counter()
    out = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if out.returncode != 0:
        raise SystemExit(f"fit_step_time: equiform fit in {checkout} failed:\n{out.stderr[-3000:]}")
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--reference", type=Path, required=True, help="the other checkout (a git worktree)")
    ap.add_argument("--config", type=Path, default=REPO / "zoo" / "stack_d1" / "full" / "config.yaml")
    ap.add_argument("--short", type=int, default=20)
    ap.add_argument("--long", type=int, default=120)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="data loader workers (--data.num_workers)")
    args = ap.parse_args()
    store, config = args.store.resolve(), args.config.resolve()
    checkouts = {"reference": args.reference.resolve(), "this checkout": REPO}
    per_step: dict[str, list[float]] = {k: [] for k in checkouts}
    print(f"store {store}, config {config}, {args.long} - {args.short} steps, {args.workers} loader workers, "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, checkout in checkouts.items():
                short = fit_seconds(checkout, config, store, args.short, args.workers, Path(tmp) / "short")
                long = fit_seconds(checkout, config, store, args.long, args.workers, Path(tmp) / "long")
                ms = (long - short) / (args.long - args.short) * 1e3
                per_step[name].append(ms)
                print(f"round {r + 1}, {name}: {args.short} steps {short:.1f} s, {args.long} steps {long:.1f} s "
                      f"-> {ms:.0f} ms per step (load average {os.getloadavg()[0]:.2f})", flush=True)
    ref, new = (statistics.median(per_step[k]) for k in checkouts)
    print(f"\nmedian ms per step: reference {ref:.0f}, this checkout {new:.0f}: {ref / new:.2f}x")


if __name__ == "__main__":
    main()
