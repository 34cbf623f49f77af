"""The paper's (faithful) encoder next to the small one, fwd+bwd, side by side in one process.

Encoders: ``PaperVNCanonicalEncoder`` (the authors' released code, layer by layer: 57,744 + 426,720 + 645,824 +
state MLP) and ``VNCanonicalEncoder`` with its defaults (the small encoder,
``configs/encoder/vn_small.yaml``). Input: batch ``B`` (32), 2 observation steps × 256 points, a
tabletop-like cloud in metres, state of width 11 (the ``mimicgen`` schema's one arm).

Rows, each fwd+bwd (no optimizer step), timed with interleaved repeats (every row once per
round, ``--reps`` rounds) and reported as the median:

* ``frame``: VN network + regressor + Gram–Schmidt on the reference step (float64 by default,
  ``precise_frame``), backward from the rotation;
* ``features``: the invariant point encoder on both steps' canonical clouds + the state MLP;
* ``encoder``: the two chained the way the policy chains them (frame → canonical, scaled cloud →
  features), backward from the condition, so the frame gets its gradient through the cloud;
* ``pair-MLP GEMMs``: only the two ``4D × 8D`` matmuls of the aggregation encoder's per-pair
  residual MLP, fwd+bwd on the same number of rows (``B · To · N · k``): the floor that the
  faithful features cannot go under in float32 on this machine without changing the function.

Usage: python benchmarks/encoder_benchmark.py [--batch 32] [--reps 7] [--points 256] [--threads N]
Report the machine load (printed before and after) next to the figures: the CPU may be shared.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable

import torch

from equiform.model.canonical import points_to_frame
from equiform.stages.encoders import PaperVNCanonicalEncoder, VNCanonicalEncoder


def scene(b: int, to: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """Points on the faces of four random boxes on a table, ``(B, To, N, 3)`` metres."""
    sizes = torch.rand(b, 1, 4, 3, generator=generator) * torch.tensor([0.3, 0.2, 0.1]) + 0.02
    centres = (torch.rand(b, 1, 4, 3, generator=generator) - 0.5) * torch.tensor([0.5, 0.5, 0.3])
    which = torch.arange(n) % 4
    local = torch.rand(b, to, n, 3, generator=generator) - 0.5
    axis = torch.randint(0, 3, (b, to, n, 1), generator=generator)
    side = torch.randint(0, 2, (b, to, n, 1), generator=generator).float() - 0.5
    local = local.scatter(-1, axis, side)
    return local * sizes[:, :, which] + centres[:, :, which] + torch.tensor([0.0, 0.0, 0.9])


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--points", type=int, default=256)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default: torch's); on a shared, loaded machine 1 is often faster")
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    b, to, n, state_dim = args.batch, 2, args.points, 11
    gen = torch.Generator().manual_seed(0)
    points = scene(b, to, n, gen)
    state = torch.randn(b, to, state_dim, generator=gen)
    scale = 2.0  # a stand-in for the normalizer's isotropic position scale (1 / 0.5 m)

    encoders = {"faithful": PaperVNCanonicalEncoder(), "small": VNCanonicalEncoder()}
    for enc in encoders.values():
        enc.build(state_dim)

    def frame_step(enc: VNCanonicalEncoder) -> Callable[[], None]:
        def run() -> None:
            enc.zero_grad(set_to_none=True)
            f = enc.frame(points, 0)
            (f.rotation.square().sum() + f.features.square().mean()).backward()
        return run

    def feature_step(enc: VNCanonicalEncoder) -> Callable[[], None]:
        with torch.no_grad():
            f = enc.frame(points, 0)
            canon = points_to_frame(f.rotation, f.translation, points) * scale

        def run() -> None:
            enc.zero_grad(set_to_none=True)
            enc.features(canon, state).square().mean().backward()
        return run

    def encoder_step(enc: VNCanonicalEncoder) -> Callable[[], None]:
        def run() -> None:
            enc.zero_grad(set_to_none=True)
            f = enc.frame(points, 0)
            canon = points_to_frame(f.rotation, f.translation, points) * scale
            enc.features(canon, state).square().mean().backward()
        return run

    agg = encoders["faithful"].point_encoder
    rows_n = b * to * n * min(agg.k, n)
    wide, hidden = 4 * agg.dim, 8 * agg.dim
    fc1, fc2 = torch.nn.Linear(wide, hidden), torch.nn.Linear(hidden, wide)
    gemm_in = torch.randn(rows_n, wide, requires_grad=True)

    def gemm_floor() -> None:
        fc1.zero_grad(set_to_none=True)
        fc2.zero_grad(set_to_none=True)
        gemm_in.grad = None
        fc2(fc1(gemm_in)).sum().backward()

    cases: dict[tuple[str, str], Callable[[], None]] = {}
    for name, enc in encoders.items():
        cases[("frame", name)] = frame_step(enc)
        cases[("features", name)] = feature_step(enc)
        cases[("encoder", name)] = encoder_step(enc)
    cases[("pair-MLP GEMMs", "faithful")] = gemm_floor

    load_before = os.getloadavg()
    for fn in cases.values():  # warm-up round
        fn()
    times: dict[tuple[str, str], list[float]] = {key: [] for key in cases}
    for _ in range(args.reps):
        for key, fn in cases.items():
            t = time.perf_counter()
            fn()
            times[key].append((time.perf_counter() - t) * 1e3)
    load_after = os.getloadavg()

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    print(f"load average (1/5/15 min) before: {load_before[0]:.2f}/{load_before[1]:.2f}/{load_before[2]:.2f}, "
          f"after: {load_after[0]:.2f}/{load_after[1]:.2f}/{load_after[2]:.2f}")
    print(f"batch {b}, {to} obs steps x {n} points, state {state_dim}; fwd+bwd, no optimizer; "
          f"median of {args.reps} interleaved rounds")
    for name, enc in encoders.items():
        print(f"{name}: vn {count(enc.vn):,}, regressor {count(enc.regressor):,}, point encoder "
              f"{count(enc.point_encoder):,}, state MLP {count(enc.state_mlp):,} parameters")
    print()
    print("| pass | faithful (ms) | small (ms) | faithful / small |")
    print("|---|---:|---:|---:|")
    for part in ("frame", "features", "encoder"):
        a, s = statistics.median(times[(part, "faithful")]), statistics.median(times[(part, "small")])
        print(f"| {part} | {a:.0f} | {s:.0f} | {a / s:.1f} |")
    g = statistics.median(times[("pair-MLP GEMMs", "faithful")])
    flops = 3 * 2 * 2 * rows_n * wide * hidden  # fwd + 2x bwd, two matmuls, 2 flops per MAC
    print(f"| pair-MLP GEMMs only ({rows_n:,} rows, {wide}->{hidden}->{wide}) | {g:.0f} | - | "
          f"{flops / g / 1e6:.0f} GFLOP/s |")
    spread = {k: (min(v), max(v)) for k, v in times.items()}
    print()
    print("min-max (ms): " + "; ".join(f"{p}/{e} {lo:.0f}-{hi:.0f}" for (p, e), (lo, hi) in spread.items()))


if __name__ == "__main__":
    main()
