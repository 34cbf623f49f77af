"""Training-step and inference cost of EquiForm at the paper's settings and at the small settings.

Everything is measured side by side in one process, the configurations interleaved step by step,
so machine load affects them alike; peak RSS is measured in a fresh subprocess per configuration.

1. The whole training step (losses, backward, AdamW, EMA) of ``zoo/stack_d1.yaml`` at batch 32,
   from the straightforward computation to the optimised one, one lever at a time (cumulative):
   - straightforward: the denoiser run inline on the stored 1024-point clouds, the frame pass in
     float64, the VN nonlinearity through autograd ops, float32, multi-tensor AdamW, glibc's
     default allocator;
   - + denoiser cache: the batch carries the cached denoised clouds (``data denoise``);
   - + float32 frame while training (``precise_frame="inference"``);
   - + fused VN nonlinearity (hand-written backward);
   - + fused AdamW;
   - + bf16 aggregation encoder (``point_bf16``: bf16 autocast inside the paper encoder's
     aggregation stage only; bf16 makes the U-Net slower on CPU, and the frame stays float32).
   The allocator setting (:func:`equiform.runtime.configure_allocator`) is process-wide, so it is
   compared in fresh processes, alternately with and without it, on the optimised step.
2. The per-stage breakdown of the optimised step (fwd + bwd).
3. Peak RSS during training steps (after setup) of the straightforward and the optimised step,
   and of the optimised step with the aggregation encoder's activation checkpointing (subprocesses).
4. The same for the small config (``configs/encoder/vn_small.yaml`` + ``configs/head/unet_small.yaml``).
5. ``predict_action`` at batch 1 (10 DDIM steps), denoiser + encoder separately.
6. ``zoo``: the zoo recipe's model (``zoo/stack_d1/full/config.yaml``: small VN encoder, cached
   geometric denoiser, contrastive, DDIM, U-Net [48, 96, 192]), the whole step with the 18110a8
   computation (:func:`reference_computation`) and with today's, interleaved, then the per-stage
   breakdown of both and ``predict_action`` of the shipped ``zoo:stack_d1/full`` weights.
7. ``latency`` (not in the default set): that ``predict_action`` alone, at 1 and 2 threads, and its
   parts at one thread (denoiser, condition, sampling loop), 18110a8 vs today interleaved.

Usage: python benchmarks/train_step.py [--batch 32] [--steps 5] [--configs paper small zoo latency] [--skip-rss]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import yaml

# a sibling module: the script's folder is on sys.path
from knn_18110a8 import knn_numba_18110a8

from equiform.geometry import neighbors
from equiform.model.policy import DENOISED_KEY, EquiFormPolicy
from equiform.runtime import configure_allocator
from equiform.stages import denoisers, numba_kernels, unet, vn
from equiform.stages.encoders import LocalAggregationEncoder
from equiform.stages.heads.base import ActionHead
from equiform.testing import box_normalizer_samples

REPO = Path(__file__).resolve().parents[1]
LEVERS = ["straightforward", "+ denoiser cache", "+ float32 frame in training", "+ fused VN nonlinearity",
          "+ fused AdamW", "+ bf16 aggregation encoder"]
BF16 = 5  # the lever index of the bf16 aggregation encoder


def model_config(name: str) -> dict[str, Any]:
    """``zoo/stack_d1.yaml``'s model section, with the small encoder and U-Net for ``"small"``;
    the shipped ``stack_d1/full`` entry's model section for ``"zoo"``."""
    if name == "zoo":
        return yaml.safe_load((REPO / "zoo" / "stack_d1" / "full" / "config.yaml").read_text())["model"]
    cfg = yaml.safe_load((REPO / "zoo" / "stack_d1.yaml").read_text())["model"]
    if name == "small":
        cfg["encoder"] = {"class_path": "equiform.stages.VNCanonicalEncoder", "init_args": {"group": "SO3"}}
        cfg["head"]["init_args"]["noise_net"]["init_args"]["down_dims"] = [64, 128, 256]
    return cfg


def make_policy(name: str) -> EquiFormPolicy:
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(model_config(name))
    policy.fit_normalizer(box_normalizer_samples(policy, n_points=1024))
    return policy


