"""``predict_action`` latency at batch 1 for each action head, on this CPU.

Builds the real policy with ``EquiFormPolicy.from_config`` from the stages of ``zoo/stack_d1.yaml``
(FPS 1024 → 256 points, DP3 MLP encoder) with the head swapped per row, for the small
(``[64, 128, 256]``) and the paper-size (``[256, 512, 1024]``) noise network. Each policy's
normalizer is fitted on synthetic samples (latency does not depend on the weights' values), and
one call is ``policy.predict_action(obs)`` on a 1024-point cloud with ``n_obs_steps`` frames.

Rows are timed in interleaved rounds (round r times every configuration once) so that load from
other jobs on a shared machine spreads over all rows alike; the reported figure is the median over
rounds, after warm-up calls. Ratios between rows of one run are the meaningful numbers.

    python benchmarks/head_latency.py                 # 2 threads, 3 warm-up calls, 10 rounds
    python benchmarks/head_latency.py --rounds 5      # quick look

Prints the machine details and a markdown table.

``OMP_WAIT_POLICY`` defaults to ``PASSIVE`` here (set before torch loads OpenMP): on a CPU shared
with other jobs, OpenMP's default spin-waiting made 2-thread calls 10–50x slower than 1-thread
ones (a spinning thread waits for a descheduled partner); passive waiting removes that. Pass
``OMP_WAIT_POLICY=ACTIVE`` in the environment to measure the default on a dedicated machine.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch initializes OpenMP (see above)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from equiform import EquiFormPolicy  # noqa: E402
from equiform.testing import box_normalizer_samples  # noqa: E402

NETWORKS = {"small": [64, 128, 256], "paper": [256, 512, 1024]}


@dataclass(frozen=True)
class HeadRow:
    """One head configuration: a label, its network calls per chunk, and its config node."""

    label: str
    network_calls: int
    head: dict[str, Any]


def head_rows() -> list[HeadRow]:
    diffusion = {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "prediction_type": "sample",
                 "clip_sample": True, "loss_type": "l1"}
    rows = [
        HeadRow("DDPM, 100 steps", 100, {"class_path": "equiform.stages.DDPMHead", "init_args": dict(diffusion)}),
        HeadRow("DDIM, 10 steps", 10, {"class_path": "equiform.stages.DDIMHead",
                                      "init_args": {**diffusion, "num_inference_steps": 10}}),
    ]
    for steps in (10, 4, 1):
        rows.append(HeadRow(f"flow (Euler), {steps} step{'s' if steps > 1 else ''}", steps, {
            "class_path": "equiform.stages.FlowMatchingHead",
            "init_args": {"num_inference_steps": steps, "integrator": "euler", "clip_sample": True, "loss_type": "mse"},
        }))
    return rows


def build(zoo: dict[str, Any], row: HeadRow, down_dims: list[int]) -> EquiFormPolicy:
    """The zoo's policy with ``row``'s head on a noise network of ``down_dims``, normalizer fitted."""
    model = copy.deepcopy(zoo["model"])
    noise_net = copy.deepcopy(model["head"]["init_args"]["noise_net"])
    noise_net["init_args"]["down_dims"] = list(down_dims)
    head = copy.deepcopy(row.head)
    head["init_args"]["noise_net"] = noise_net
    model["head"] = head
    data = zoo["data"]
    model["schema"] = data["schema"]  # linked from data by the CLI
    model["window"] = {key: data[key] for key in ("horizon", "n_obs_steps", "n_action_steps")}
    policy = EquiFormPolicy.from_config(model).eval()

    # the normalizer only needs plausible ranges: a 1 m workspace, gripper openings in [0, 0.04]
    policy.fit_normalizer(box_normalizer_samples(policy, n_points=1024, centre=(0.0, 0.0, 1.0), size=1.0))
    return policy


def observation(policy: EquiFormPolicy, n_points: int) -> dict[str, np.ndarray]:
    """One unbatched observation ``(To, ...)`` under the mimicgen schema's keys."""
    rng = np.random.default_rng(0)
    to = policy.n_obs_steps
    quat = rng.normal(size=(to, 4))
    return {
        "point_cloud": np.concatenate([rng.uniform(-0.5, 0.5, (to, n_points, 3)) + [0, 0, 1.0],
                                       rng.uniform(0, 1, (to, n_points, 3))], axis=-1).astype(np.float32),
        "robot0_eef_pos": (rng.uniform(-0.5, 0.5, (to, 3)) + [0, 0, 1.0]).astype(np.float32),
        "robot0_eef_quat": (quat / np.linalg.norm(quat, axis=-1, keepdims=True)).astype(np.float32),
        "robot0_gripper_qpos": rng.uniform(0, 0.04, (to, 2)).astype(np.float32),
    }


