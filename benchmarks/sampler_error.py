"""Offline action error of trained entries under sampler settings: no rollouts, minutes on a CPU.

For each zoo entry, the first ``--batches`` validation batches of its training store (the entry's
own ``data`` config: same split, same seed) are sampled with ``predict_chunk`` (EMA weights,
float64 frame, as deployed) under each sampler setting of its head, and the mean position error of
the executed steps against the demonstrations is printed (``Processor.action_position_error``, the
``val/action_position_error_m`` of training). Flow heads: Euler with 1 / 4 / 10 / 50 steps and
midpoint with 10; diffusion heads: 10 and 100 DDIM steps. A head whose error does not move with the
number of integration steps is limited by what it learned, not by its sampler.

    python benchmarks/sampler_error.py --entries stack_d1/full stack_d1/full-flow
    python benchmarks/sampler_error.py --entries stack_d1/full-flow --batches 8

The store must exist (``data.path`` of the entry's config, e.g. ``equiform data generate``); its
denoiser cache is used when present, else the denoiser runs inline.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import torch
import yaml
from train_step import cpu_model  # benchmarks/: the CPU's lscpu model name

from datamodules import EpisodeDataModule
from equiform import zoo
from equiform.io.entries import Entry


def val_batches(entry: str, policy: torch.nn.Module, batch_size: int, count: int) -> list[dict[str, Any]]:
    data = dict(yaml.safe_load((Entry.read(zoo.entry_path(entry)).path / "config.yaml").read_text())["data"])
    data.pop("recipe", None)  # the store exists: never generate it here
    data.update(num_workers=0, persistent_workers=False, batch_size=batch_size)
    dm = EpisodeDataModule(**data)
    dm.attach_denoiser(policy.stages.denoiser)
    dm.setup("fit")
    out = []
    for batch in dm.val_dataloader():
        out.append(batch)
        if len(out) >= count:
            break
    return out


def position_error_cm(policy: torch.nn.Module, batches: list[dict[str, Any]]) -> float:
    total, n = 0.0, 0
    with torch.no_grad():
        for i, batch in enumerate(batches):
            chunk = policy.predict_chunk(batch["obs"], torch.Generator().manual_seed(i))
            err = policy.processor.action_position_error(policy.executed(chunk), policy.executed(batch["action"]))
            total, n = total + float(err.sum()), n + err.numel()
    return 100.0 * total / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--entries", nargs="+", default=["stack_d1/full", "stack_d1/full-flow"])
    ap.add_argument("--batches", type=int, default=4, help="validation batches (of --batch-size windows)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# {cpu_model()}, {args.threads} threads, torch {torch.__version__}")
    print("| entry | sampler | network calls | position error (cm) | s |")
    print("|---|---|---:|---:|---:|")
    for entry in args.entries:
        policy = zoo.load(entry)
        batches = val_batches(entry, policy, args.batch_size, args.batches)
        head = policy.inference_stages.head
        if hasattr(head, "integrator"):
            settings = [("euler", 1), ("euler", 4), ("euler", 10), ("euler", 50), ("midpoint", 10)]
        else:
            settings = [("ddim", 10), ("ddim", 100)]
        windows = sum(int(b["action"].shape[0]) for b in batches)
        for kind, steps in settings:
            if kind != "ddim":
                head.integrator = kind
            head.num_inference_steps = steps
            start = time.perf_counter()
            err = position_error_cm(policy, batches)
            calls = steps * (2 if kind == "midpoint" else 1)
            print(f"| {entry} ({windows} windows) | {kind}, {steps} steps | {calls} | {err:.2f} | {time.perf_counter() - start:.0f} |")


if __name__ == "__main__":
    main()