def make_batch(policy: EquiFormPolicy, b: int) -> dict[str, Any]:
    """A training batch of box scenes: raw 1024-point clouds and their denoised 256-point clouds."""
    g = torch.Generator().manual_seed(0)
    scale, centre = torch.tensor([0.6, 0.6, 0.3]), torch.tensor([0.0, 0.0, 0.9])
    pc = (torch.rand(b, 2, 1024, 3, generator=g) - 0.5) * scale + centre
    pc = pc + 0.003 * torch.randn(pc.shape, generator=g)
    obs = {"point_cloud": pc, "eef_pos": torch.rand(b, 2, 1, 3, generator=g) * 0.3 + centre,
           "eef_rot": torch.eye(3).expand(b, 2, 1, 3, 3).contiguous(),
           "gripper": torch.rand(b, 2, 1, 2, generator=g) * 0.04}
    action = torch.cat([torch.rand(b, 16, 3, generator=g) * 0.3 + centre, torch.eye(3)[:2].flatten().expand(b, 16, 6),
                        torch.rand(b, 16, 1, generator=g)], -1)
    with torch.no_grad():
        denoised = policy.stages.denoiser(pc)
    return {"raw": {"obs": obs, "action": action},
            "cached": {"obs": {**{k: v for k, v in obs.items() if k != "point_cloud"}, DENOISED_KEY: denoised},
                       "action": action}}


