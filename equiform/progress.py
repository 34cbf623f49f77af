"""Progress lines of ``equiform fit`` that a log file shows, and the long-run estimate.

Lightning's progress bars redraw one terminal line; written to a file (``nohup``, SLURM, a CI log)
they show nothing until the run ends. :class:`LogProgress` prints one line every ``every_s``
seconds of training instead, and one per validation::

    equiform fit: step 1200/4000 (30%), 0.71 s/step, ETA 33 min, train/loss 0.1234
    equiform fit: validation at step 2000: val/loss 0.0235, val/action_position_error_m 0.0109

``equiform fit`` adds it when stdout is not a terminal. :class:`FitEstimate`, added to every fit,
prints one line early in a run whose measured rate puts it far beyond an hour::

    equiform fit: 8000 steps at 0.72 s/step (measured over steps 6-20) = about 1.6 h on this machine (2 CPU cores, no GPU)
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import deque
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"


def _duration(seconds: float) -> str:
    """``"1.6 h"``, ``"3.2 days"`` (from two days on); minutes below an hour."""
    hours = seconds / 3600
    if hours >= 48:
        return f"{hours / 24:.1f} days"
    return f"{hours:.1f} h" if hours >= 1 else _minutes(seconds)


def _print(text: str) -> None:
    print(f"equiform fit: {text}", file=sys.stdout, flush=True)


def total_steps(trainer: pl.Trainer) -> int | None:
    """The optimizer step a fit ends at: ``max_steps``, else ``max_epochs`` x steps per epoch
    (Lightning's ``estimated_stepping_batches``: gradient accumulation and devices included);
    ``None`` when it is unbounded or cannot be estimated."""
    if trainer.max_steps and trainer.max_steps > 0:
        return int(trainer.max_steps)
    try:
        estimate = trainer.estimated_stepping_batches
    except Exception:  # e.g. a per-epoch gradient accumulation schedule: no single number
        return None
    return int(estimate) if isinstance(estimate, (int, float)) and math.isfinite(estimate) and estimate > 0 else None


def machine_words(trainer: pl.Trainer) -> str:
    """``"2 CPU cores, no GPU"`` or ``"1 GPU (NVIDIA H100 80GB HBM3)"``: what the rate was measured on."""
    accelerator = type(getattr(trainer, "accelerator", None)).__name__
    devices = int(getattr(trainer, "num_devices", 1) or 1)
    if accelerator == "CUDAAccelerator":
        import torch  # deferred: keeps `equiform --help` and `zoo list` free of torch

        name = torch.cuda.get_device_name(trainer.strategy.root_device)
        return f"{devices} GPU{'s' if devices > 1 else ''} ({name})"
    if accelerator not in ("CPUAccelerator", "NoneType"):
        return f"{devices} x {accelerator.removesuffix('Accelerator')}"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cores} CPU cores, no GPU"


class LogProgress(Callback):
    """One progress line every ``every_s`` seconds of training and one line of the validation
    metrics after each validation.

    The rate (s/step) is measured over the last ``window_s`` seconds of training, from the end of
    this run's first step on: the start-up before it (first batch, worker processes, compilation)
    and the early steps of a long run do not weigh on it; validations inside the window count, as
    they recur. The ETA is that rate times the steps left to :func:`total_steps`.
    """

    def __init__(self, every_s: float = 60.0, window_s: float = 300.0) -> None:
        self.every_s = every_s
        self.window_s = window_s
        self._samples: deque[tuple[float, int]] = deque()  # (time, global step) of the recent steps
        self._last_line: float | None = None
        self._total: int | None = None

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._samples.clear()
        self._last_line = None
        self._total = total_steps(trainer)
        if trainer.is_global_zero:
            _print(f"training from step {trainer.global_step}" + (f" to {self._total}" if self._total else ""))

    def _rate(self, now: float, step: int) -> float | None:
        """Seconds per step over the recent window (``None`` before a second sample)."""
        self._samples.append((now, step))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window_s:
            self._samples.popleft()  # the oldest sample kept is the last one at least window_s old
        since, step0 = self._samples[0]
        return (now - since) / (step - step0) if step > step0 else None

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if not trainer.is_global_zero:
            return
        now, step = time.monotonic(), trainer.global_step
        per_step = self._rate(now, step)
        if self._last_line is None:  # the end of this run's first step: the window and the interval start here
            self._last_line = now
            return
        if now - self._last_line < self.every_s or per_step is None:
            return
        total = self._total
        where = f"step {step}/{total} ({step / total:.0%})" if total else f"step {step}, epoch {trainer.current_epoch}"
        eta = f", ETA {_minutes(per_step * max(total - step, 0))}" if total else ""
        loss = trainer.callback_metrics.get("train/loss")
        _print(f"{where}, {per_step:.2f} s/step{eta}" + (f", train/loss {float(loss):.4f}" if loss is not None else ""))
        self._last_line = now

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        shown = ", ".join(f"{k} {float(v):.4g}" for k, v in sorted(trainer.callback_metrics.items()) if k.startswith("val/"))
        if shown:
            _print(f"validation at step {trainer.global_step}: {shown}")


class FitEstimate(Callback):
    """One line, early in a fit, when the run will take longer than ``threshold_s`` at the measured rate.

    The first ``warmup_steps`` steps of the run (first batches, compilation, allocator warm-up) are
    not measured; the rate is that of the next ``measure_steps`` steps, and the estimate is that
    rate times the steps of this run (from its first step to :func:`total_steps`). Runs on every
    fit, terminal or log file; nothing is printed for a shorter run or an unbounded one.
    """

    def __init__(self, warmup_steps: int = 5, measure_steps: int = 15, threshold_s: float = 3600.0) -> None:
        if warmup_steps < 0 or measure_steps < 1:
            raise ValueError(f"warmup_steps must be >= 0 and measure_steps >= 1, got {warmup_steps}, {measure_steps}")
        self.warmup_steps = warmup_steps
        self.measure_steps = measure_steps
        self.threshold_s = threshold_s
        self._first_step = 0
        self._mark: tuple[float, int] | None = None  # (time, step) at the end of the warm-up
        self._finished = True

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._first_step = trainer.global_step
        self._mark = None
        self._finished = not trainer.is_global_zero

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if self._finished:
            return
        step = trainer.global_step
        if self._mark is None:
            if step - self._first_step >= self.warmup_steps:
                self._mark = (time.monotonic(), step)
            return
        since, step0 = self._mark
        if step - step0 < self.measure_steps:
            return
        self._finished = True
        per_step = (time.monotonic() - since) / (step - step0)
        total = total_steps(trainer)
        if total is None:
            return
        steps = total - self._first_step
        estimate = steps * per_step
        if estimate > self.threshold_s:
            _print(f"{steps} steps at {per_step:.2f} s/step (measured over steps {step0 + 1}-{step}) = about "
                   f"{_duration(estimate)} on this machine ({machine_words(trainer)})")


class PlainProgress:
    """The same idea outside Lightning (evaluation, generation, conversion): ``update(done)`` prints
    ``"<label>: 12/50 (24%), 1.9 s each, ETA 1 min, <info>"`` at most every ``every_s`` seconds, and
    at the end, when ``enabled`` (default: stdout is not a terminal, where the rich bar is blind)."""

    def __init__(self, label: str, total: int, every_s: float = 60.0, enabled: bool | None = None) -> None:
        self.label, self.total, self.every_s = label, total, every_s
        self.enabled = (not sys.stdout.isatty()) if enabled is None else enabled
        self._start = self._last = time.monotonic()
        self._start_done: int | None = None

    def update(self, done: int, info: str = "") -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if self._start_done is None:  # a resumed job: count the rate from what this process did
            self._start_done = max(done - 1, 0)
        if now - self._last < self.every_s and done < self.total:
            return
        self._last = now
        made = done - self._start_done
        each = (now - self._start) / made if made > 0 else None
        eta = f", ETA {_minutes(each * (self.total - done))}" if each is not None and done < self.total else ""
        rate = f", {each:.1f} s each" if each is not None else ""
        print(f"{self.label}: {done}/{self.total} ({done / max(self.total, 1):.0%}){rate}{eta}" + (f", {info}" if info else ""),
              file=sys.stdout, flush=True)
