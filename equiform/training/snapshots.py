"""EMA weight snapshots of the last K epochs: the paper's evaluation protocol after training.

The paper reports, per method, the mean success over the checkpoints of the **last 10 epochs**
(x 50 initial states x 3 training seeds). A Lightning checkpoint carries the optimizer state and the
training weights besides the EMA copy (three to four times the model); :class:`EMASnapshots` keeps
only what evaluation needs: the inference (EMA) weights and the normalizer, as the zoo's
``*.safetensors`` format (:func:`equiform.io.weights.save_weights`, nothing pickled), one file per
epoch (or every N optimizer steps), the oldest deleted beyond ``keep_last``::

    trainer:
      callbacks:
        - class_path: equiform.training.snapshots.EMASnapshots
          init_args: {keep_last: 10}

``equiform eval --checkpoint RUN_DIR`` then evaluates every snapshot of the run and reports each
and their mean (:func:`snapshot_files`).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from equiform.errors import UserInputError
from equiform.io.weights import save_weights

SNAPSHOT_DIR = "snapshots"
_NAME = re.compile(r"^epoch(\d+)-step(\d+)\.safetensors$")


def snapshot_files(directory: str | Path) -> list[Path]:
    """The snapshots in ``directory`` (a run folder or its ``snapshots/``), oldest first (by step)."""
    directory = Path(directory)
    if (directory / SNAPSHOT_DIR).is_dir():
        directory = directory / SNAPSHOT_DIR
    found = [(int(m.group(2)), p) for p in directory.glob("*.safetensors") if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


class EMASnapshots(Callback):
    """Save the policy's inference (EMA) weights every epoch (or every ``every_n_train_steps``
    optimizer steps) as ``epoch<E>-step<S>.safetensors``; keep the newest ``keep_last``.

    Args:
        keep_last: snapshots kept (the paper's protocol: 10).
        every_n_train_steps: ``None`` = one per training epoch; else one every N optimizer steps.
        dirpath: folder (default ``<trainer.default_root_dir>/snapshots``).
    """

    def __init__(self, keep_last: int = 10, every_n_train_steps: int | None = None, dirpath: str | None = None) -> None:
        if keep_last < 1:
            raise UserInputError(f"EMASnapshots keep_last must be >= 1, got {keep_last}")
        if every_n_train_steps is not None and every_n_train_steps < 1:
            raise UserInputError(f"EMASnapshots every_n_train_steps must be >= 1 (or null = every epoch), got {every_n_train_steps}")
        self.keep_last = keep_last
        self.every_n_train_steps = every_n_train_steps
        self.dirpath = dirpath

    def _folder(self, trainer: pl.Trainer) -> Path:
        return Path(self.dirpath) if self.dirpath else Path(trainer.default_root_dir) / SNAPSHOT_DIR

    def _save(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        if trainer.is_global_zero:

            folder = self._folder(trainer)
            folder.mkdir(parents=True, exist_ok=True)
            save_weights(pl_module, folder / f"epoch{trainer.current_epoch:04d}-step{trainer.global_step:07d}.safetensors")  # type: ignore[arg-type]
            for old in snapshot_files(folder)[:-self.keep_last]:
                old.unlink()
        trainer.strategy.barrier()

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        n = self.every_n_train_steps
        if n is not None and trainer.global_step > 0 and trainer.global_step % n == 0:
            self._save(trainer, pl_module)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.every_n_train_steps is None:
            self._save(trainer, pl_module)
