"""Simulation throughput and point-cloud agreement, all in one process on one machine.

- env steps/s of scripted-expert steps with the 4-camera point clouds from the two backends
  (``raycast``: CPU rays, no GL; ``render``: GL depth images), next to no cameras and robosuite's
  own camera observations; the modes run in alternating rounds so that load changes hit all alike;
- ``--agreement K``: Chamfer distance (metres, both directions, mean and 95th percentile) between
  the ray-cast and the rendered cloud of the same state, over K states of ``stack_d1`` and ``lift``
  along expert episodes: the in-box clouds before sampling, and the stored 1024-point clouds (next
  to the sampling floor: the rendered cloud against itself FPS-sampled from another start point);
- ``--generate N``: wall time and stored env steps/s of ``generate`` for each backend.

    python benchmarks/sim_benchmark.py --steps 200 --agreement 12
    python benchmarks/sim_benchmark.py --steps 0 --generate 5 --workers 1
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time

import numpy as np
import torch

import equiform.sim  # noqa: F401  (selects the headless GL backend before mujoco is imported)
from equiform.sim.env import SimEnv
from equiform.sim.experts import WaypointExpert
from equiform.sim.pointcloud import RayCastPointCloud, chamfer_report, crop_and_sample

MODES = ("none", "raycast", "render", "robosuite")


def _make_env(mode: str, task: str) -> SimEnv:
    if mode in ("raycast", "render"):
        return SimEnv(task, point_cloud=True, cloud_backend=mode)
    return SimEnv(task, point_cloud=False, camera_obs=(mode == "robosuite"))


def steps_per_second(mode: str, steps: int, task: str = "stack_d1", first_seed: int = 0) -> tuple[float, float]:
    """Expert-driven env steps per wall second and per CPU second of this process (all its
    threads). mode: ``none`` | ``raycast`` | ``render`` (our clouds) | ``robosuite`` (its own camera
    observations, no cloud). On a shared machine the CPU-second rate is what one idle core would
    give a single-threaded mode; GL (llvmpipe) renders with several threads, so for the rendering
    modes it is lower than the idle wall rate."""
    env = _make_env(mode, task)
    try:
        obs = env.reset(first_seed)
        expert = WaypointExpert(task)
        obs = env.step(expert.act(obs))  # warm-up (JIT, GL context)
        done, seed = 0, first_seed + 1
        start, cpu_start = time.perf_counter(), time.process_time()
        while done < steps:
            obs = env.step(expert.act(obs))
            done += 1
            if env.success() or env.steps >= 150:
                obs, expert = env.reset(seed), WaypointExpert(task)
                seed += 1
        return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu_start)
    finally:
        env.close()


def agreement(task: str, states: int, every: int = 15) -> dict[str, np.ndarray]:
    """Chamfer reports (rows of [ray->render mean, p95, render->ray mean, p95], metres) of
    ``states`` states along expert episodes of ``task`` (every ``every``-th step, seeds 0, 1, ...).

    Keys: ``raw`` (in-box points of all pixels, before padding/FPS), ``stored`` (the 1024-point
    clouds), ``floor`` (the rendered in-box cloud FPS-sampled from index 0 vs from its last
    point: how far two samplings of one surface are apart)."""
    env = SimEnv(task, point_cloud=True, cloud_backend="render")
    data = env.env.sim.data._data
    ray = RayCastPointCloud(env.env.sim.model._model, env.spec.cameras, env.cloud.box, env.cloud.size, env.cloud.num_points)
    rows: dict[str, list[list[float]]] = {"raw": [], "stored": [], "floor": []}

    def row(report: dict[str, float]) -> list[float]:
        return [report["a_to_b_mean"], report["a_to_b_p95"], report["b_to_a_mean"], report["b_to_a_p95"]]

    try:
        seed = 0
        while len(rows["raw"]) < states:
            obs, expert = env.reset(seed), WaypointExpert(task)
            for _ in range(env.max_steps):
                if env.steps % every == 0 and len(rows["raw"]) < states:
                    box = env.cloud.box
                    rendered, cast = env.cloud.raw_points(data), ray.raw_points(data)
                    rendered, cast = rendered[box.contains(rendered)], cast[box.contains(cast)]
                    rows["raw"].append(row(chamfer_report(cast, rendered)))
                    stored_r, stored_c = crop_and_sample(rendered, box, 1024), crop_and_sample(cast, box, 1024)
                    rows["stored"].append(row(chamfer_report(stored_c, stored_r)))
                    rows["floor"].append(row(chamfer_report(stored_r, crop_and_sample(rendered[::-1].copy(), box, 1024))))
                obs = env.step(expert.act(obs))
                if env.success() and expert.done:
                    break
            seed += 1
    finally:
        ray.close()
        env.close()
    return {k: np.asarray(v) for k, v in rows.items()}


def _print_agreement(states: int) -> None:
    print(f"agreement, ray-cast (collision geoms) vs rendered clouds, {states} states per task along expert "
          "episodes; mm, worst state (max over states) of each statistic:")
    print(f"{'task':>9} {'cloud':>7} | {'ray->render mean':>16} {'p95':>6} | {'render->ray mean':>16} {'p95':>6}")
    for task in ("stack_d1", "lift"):
        result = agreement(task, states)
        for key in ("raw", "stored", "floor"):
            worst = result[key].max(axis=0) * 1e3
            print(f"{task:>9} {key:>7} | {worst[0]:16.2f} {worst[1]:6.2f} | {worst[2]:16.2f} {worst[3]:6.2f}", flush=True)
    print("  raw = in-box points before FPS; stored = the 1024-point clouds; floor = rendered vs itself FPS-sampled "
          "from another start point")


def _print_steps(steps: int, rounds: int = 2) -> None:
    rates: dict[str, list[tuple[float, float]]] = {m: [] for m in MODES}
    for r in range(rounds):
        order = MODES if r % 2 == 0 else MODES[::-1]
        for mode in order:
            rates[mode].append(steps_per_second(mode, steps // rounds, first_seed=10 * r))
    print("expert steps of stack_d1 (4 cameras 84x84 where used), mean over alternating rounds:")
    for mode in MODES:
        label = {"none": "no cameras", "raycast": "ray-cast clouds", "render": "rendered clouds",
                 "robosuite": "robosuite camera obs"}[mode]
        wall, cpu = np.mean(rates[mode], axis=0)
        each = ", ".join(f"{w:.1f}" for w, _ in rates[mode])
        print(f"{label:>21}: {wall:6.1f} env steps/s wall (rounds: {each}), {cpu:6.1f} per CPU-second", flush=True)
    wall_ratio = np.mean([w for w, _ in rates["raycast"]]) / np.mean([w for w, _ in rates["render"]])
    print(f"ray-cast / rendered (wall): {wall_ratio:.2f}x; load avg={os.getloadavg()}")


def _print_generate(episodes: int, workers: int) -> None:
    from datamodules.store import ZarrEpisodeStore
    from equiform.sim.generate import generate

    for backend in ("raycast", "render"):
        out = tempfile.mkdtemp()
        try:
            path = os.path.join(out, "b.zarr")
            start = time.perf_counter()
            generate("stack_d1", episodes, path, workers=workers, progress=False, cloud_backend=backend)
            wall = time.perf_counter() - start
            steps = int(ZarrEpisodeStore(path).episode_ends[-1])
            print(f"generate {episodes} stack_d1 demos, --cloud-backend {backend}, {workers} worker(s): {wall:.1f} s, "
                  f"{steps} stored steps = {steps / wall:.1f} env steps/s (incl. env start and store writes); "
                  f"load avg={os.getloadavg()}", flush=True)
        finally:
            shutil.rmtree(out)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=200, help="expert steps per mode (split over 2 alternating rounds)")
    parser.add_argument("--agreement", type=int, default=0, help="states per task for the Chamfer agreement")
    parser.add_argument("--generate", type=int, default=0, help="also time generating this many stack_d1 demos per backend")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(1)  # what a generation worker uses
    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  cpu cores={os.cpu_count()}  load avg={os.getloadavg()}")
    if args.steps:
        _print_steps(args.steps)
    if args.agreement:
        _print_agreement(args.agreement)
    if args.generate:
        _print_generate(args.generate, args.workers)


if __name__ == "__main__":
    main()
