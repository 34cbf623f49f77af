"""Checkpoints that survive kills, preemption that saves, and the RNG state for exact resume.

* :class:`AtomicCheckpointIO`: every local checkpoint goes through the package's one atomic write
  (:func:`equiform.io.atomic.write_atomically`): a kill at any moment leaves either the old or the
  new file, never a partial one; a failed write (disk full) removes its temp file.
* :class:`EquiFormCheckpoint`: Lightning's ``ModelCheckpoint`` plus an atomic ``save_last="link"``,
  a guaranteed save of the final step, and preemption: on SIGTERM or SIGINT it finishes the current
  training step, saves a resumable ``last.ckpt`` and exits with status ``128 + signal`` (143 for
  SIGTERM, 130 for SIGINT). A second SIGINT aborts at once.
* the RNG states a checkpoint stores for an exact resume: :mod:`equiform.rng`.
* :func:`resolve_ckpt_path`: ``--ckpt_path last`` refuses when there is nothing to resume;
  ``--ckpt_path auto`` resumes when a ``last.ckpt`` exists and starts fresh otherwise.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException

from equiform.errors import CheckpointError, UserInputError
from equiform.io.atomic import WriteError, temp_path_for, write_atomically


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` whose local writes go through :func:`write_atomically`.

    Lightning's default writes to a temp file in the system temp dir and then *copies* it over the
    target when that is on another filesystem; a kill during the copy leaves a truncated target.
    Remote paths (``s3://`` ...) keep Lightning's fsspec transaction.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        if storage_options is not None or not _is_local_path(path):
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        try:
            write_atomically(path, lambda f: torch.save(checkpoint, f))
        except WriteError as err:
            raise CheckpointError(
                f"could not write checkpoint {str(path)!r}: {err.__cause__ or err}; nothing was written and the "
                f"previous checkpoint (if any) is unchanged; fix it and resume with `--ckpt_path last`"
            ) from err


def _is_local_path(path: Any) -> bool:
    """A plain or ``file://`` path (remote URLs such as ``s3://`` go to Lightning's own writer)."""
    text = str(path)
    return "://" not in text or text.startswith("file://")


# ---------------------------------------------------------------------------------------- RNG


# ------------------------------------------------------------------------------ --ckpt_path
_LIGHTNING_CKPT_NAMES = ("best", "hpc", "registry")  # --ckpt_path values Lightning resolves itself


def resolve_ckpt_path(ckpt_path: str | None, checkpoint_dir: str | os.PathLike[str]) -> str | None:
    """``"last"``: refuse when ``checkpoint_dir`` has no ``last*.ckpt``; ``"auto"``: ``"last"`` if it
    has one, else ``None`` (start from scratch); a local file path that does not exist: refused in
    one line; anything else (a file, Lightning's ``"best"``/``"hpc"``/``"registry"``, a URL) is
    returned unchanged."""
    if ckpt_path is not None and ckpt_path not in ("last", "auto", *_LIGHTNING_CKPT_NAMES) and "://" not in ckpt_path:
        if not Path(ckpt_path).is_file():
            raise UserInputError(f"--ckpt_path {ckpt_path!r}: no such checkpoint file; pass an existing .ckpt, "
                                 f"`last` (this run's last.ckpt) or `auto` (resume if there is one)")
    if ckpt_path not in ("last", "auto"):
        return ckpt_path
    directory = Path(checkpoint_dir)
    found = sorted(p.name for p in directory.glob("last*.ckpt")) if directory.is_dir() else []
    if found:
        return "last"
    if ckpt_path == "auto":
        print(f"equiform: --ckpt_path auto: no last.ckpt in {str(directory)!r}; training from scratch", file=sys.stderr)
        return None
    raise UserInputError(
        f"--ckpt_path last: no checkpoint to resume in {str(directory)!r} (no last*.ckpt); check "
        f"--trainer.default_root_dir (checkpoints go to <default_root_dir>/checkpoints), or pass "
        f"--ckpt_path auto to resume when a checkpoint exists and start from scratch otherwise"
    )


def newest_last_checkpoint(checkpoint_dir: str | os.PathLike[str]) -> Path | None:
    """The run's resume point: the newest ``last*.ckpt`` in ``checkpoint_dir`` by modification time
    (Lightning's rule for ``--ckpt_path last``; a folder written before :class:`EquiFormCheckpoint`
    kept one ``last.ckpt`` may also hold ``last-v1.ckpt``), or ``None``."""
    directory = Path(checkpoint_dir)
    found = list(directory.glob("last*.ckpt")) if directory.is_dir() else []
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