def machine() -> str:
    def run(cmd: str) -> str:
        try:
            return subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return "?"

    model = run("lscpu | grep 'Model name'").replace("Model name:", "").strip() or "?"
    return (f"nproc = {run('nproc')}; lscpu model name: {model}; Python {platform.python_version()}, "
            f"torch {torch.__version__}, torch threads = {torch.get_num_threads()}, "
            f"OMP_WAIT_POLICY = {os.environ.get('OMP_WAIT_POLICY')}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls per configuration")
    parser.add_argument("--rounds", type=int, default=10, help="timed calls per configuration (interleaved)")
    parser.add_argument("--points", type=int, default=1024, help="points in the observed cloud")
    parser.add_argument("--networks", nargs="+", default=list(NETWORKS), choices=list(NETWORKS))
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    zoo = yaml.safe_load((ROOT / "zoo" / "stack_d1.yaml").read_text())
    configs = [(net, row) for net in args.networks for row in head_rows()]
    policies = [build(zoo, row, NETWORKS[net]) for net, row in configs]
    obs = observation(policies[0], args.points)
    params = [sum(p.numel() for p in pol.stages.head.parameters()) for pol in policies]

    load_before = os.getloadavg()
    for pol in policies:
        for _ in range(args.warmup):
            pol.predict_action(obs, generator=torch.Generator().manual_seed(0))
    # one noise-network call alone, per network size (the first policy of each size's network)
    nets = {net: next(pol for (n, _), pol in zip(configs, policies) if n == net).inference_stages.head.noise_net
            for net in args.networks}
    net_inputs = {net: (torch.randn(1, policies[0].horizon, m.action_dim), torch.zeros(1), torch.randn(1, m.cond_dim))
                  for net, m in nets.items()}
    times: list[list[float]] = [[] for _ in policies]
    net_times: dict[str, list[float]] = {net: [] for net in nets}
    with torch.no_grad():
        for net, m in nets.items():
            m(*net_inputs[net])  # warm-up
        for r in range(args.rounds):
            for i, pol in enumerate(policies):
                gen = torch.Generator().manual_seed(r)
                t0 = time.perf_counter()
                pol.predict_action(obs, generator=gen)
                times[i].append(time.perf_counter() - t0)
            for net, m in nets.items():
                t0 = time.perf_counter()
                m(*net_inputs[net])
                net_times[net].append(time.perf_counter() - t0)
    load_after = os.getloadavg()

    print(f"date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC")
    print(f"machine: {machine()}")
    print(f"load average (1 min) before/after timing: {load_before[0]:.1f} / {load_after[0]:.1f}")
    print(f"batch 1, {args.points}-point cloud, To = {policies[0].n_obs_steps}, H = {policies[0].horizon}; "
          f"{args.warmup} warm-up calls, median (min–max) of {args.rounds} interleaved rounds")
    for net in args.networks:
        print(f"noise network {net} {NETWORKS[net]}: one forward at batch 1 alone, median "
              f"{1000 * statistics.median(net_times[net]):.1f} ms")
    print()
    print("| noise network | head | network calls | latency median (ms) | min–max (ms) | latency / calls (ms) | vs DDIM 10 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for net in args.networks:
        rows = [(row, times[i], params[i]) for i, (n, row) in enumerate(configs) if n == net]
        ddim = next(statistics.median(t) for row, t, _ in rows if row.label.startswith("DDIM"))
        for row, t, n_params in rows:
            med = statistics.median(t)
            print(f"| {net} {NETWORKS[net]} ({n_params / 1e6:.1f} M) | {row.label} | {row.network_calls} | "
                  f"{1000 * med:.1f} | {1000 * min(t):.1f}–{1000 * max(t):.1f} | {1000 * med / row.network_calls:.1f} | "
                  f"{med / ddim:.2f}x |")


if __name__ == "__main__":
    main()
