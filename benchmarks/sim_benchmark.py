"""Simulation throughput: env steps/s with our 4-camera depth point clouds vs robosuite's own
camera observations vs no cameras (same run, same machine), and the wall time of generating
scripted demonstrations with worker processes.

    python benchmarks/sim_benchmark.py --steps 200
    python benchmarks/sim_benchmark.py --generate 100 --workers 2
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time

import numpy as np

import equiform.sim  # noqa: F401  (selects the headless GL backend before mujoco is imported)
from equiform.sim.env import SimEnv
from equiform.sim.experts import WaypointExpert


def steps_per_second(mode: str, steps: int, task: str = "stack_d1") -> float:
    """Expert-driven steps/s. mode: ``none`` | ``pointcloud`` (ours) | ``robosuite`` (its camera obs)."""
    env = SimEnv(task, point_cloud=(mode == "pointcloud"), camera_obs=(mode == "robosuite"))
    try:
        obs = env.reset(0)
        expert = WaypointExpert(task)
        env.step(expert.act(obs))  # warm-up (JIT, GL context)
        done, seed = 0, 1
        start = time.perf_counter()
        while done < steps:
            obs = env.step(expert.act(obs))
            done += 1
            if env.success() or env.steps >= 150:
                obs, expert = env.reset(seed), WaypointExpert(task)
                seed += 1
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--generate", type=int, default=0, help="also time generating this many stack_d1 demos")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  cpu cores={os.cpu_count()}  load avg={os.getloadavg()}")
    if args.steps:
        for mode in ("none", "pointcloud", "robosuite"):
            print(f"{mode:>10}: {steps_per_second(mode, args.steps):6.1f} env steps/s (stack_d1, 4 cameras 84x84 where used)",
                  flush=True)
    if args.generate:
        from equiform.sim.generate import generate

        out = tempfile.mkdtemp()
        try:
            start = time.perf_counter()
            generate("stack_d1", args.generate, os.path.join(out, "b.zarr"), workers=args.workers, progress=False)
            wall = time.perf_counter() - start
            print(f"generate {args.generate} stack_d1 demos with {args.workers} workers: {wall:.0f} s "
                  f"({wall / args.generate:.1f} s per demo); load avg={os.getloadavg()}")
        finally:
            shutil.rmtree(out)
    np.set_printoptions()


if __name__ == "__main__":
    main()
