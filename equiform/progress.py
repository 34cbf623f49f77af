"""A plain progress line for training whose output is a log file, not a terminal.

Lightning's progress bars redraw one terminal line; written to a file (``nohup``, SLURM, a CI log)
they show nothing until the run ends. :class:`LogProgress` prints one line every ``every_s``
seconds of training instead, and one per validation::

    equiform fit: step 1200/4000 (30%), 0.71 s/step, ETA 33 min, train/loss 0.1234
    equiform fit: validation at step 2000: val/loss 0.0235, val/action_position_error_m 0.0109

``equiform fit`` adds it when stdout is not a terminal.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"


class LogProgress(Callback):
    """One progress line every ``every_s`` seconds of training (rate measured over that window) and
    one line of the validation metrics after each validation."""

    def __init__(self, every_s: float = 60.0) -> None:
        self.every_s = every_s
        self._mark: tuple[float, int] | None = None

    def _print(self, text: str) -> None:
        print(f"equiform fit: {text}", file=sys.stdout, flush=True)

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._mark = (time.monotonic(), trainer.global_step)
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        self._print(f"training from step {trainer.global_step}" + (f" to {total}" if total else ""))

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if self._mark is None or not trainer.is_global_zero:
            return
        now, step = time.monotonic(), trainer.global_step
        since, step0 = self._mark
        if now - since < self.every_s or step <= step0:
            return
        per_step = (now - since) / (step - step0)
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        where = f"step {step}/{total} ({step / total:.0%})" if total else f"step {step}, epoch {trainer.current_epoch}"
        eta = f", ETA {_minutes(per_step * (total - step))}" if total else ""
        loss = trainer.callback_metrics.get("train/loss")
        self._print(f"{where}, {per_step:.2f} s/step{eta}" + (f", train/loss {float(loss):.4f}" if loss is not None else ""))
        self._mark = (now, step)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        shown = ", ".join(f"{k} {float(v):.4g}" for k, v in sorted(trainer.callback_metrics.items()) if k.startswith("val/"))
        if shown:
            self._print(f"validation at step {trainer.global_step}: {shown}")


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