# ------------------------------------------------------------------------------- callback
class PreemptedExit(SystemExit):
    """Raised after the preemption checkpoint is written; exit status ``128 + signal``."""


_SIGNAL_NAMES = {signal.SIGTERM: "SIGTERM", signal.SIGINT: "SIGINT"}


class EquiFormCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` (same arguments) that also handles preemption and the final step.

    * ``last.ckpt`` also every ``last_every_n_train_steps`` optimizer steps and every
      ``last_every_minutes`` of training (``None``/0 = off), on top of Lightning's triggers (which
      are mutually exclusive and govern the kept ``epoch*-step*.ckpt`` files), so a killed run
      loses at most that much.
    * SIGTERM / SIGINT during ``fit``'s setup (before the first step; e.g. while the denoiser
      cache fills) exit at once with status 143 / 130: there is nothing to save.
    * SIGTERM / SIGINT during ``fit``'s training: the current training step finishes, ``last.ckpt`` is saved
      (mid-epoch, resumable exactly with ``--ckpt_path last``) and the process exits with status
      143 (SIGTERM) or 130 (SIGINT). A second SIGINT raises ``KeyboardInterrupt`` at once.
    * The final training step is always saved as ``last.ckpt`` (Lightning skips it when an earlier
      step or time checkpoint was written and no validation ran after it).
    * ``save_last="link"`` replaces the link atomically (symlink to a temp name, then rename).
    * The run folder has one resume point, ``last.ckpt``, overwritten by every save: Lightning
      writes ``last-v1.ckpt`` beside a ``last.ckpt`` this callback's restored state does not name
      (a moved run folder, or a resumed run whose callback state did not match), leaving the stale
      one under the name every reader of the folder expects.
    """

    def __init__(self, *args: Any, last_every_n_train_steps: int | None = None, last_every_minutes: float | None = 10.0,
                 handle_signals: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if last_every_n_train_steps is not None and last_every_n_train_steps < 0:
            raise UserInputError(f"--checkpoint.last_every_n_train_steps must be >= 0 (0 or null = off), got "
                                 f"{last_every_n_train_steps}")
        if last_every_minutes is not None and last_every_minutes < 0:
            raise UserInputError(f"--checkpoint.last_every_minutes must be >= 0 (0 or null = off), got {last_every_minutes}")
        self.last_every_n_train_steps = last_every_n_train_steps or 0
        self.last_every_minutes = last_every_minutes or 0.0
        self.handle_signals = handle_signals
        self._last_saved_at = time.monotonic()
        self.stop_signal: int | None = None
        self._training = False  # between on_train_start and teardown: a signal waits for the step to end
        self._previous_handlers: dict[int, Any] = {}

    # -- signals --------------------------------------------------------------------------
    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        name = _SIGNAL_NAMES.get(signum, str(signum))
        if not self._training:
            # setup (e.g. filling the denoiser cache, which resumes chunk by chunk) has nothing to
            # save: exit now, not after the first training step into a run that may be gone
            print(f"equiform: received {name} before training started: nothing to save, exiting with status "
                  f"{128 + signum}", file=sys.stderr, flush=True)
            raise PreemptedExit(128 + signum)
        if self.stop_signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl+C: the user does not want to wait
        if self.stop_signal is None:
            self.stop_signal = signum
            print(f"equiform: received {name}: finishing the current training step, saving last.ckpt, then exiting "
                  f"with status {128 + signum}", file=sys.stderr, flush=True)

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        self.stop_signal = None
        self._training = False
        if stage != "fit" or not self.handle_signals:
            return

        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be installed from the main thread
        # installed before Lightning's own SIGTERM handler, which calls this one too
        for signum in (signal.SIGTERM, signal.SIGINT):
            self._previous_handlers[signum] = signal.getsignal(signum)
            signal.signal(signum, self._on_signal)

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._previous_handlers = {}
        super().teardown(trainer, pl_module, stage)

    def _stop_requested(self, trainer: pl.Trainer) -> bool:
        local = self.stop_signal is not None or trainer.received_sigterm
        if trainer.world_size > 1:  # every rank must stop at the same step
            return bool(trainer.strategy.reduce_boolean_decision(local, all=False))
        return local

    def _save_for_resume(self, trainer: pl.Trainer) -> None:
        if self._last_global_step_saved == trainer.global_step:
            return  # this step is on disk already (a step/time checkpoint just ran)
        if self.save_last:
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
        else:
            assert self.dirpath is not None
            trainer.save_checkpoint(os.path.join(self.dirpath, self.CHECKPOINT_NAME_LAST + self.FILE_EXTENSION))

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_train_start(trainer, pl_module)
        self._last_saved_at = time.monotonic()
        self._training = True

    def _periodic_save_due(self, trainer: pl.Trainer) -> bool:
        n = self.last_every_n_train_steps
        due = n > 0 and trainer.global_step % n == 0
        if self.last_every_minutes > 0:
            late = time.monotonic() - self._last_saved_at >= 60.0 * self.last_every_minutes
            due = due or bool(trainer.strategy.broadcast(late))  # rank 0's clock decides for all ranks
        return due

    @staticmethod
    def _validation_follows(trainer: pl.Trainer) -> bool:
        """Whether the epoch-end validation runs right after this (last) batch."""
        if not trainer.fit_loop.epoch_loop.batch_progress.is_last_batch or not trainer.enable_validation:
            return False
        n = trainer.num_val_batches
        n = sum(n) if isinstance(n, list) else n
        every = trainer.check_val_every_n_epoch
        return bool(n) and (every is None or (trainer.current_epoch + 1) % every == 0)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        stop = self._stop_requested(trainer)
        if self._last_global_step_saved == trainer.global_step:
            self._last_saved_at = time.monotonic()
            due = False
        else:
            due = stop or (not self._should_skip_saving_checkpoint(trainer) and self._periodic_save_due(trainer))
        if (due or stop) and self._validation_follows(trainer):
            # A resume from before the epoch-end validation would skip it (Lightning), and with it
            # the RNG draws it makes: save after it instead (on_validation_end).
            self._save_after_validation = True
            return
        if due:
            self._save_for_resume(trainer)
            self._last_saved_at = time.monotonic()
        if stop or self._stop_requested(trainer):  # again: the signal may have come during that save
            self._exit_preempted(trainer)

    _save_after_validation = False

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        if not self._save_after_validation or trainer.sanity_checking:
            return
        self._save_after_validation = False
        self._save_for_resume(trainer)
        self._last_saved_at = time.monotonic()
        if self._stop_requested(trainer):
            self._exit_preempted(trainer)

    def _exit_preempted(self, trainer: pl.Trainer) -> None:
        self._save_for_resume(trainer)
        signum = self.stop_signal if self.stop_signal is not None else int(signal.SIGTERM)
        print(f"equiform: saved step {trainer.global_step} to {self.last_model_path or self.dirpath}; resume with "
              f"`--ckpt_path last`", file=sys.stderr, flush=True)
        raise PreemptedExit(128 + signum)

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException) -> None:
        super().on_exception(trainer, pl_module, exception)
        # Lightning stops at the next validation batch on SIGTERM: keep what was trained
        if isinstance(exception, SIGTERMException) and not self._should_skip_saving_checkpoint(trainer):
            self._save_for_resume(trainer)

    # -- final step -------------------------------------------------------------------------
    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.save_last and not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
        super().on_train_end(trainer, pl_module)

    # -- one last.ckpt -----------------------------------------------------------------------
    def _save_last_checkpoint(self, trainer: pl.Trainer, monitor_candidates: dict[str, torch.Tensor]) -> None:
        if self.save_last:  # the name Lightning's version counter would otherwise step past
            self.last_model_path = self.format_checkpoint_name(monitor_candidates, self.CHECKPOINT_NAME_LAST)
        super()._save_last_checkpoint(trainer, monitor_candidates)

    # -- atomic link ----------------------------------------------------------------------
    @staticmethod
    def _link_checkpoint(trainer: pl.Trainer, filepath: str, linkpath: str) -> None:
        if trainer.is_global_zero and os.path.abspath(filepath) != os.path.abspath(linkpath):
            tmp = temp_path_for(linkpath)
            tmp.unlink(missing_ok=True)
            try:
                os.symlink(os.path.relpath(filepath, os.path.dirname(linkpath)), tmp)
                os.replace(tmp, linkpath)
            except OSError:
                tmp.unlink(missing_ok=True)
                # no symlinks (e.g. Windows without the privilege): an atomic copy instead
                with open(filepath, "rb") as src:
                    write_atomically(linkpath, lambda f: f.write(src.read()))
        trainer.strategy.barrier()