@contextlib.contextmanager
def reference_vn_nonlinearity(on: bool) -> Iterator[None]:
    """Route every VN layer through the autograd-ops nonlinearity (the straightforward computation)."""
    fused, stacked = vn.vn_leaky_relu, vn.vn_leaky_relu_stacked
    if on:
        vn.vn_leaky_relu = vn.vn_leaky_relu_reference
        vn.vn_leaky_relu_stacked = lambda qd, s: vn.vn_leaky_relu_reference(*qd.split(qd.shape[-1] // 2, dim=-1), s)
    try:
        yield
    finally:
        vn.vn_leaky_relu, vn.vn_leaky_relu_stacked = fused, stacked


@contextlib.contextmanager
def reference_computation(on: bool = True) -> Iterator[None]:
    """The computation of main at 18110a8 (the reference of the zoo configuration): the VN
    network and the aggregation encoder layer by layer (``forward_reference``), the VN
    nonlinearity, graph layer and LayerNorm+ReLU in eager PyTorch (no numba kernels), the sweep
    kNN on every cloud size (``benchmarks/knn_18110a8.py``; farthest point sampling is today's
    numba kernel in both, 18110a8's ``fpsample`` is no longer a dependency), the eager U-Net (every convolution as ``nn.Conv1d``), the eager
    denoiser step and the FiLM condition
    recomputed at each network call. Off: today's code."""
    if not on:
        yield
        return
    saved = (vn.VNPointNetwork.forward, LocalAggregationEncoder.forward, numba_kernels.numba_installed,
             neighbors._knn_numba, unet.numba_installed, denoisers.kernel_applies, ActionHead.sampling_condition)
    vn.VNPointNetwork.forward = vn.VNPointNetwork.forward_reference  # type: ignore[method-assign]
    LocalAggregationEncoder.forward = LocalAggregationEncoder.forward_reference  # type: ignore[method-assign]
    numba_kernels.numba_installed = lambda: False  # type: ignore[assignment]
    neighbors._knn_numba = knn_numba_18110a8
    unet.numba_installed = lambda: False  # type: ignore[assignment]
    denoisers.kernel_applies = lambda points: False  # type: ignore[assignment]
    ActionHead.sampling_condition = lambda self, cond: cond  # type: ignore[method-assign]
    try:
        yield
    finally:
        (vn.VNPointNetwork.forward, LocalAggregationEncoder.forward, numba_kernels.numba_installed,
         neighbors._knn_numba, unet.numba_installed, denoisers.kernel_applies, ActionHead.sampling_condition) = saved


class ZooStep:
    """One optimised training step (cached denoiser, float32 frame, fused AdamW) of the zoo
    configuration, with the 18110a8 computation (``reference=True``) or today's."""

    def __init__(self, policy: EquiFormPolicy, batch: dict[str, Any], reference: bool) -> None:
        self.policy, self.reference, self.batch = policy, reference, batch["cached"]
        self.opt = torch.optim.AdamW(list(policy.stages.parameters()), lr=1e-5, betas=(0.95, 0.999),
                                     weight_decay=1e-6, fused=True)
        self.step_count = 0

    def loss(self) -> torch.Tensor:
        with reference_computation(self.reference):
            return self.policy._losses(self.policy.stages, self.batch)["loss"]

    def __call__(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        with reference_computation(self.reference):
            self.policy._losses(self.policy.stages, self.batch)["loss"].backward()
        self.opt.step()
        self.step_count += 1
        self.policy.update_ema(self.step_count)


class Step:
    """One training step of ``policy`` with the levers up to ``level`` (an index into LEVERS)."""

    def __init__(self, policy: EquiFormPolicy, batch: dict[str, Any], level: int) -> None:
        self.policy, self.level = policy, level
        self.batch = batch["cached"] if level >= 1 else batch["raw"]
        params = list(policy.stages.parameters())
        self.opt = torch.optim.AdamW(params, lr=1e-5, betas=(0.95, 0.999), weight_decay=1e-6,
                                     fused=True if level >= 4 else None)
        self.step_count = 0

    @contextlib.contextmanager
    def levers(self) -> Iterator[None]:
        enc = self.policy.stages.encoder
        saved = getattr(enc, "precise_frame", None)
        agg = getattr(enc, "point_encoder", None)
        if saved is not None:
            enc.precise_frame = "inference" if self.level >= 2 else "always"
        if hasattr(agg, "bf16_training"):
            agg.bf16_training = self.level >= BF16
        try:
            with reference_vn_nonlinearity(self.level < 3):
                yield
        finally:
            if saved is not None:
                enc.precise_frame = saved
            if hasattr(agg, "bf16_training"):
                agg.bf16_training = False

    def loss(self) -> torch.Tensor:
        with self.levers():
            return self.policy._losses(self.policy.stages, self.batch)["loss"]

    def __call__(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        with self.levers():
            loss = self.policy._losses(self.policy.stages, self.batch)["loss"]
            loss.backward()
        self.opt.step()
        self.step_count += 1
        self.policy.update_ema(self.step_count)


def cpu_model() -> str:
    """The CPU's model name (``lscpu``'s), or the platform's word for it."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def interleaved(fns: dict[str, Callable[[], None]], reps: int) -> dict[str, float]:
    """Median ms of each function, run round-robin ``reps`` times after one warm-up each."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def stage_breakdown(policy: EquiFormPolicy, batch: dict[str, Any], reps: int) -> dict[str, float]:
    """fwd + bwd of each stage of the optimised step (float32 frame, bf16 aggregation encoder)."""
    return interleaved(stage_fns(policy, batch), reps)


def stage_fns(policy: EquiFormPolicy, batch: dict[str, Any]) -> dict[str, Callable[[], None]]:
    """The stages of the optimised step (fwd + bwd each), as callables."""
    stages, obs = policy.stages, batch["cached"]["obs"]
    enc = stages.encoder
    points = obs[DENOISED_KEY]
    frame = enc.frame(points, 0)
    canon, state = policy.processor.model_inputs(frame.rotation.detach(), frame.translation.detach(), points, obs)
    cond = enc.features(canon, state).detach()
    target = policy.processor.action_to_model(frame.rotation.detach(), frame.translation.detach(), batch["cached"]["action"])
    centred = (points[:, 0] - frame.translation.detach().unsqueeze(1)).contiguous()
    feats = frame.features.detach()
    agg = getattr(enc, "point_encoder", None)
    opt = torch.optim.AdamW(list(stages.parameters()), lr=1e-5, fused=True)

    def frame_pass() -> None:
        f = enc.frame(points, 0)
        (f.rotation.sum() + f.translation.sum()).backward()

    def features(bf16: bool) -> Callable[[], None]:
        def run() -> None:
            if hasattr(agg, "bf16_training"):
                agg.bf16_training = bf16
            enc.features(canon, state).sum().backward()
            if hasattr(agg, "bf16_training"):
                agg.bf16_training = False
        return run

    def head() -> None:
        stages.head.loss(target, cond).backward()

    def contrastive() -> None:
        stages.contrastive.loss(enc, centred, feats).backward()

    fns: dict[str, Callable[[], None]] = {"frame pass (float32)": frame_pass}
    if hasattr(agg, "bf16_training"):
        fns["invariant features, bf16 aggregation encoder"] = features(True)
    fns["invariant features, float32"] = features(False)
    fns["action head (float32)"] = head
    if stages.contrastive is not None:
        fns["contrastive (augment + VN + InfoNCE)"] = contrastive
    for p in stages.parameters():
        p.grad = torch.zeros_like(p)
    fns["AdamW (fused)"] = opt.step
    fns["EMA update"] = lambda: policy.update_ema(100)
    return fns


def rss_run(name: str, level: int, b: int, steps: int, *, allocator: bool = True, checkpoint: int = 0) -> dict[str, Any]:
    """Run ``steps`` steps in a fresh interpreter: peak RSS during the steps (after setup), RSS
    after each step (MB), ms per step, minor page faults per step."""
    args = [sys.executable, __file__, "--rss-child", name, str(level), str(b), str(steps), str(int(allocator)), str(checkpoint)]
    out = subprocess.run(args, capture_output=True, text=True, check=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    return json.loads(out.stdout.strip().splitlines()[-1])


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        line = next(x for x in f if x.startswith(field + ":"))
    return int(line.split()[1]) / 1024


def rss_child(name: str, level: int, b: int, steps: int, allocator: bool, checkpoint: int) -> None:
    if allocator:
        configure_allocator()
    policy = make_policy(name)
    policy.train()
    agg = getattr(policy.stages.encoder, "point_encoder", None)
    if checkpoint and hasattr(agg, "checkpoint_clouds"):
        agg.checkpoint_clouds = checkpoint
    step = Step(policy, make_batch(policy, b), level)
    step()  # first step: lazily built state (AdamW moments, gradients)
    with open("/proc/self/clear_refs", "w") as f:  # reset the peak (VmHWM) to the current RSS
        f.write("5")
    after, times = [], []
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        t = time.perf_counter()
        step()
        times.append((time.perf_counter() - t) * 1e3)
        after.append(round(_status_mb("VmRSS")))
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / steps
    print(json.dumps({"peak_mb": _status_mb("VmHWM"), "after_step_mb": after, "ms": statistics.median(times),
                      "faults_per_step": faults}))


def latency(name: str, reps: int) -> dict[str, float]:
    """``predict_action`` at batch 1 (raw 1024-point clouds), and denoiser + encoder alone, ms."""
    policy = make_policy(name).eval()
    g = torch.Generator().manual_seed(1)
    pc = (torch.rand(2, 1024, 3, generator=g) - 0.5) * torch.tensor([0.6, 0.6, 0.3]) + torch.tensor([0.0, 0.0, 0.9])
    obs = {"point_cloud": pc.numpy(), "robot0_eef_pos": torch.tensor([[0.0, 0.0, 1.0]] * 2).numpy(),
           "robot0_eef_quat": torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2).numpy(),
           "robot0_gripper_qpos": torch.tensor([[0.02, -0.02]] * 2).numpy()}
    roles, _ = policy.observation_roles(obs)
    stages = policy.inference_stages

    def encode() -> None:
        with torch.no_grad():
            policy._condition(stages, roles)

    return interleaved({"predict_action (batch 1)": lambda: policy.predict_action(obs, torch.Generator().manual_seed(0)),
                        "denoiser + encoder (batch 1)": encode}, reps)


def equal_losses(policy: EquiFormPolicy, batch: dict[str, Any]) -> dict[str, float]:
    """|loss(level) - loss(straightforward)| / loss for each lever level, same seeds, same weights."""
    out = {}
    for level in range(len(LEVERS)):
        torch.manual_seed(7)
        value = float(Step(policy, batch, level).loss().detach())
        out[LEVERS[level]] = value
    ref = out[LEVERS[0]]
    return {k: abs(v - ref) / abs(ref) for k, v in out.items()}


def zoo_section(args: argparse.Namespace) -> None:
    """6. The zoo configuration: 18110a8 computation vs today's, step, stages, latency."""
    policy = make_policy("zoo")
    policy.train()
    batch = make_batch(policy, args.batch)
    steps = {"18110a8 computation": ZooStep(policy, batch, True), "today": ZooStep(policy, batch, False)}
    losses = {}
    for k, step in steps.items():
        torch.manual_seed(7)
        losses[k] = float(step.loss().detach())
    ms = interleaved(steps, args.steps)
    ref, new = ms["18110a8 computation"], ms["today"]
    print(f"## zoo config ({sum(p.numel() for p in policy.stages.parameters()) / 1e6:.1f} M parameters, "
          f"zoo/stack_d1/full/config.yaml), whole training step, batch {args.batch}\n")
    print("| computation | ms | speed-up | loss rel. diff |\n|---|---:|---:|---:|")
    for k, v in ms.items():
        print(f"| {k} | {v:.0f} | {ref / v:.2f}x | {abs(losses[k] - losses['18110a8 computation']) / abs(losses['18110a8 computation']):.1e} |")
    gflop, rates = matmul_floor(steps["today"])
    print(f"\nMatrix products of today's step (torch.utils.flop_counter over one step; the numba kernels' "
          f"arithmetic not counted): {gflop:.2f} GFLOP. Its VN shapes alone, {torch.get_num_threads()} threads: "
          + ", ".join(f"{name} {rate:.0f} GFLOP/s" for name, rate in rates.items())
          + f"; at the fastest, the products take >= {gflop / max(rates.values()) * 1e3:.0f} ms of a step.")
    fns = stage_fns(policy, batch)

    def under_reference(fn: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            with reference_computation():
                fn()
        return run

    both = {**{("18110a8", k): under_reference(f) for k, f in fns.items()}, **{("today", k): f for k, f in fns.items()}}
    stage_ms = interleaved(both, args.steps)  # type: ignore[arg-type]
    print(f"\n### zoo: per-stage breakdown (fwd + bwd), both computations interleaved\n")
    print("| stage | 18110a8 ms | today ms | speed-up |\n|---|---:|---:|---:|")
    for k in fns:
        a, b = stage_ms[("18110a8", k)], stage_ms[("today", k)]  # type: ignore[index]
        print(f"| {k} | {a:.0f} | {b:.0f} | {a / max(b, 1e-9):.2f}x |")
    del policy
    print("\n### zoo: predict_action of the shipped zoo:stack_d1/full at batch 1 (its reference observation)\n")
    print("| threads | 18110a8 ms | today ms | speed-up |\n|---:|---:|---:|---:|")
    for threads, (a, b) in shipped_latency(max(10, args.steps)).items():
        print(f"| {threads} | {a:.1f} | {b:.1f} | {a / b:.2f}x |", flush=True)


def matmul_floor(step: ZooStep) -> tuple[float, dict[str, float]]:
    """GFLOP of the matrix products (mm, addmm, bmm, convolutions, forward and backward) in one
    ``step``, and the GFLOP/s of the VN blocks' and fuse layer's product shapes at B = 32, N = 256
    run alone: the time the products need at best."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        step()
    shapes = {"(24576 x 48) @ (48 x 96)": (24576, 48, 96), "(24576 x 192) @ (192 x 96)": (24576, 192, 96),
              "(192 x 24576) @ (24576 x 96)": (192, 24576, 96), "(24576 x 96) @ (96 x 192)": (24576, 96, 192)}
    rates = {}
    for name, (m, k, n) in shapes.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        ms = interleaved({name: lambda: a @ b}, 20)[name]  # noqa: B023 (called at once)
        rates[name] = 2 * m * k * n / ms / 1e6
    return counter.get_total_flops() / 1e9, rates


def shipped_latency(reps: int) -> dict[int, tuple[float, float]]:
    """Median ``predict_action`` ms of ``zoo:stack_d1/full`` with 1 and 2 threads, 18110a8 vs today."""
    from safetensors.torch import load_file

    from equiform import zoo

    policy = zoo.load("stack_d1/full")
    stored = load_file(str(REPO / "zoo" / "stack_d1" / "full" / "reference.safetensors"))
    obs = {k.removeprefix("obs."): v for k, v in stored.items() if k.startswith("obs.")}
    before = torch.get_num_threads()
    out = {}

    def predict(reference: bool) -> Callable[[], None]:
        def run() -> None:
            with reference_computation(reference):
                policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
        return run

    for threads in (1, 2):
        torch.set_num_threads(threads)
        ms = interleaved({"ref": predict(True), "new": predict(False)}, reps)
        out[threads] = (ms["ref"], ms["new"])
    torch.set_num_threads(before)
    return out


@contextlib.contextmanager
def without_inference_kernels() -> Iterator[None]:
    """Today's code with the eager U-Net and the eager denoiser step (the batch-1 inference kernels off)."""
    saved = (unet.numba_installed, denoisers.kernel_applies)
    unet.numba_installed = lambda: False  # type: ignore[assignment]
    denoisers.kernel_applies = lambda points: False  # type: ignore[assignment]
    try:
        yield
    finally:
        unet.numba_installed, denoisers.kernel_applies = saved


LATENCY_VERSIONS = ("18110a8", "today, eager U-Net and denoiser step", "today")


def shipped_latency_parts(reps: int) -> dict[str, dict[str, float]]:
    """``predict_action`` of ``zoo:stack_d1/full`` at one thread split into its parts (median ms,
    interleaved): the denoiser, the whole condition (denoiser + frame + invariant features), the
    head's sampling loop alone, and the whole call; for the 18110a8 computation, today's without
    the inference kernels, and today's."""
    from safetensors.torch import load_file

    from equiform import zoo

    policy = zoo.load("stack_d1/full")
    stored = load_file(str(REPO / "zoo" / "stack_d1" / "full" / "reference.safetensors"))
    obs = {k.removeprefix("obs."): v for k, v in stored.items() if k.startswith("obs.")}
    roles, _ = policy.observation_roles(obs)
    stages = policy.inference_stages
    with torch.no_grad():
        cond = policy._condition(stages, roles)[0]

    def part(name: str, version: str) -> Callable[[], None]:
        def run() -> None:
            with (reference_computation(version == LATENCY_VERSIONS[0]),
                  without_inference_kernels() if version == LATENCY_VERSIONS[1] else contextlib.nullcontext(),
                  torch.no_grad()):
                if name == "denoiser":
                    policy.denoised_points(stages, roles)
                elif name == "condition (denoiser + frame + features)":
                    policy._condition(stages, roles)
                elif name == "sampling (10 U-Net calls)":
                    stages.head.sample(cond, torch.Generator().manual_seed(0))
                else:
                    policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
        return run

    names = ["denoiser", "condition (denoiser + frame + features)", "sampling (10 U-Net calls)", "predict_action"]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    ms = interleaved({(n, v): part(n, v) for n in names for v in LATENCY_VERSIONS}, reps)  # type: ignore[misc]
    torch.set_num_threads(before)
    return {n: {v: ms[(n, v)] for v in LATENCY_VERSIONS} for n in names}  # type: ignore[index]


def first_call_seconds() -> float:
    """Seconds of the first ``predict_action`` of ``zoo:stack_d1/full`` in a fresh process that
    finds numba's on-disk cache of the kernels (what every call after installation pays once)."""
    code = ("import time, torch; from safetensors.torch import load_file; from equiform import zoo; "
            "p = zoo.load('stack_d1/full'); "
            f"s = load_file({str(REPO / 'zoo' / 'stack_d1' / 'full' / 'reference.safetensors')!r}); "
            "obs = {k[4:]: v for k, v in s.items() if k.startswith('obs.')}; "
            "t = time.perf_counter(); p.predict_action(obs); a = time.perf_counter() - t; "
            "t = time.perf_counter(); p.predict_action(obs); print(a, time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    first, second = map(float, out.stdout.split())
    return first - second


def latency_section(args: argparse.Namespace) -> None:
    """7. ``latency``: ``predict_action`` of the shipped ``zoo:stack_d1/full`` only (1 and 2 threads, then its parts)."""
    reps = max(10, args.steps)
    print("### latency: predict_action of the shipped zoo:stack_d1/full at batch 1 (its reference observation)\n")
    print("| threads | 18110a8 ms | today ms | speed-up |\n|---:|---:|---:|---:|")
    for threads, (a, b) in shipped_latency(reps).items():
        print(f"| {threads} | {a:.1f} | {b:.1f} | {a / b:.2f}x |", flush=True)
    print("\n### latency: its parts at one thread, interleaved\n")
    print("| part | " + " ms | ".join(LATENCY_VERSIONS) + " ms | speed-up vs 18110a8 | vs eager U-Net and step |")
    print("|---|" + "---:|" * (len(LATENCY_VERSIONS) + 2))
    for name, ms in shipped_latency_parts(reps).items():
        a, b, c = (ms[v] for v in LATENCY_VERSIONS)
        print(f"| {name} | {a:.1f} | {b:.1f} | {c:.1f} | {a / c:.2f}x | {b / c:.2f}x |", flush=True)
    print(f"\nfirst predict_action in a fresh process, beyond the second (numba's cache loaded): {first_call_seconds():.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per configuration (median)")
    ap.add_argument("--configs", nargs="+", default=["paper", "small", "zoo"], choices=["paper", "small", "zoo", "latency"])
    ap.add_argument("--skip-rss", action="store_true")
    ap.add_argument("--rss-steps", type=int, default=6)
    ap.add_argument("--rss-child", nargs=6, help=argparse.SUPPRESS)
    ap.add_argument("--allocator-runs", type=int, default=2, help="fresh processes per allocator setting")
    args = ap.parse_args()
    if args.rss_child:
        name, level, b, steps, allocator, checkpoint = args.rss_child
        rss_child(name, int(level), int(b), int(steps), bool(int(allocator)), int(checkpoint))
        return
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, {cpu_model()}, "
          f"load average at start {os.getloadavg()[0]:.2f}, batch {args.batch}\n")
    for name in [c for c in args.configs if c not in ("zoo", "latency")]:  # 1. the levers, interleaved, all with glibc's default allocator
        policy = make_policy(name)
        policy.train()
        batch = make_batch(policy, args.batch)
        rel = equal_losses(policy, batch)
        ms = interleaved({LEVERS[i]: Step(policy, batch, i) for i in range(len(LEVERS))}, args.steps)
        out = [f"## {name} config ({sum(p.numel() for p in policy.stages.parameters()) / 1e6:.1f} M parameters), "
               f"whole training step, batch {args.batch}\n",
               "| configuration (cumulative) | ms | speed-up vs previous | vs straightforward | loss rel. diff vs straightforward |",
               "|---|---:|---:|---:|---:|"]
        prev = None
        for k, v in ms.items():
            out.append(f"| {k} | {v:.0f} | {'' if prev is None else f'{prev / v:.2f}x'} | {ms[LEVERS[0]] / v:.2f}x | {rel[k]:.1e} |")
            prev = v
        print("\n".join(out) + "\n", flush=True)
        del policy
    applied = configure_allocator()  # 2. from here on as `equiform fit` runs (process-wide, one-way)
    for name in [c for c in args.configs if c not in ("zoo", "latency")]:
        policy = make_policy(name)
        policy.train()
        batch = make_batch(policy, args.batch)
        print(f"### {name}: per-stage breakdown of the optimised step (fwd + bwd; configure_allocator() "
              f"{'applied' if applied else 'unavailable'})\n")
        print("| stage | ms |\n|---|---:|")
        for k, v in stage_breakdown(policy, batch, args.steps).items():
            print(f"| {k} | {v:.0f} |")
        del policy
        if not args.skip_rss:
            top = len(LEVERS) - 1
            print(f"\n### {name}: allocator, optimised step, fresh processes run alternately ({args.rss_steps} steps each)\n")
            print("| allocator | run | ms per step (median) | minor page faults per step |\n|---|---:|---:|---:|")
            for run in range(args.allocator_runs):
                for on in (False, True):
                    r = rss_run(name, top, args.batch, args.rss_steps, allocator=on)
                    label = "configure_allocator()" if on else "glibc default"
                    print(f"| {label} | {run + 1} | {r['ms']:.0f} | {r['faults_per_step']:.0f} |", flush=True)
            print(f"\n### {name}: resident memory during training steps ({args.rss_steps} steps after the first, fresh process)\n")
            print("| configuration | peak RSS MB | RSS after each step MB | ms per step |\n|---|---:|---|---:|")
            mem_rows = [(0, False, 0, LEVERS[0]), (top, True, 0, "all levers + configure_allocator()"),
                        (top, True, 8, "all levers + allocator + pair-stage checkpointing (8 clouds)")]
            for level, allocator, ckpt, label in mem_rows:
                r = rss_run(name, level, args.batch, args.rss_steps, allocator=allocator, checkpoint=ckpt)
                print(f"| {label} | {r['peak_mb']:.0f} | {r['after_step_mb']} | {r['ms']:.0f} |", flush=True)
        print(f"\n### {name}: inference at batch 1 (EMA weights, 10 DDIM steps, float64 frame)\n")
        print("| call | ms |\n|---|---:|")
        for k, v in latency(name, max(5, args.steps)).items():
            print(f"| {k} | {v:.1f} |")
        print(flush=True)
    if "zoo" in args.configs:  # as `equiform fit` runs: with the allocator setting
        configure_allocator()
        zoo_section(args)
    if "latency" in args.configs:
        latency_section(args)
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
