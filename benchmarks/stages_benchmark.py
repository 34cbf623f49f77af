"""Training-step cost of each EquiForm stage at the authors' settings, on this machine.

Measures, in one process, fwd+bwd(+AdamW where the stage has weights) at batch 32:
- the geometric denoiser (paper and official variants): ms per 1024-point cloud;
- the VN encoder's frame pass (48 channels, k=10, 4 blocks, 480/240 regressor) on 256 points,
  our channels-last layout next to a straightforward (B, C, 3, N, k) layout of the same network
  with the same weights (benchmarks/naive_vn.py), and with torch.compile;
- the invariant local-aggregation encoder + state MLP (features of both observation steps);
- the equivariant contrastive stage (augmentation + second VN pass + InfoNCE);
- the DDIM head (ConditionalUnet1D [256, 512, 1024]);
- one whole EquiFormPolicy training step of zoo/stack_d1.yaml (1024-point clouds in).

Usage: python benchmarks/stages_benchmark.py [--batch 32] [--reps 5] [--no-compile]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from naive_vn import NaiveVNPointNetwork  # noqa: E402

from equiform import EquiFormPolicy  # noqa: E402
from equiform.stages import (  # noqa: E402
    ConditionalUnet1D,
    DDIMHead,
    EquivariantContrastive,
    GeometricDenoiser,
    VNCanonicalEncoder,
)
from equiform.testing import box_normalizer_samples  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def timed(fn: Callable[[], object], reps: int, warmup: int = 1) -> float:
    """Median wall time in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def train_step(module: torch.nn.Module, loss_fn: Callable[[], torch.Tensor]) -> Callable[[], None]:
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        loss_fn().backward()
        opt.step()

    return step


def scene(b: int, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return (torch.rand(b, n, 3, generator=g) - 0.5) * torch.tensor([0.6, 0.6, 0.3]) + torch.tensor([0.0, 0.0, 0.9])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args()
    torch.manual_seed(0)
    b, rows = args.batch, []

    # denoiser: both observation steps of every sample, 1024 -> 256
    clouds = scene(2 * b, 1024) + 0.005 * torch.randn(2 * b, 1024, 3)
    for variant in ("paper", "official"):
        den = GeometricDenoiser(variant=variant)
        ms = timed(lambda: den(clouds), args.reps)
        rows.append((f"denoiser ({variant}), {2 * b} clouds x 1024 pts", ms, f"{ms / (2 * b):.1f} ms per cloud"))

    # VN frame pass: ours vs naive layout, same weights
    enc = VNCanonicalEncoder()
    pts = scene(b, 256)
    centred = pts - pts.mean(1, keepdim=True)
    naive = NaiveVNPointNetwork(enc.vn)
    assert (naive(centred) - enc.vn(centred)).abs().max() < 1e-4, "naive layout disagrees with ours"
    ours_ms = timed(train_step(enc, lambda: enc.regressor(enc.vn(centred)).square().sum()), args.reps)
    naive_params = torch.nn.ModuleList([naive, enc.regressor])
    naive_ms = timed(train_step(naive_params, lambda: enc.regressor(naive(centred)).square().sum()), args.reps)
    rows.append(("VN encoder frame pass, channels-last (ours)", ours_ms, f"{naive_ms / ours_ms:.2f}x faster than naive"))
    rows.append(("VN encoder frame pass, naive (B, C, 3, N, k) layout", naive_ms, "same weights, same output"))
    if not args.no_compile:
        try:
            compiled = torch.compile(enc.vn)
            t0 = time.perf_counter()
            compiled(centred).sum().backward()
            compile_s = time.perf_counter() - t0
            comp_ms = timed(train_step(enc, lambda: enc.regressor(compiled(centred)).square().sum()), args.reps)
            rows.append(("VN encoder frame pass, channels-last + torch.compile", comp_ms,
                         f"{naive_ms / comp_ms:.2f}x faster than naive; first call {compile_s:.0f} s"))
        except Exception as err:  # a missing compiler toolchain must not hide the other figures
            rows.append(("VN encoder + torch.compile", float("nan"), f"failed: {type(err).__name__}"))

    # invariant features: both steps
    enc.build(11)
    canon = scene(b, 256).reshape(b, 1, 256, 3).expand(b, 2, 256, 3).contiguous()
    state = torch.randn(b, 2, 11)
    rows.append(("invariant point + state encoder (2 steps)",
                 timed(train_step(enc, lambda: enc.features(canon, state).square().sum()), args.reps), ""))

    # contrastive
    con = EquivariantContrastive()
    rows.append(("contrastive stage (augment + VN pass + InfoNCE)",
                 timed(train_step(enc, lambda: con.loss(enc, centred, enc.vn(centred))), args.reps),
                 "includes the reference VN pass"))

    # head
    head = DDIMHead(ConditionalUnet1D(down_dims=(256, 512, 1024)))
    head.build(10, 2 * enc.feature_dim, 16)
    cond, actions = torch.randn(b, 2 * enc.feature_dim), torch.rand(b, 16, 10) * 2 - 1
    rows.append(("DDIM head, UNet [256, 512, 1024] (66.7 M)", timed(train_step(head, lambda: head.loss(actions, cond)), args.reps), ""))

    # the whole policy
    cfg = yaml.safe_load((REPO / "zoo" / "stack_d1.yaml").read_text())["model"]
    policy = EquiFormPolicy.from_config(cfg)
    policy.fit_normalizer(box_normalizer_samples(policy, n_points=1024))
    batch = {"obs": {"point_cloud": scene(b * 2, 1024).reshape(b, 2, 1024, 3) + 0.003 * torch.randn(b, 2, 1024, 3),
                     "eef_pos": torch.rand(b, 2, 1, 3), "eef_rot": torch.eye(3).expand(b, 2, 1, 3, 3).contiguous(),
                     "gripper": torch.rand(b, 2, 1, 2) * 0.04},
             "action": torch.cat([torch.rand(b, 16, 3), torch.randn(b, 16, 6), torch.rand(b, 16, 1)], -1)}
    policy.train()
    rows.append(("whole training step, zoo/stack_d1.yaml (EquiForm full)",
                 timed(train_step(policy.stages, lambda: policy._losses(policy.stages, batch)["loss"]), max(2, args.reps // 2)), ""))

    print(f"batch {b}, torch {torch.__version__}, threads {torch.get_num_threads()}, nproc {os.cpu_count()}, "
          f"{platform.machine()}")
    print("\n| stage (fwd + bwd + AdamW) | ms | note |\n|---|---:|---|")
    for name, ms, note in rows:
        print(f"| {name} | {ms:.0f} | {note} |")


if __name__ == "__main__":
    main()
