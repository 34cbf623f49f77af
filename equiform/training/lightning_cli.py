"""``equiform fit|validate|test|predict``: the LightningCLI behind the trainer commands.

Kept apart from :mod:`equiform.cli.commands`, which imports only the standard library at its top, so that
``equiform --help``, ``equiform data info`` and ``equiform zoo list`` answer without importing
torch and Lightning; ``equiform.cli.commands`` imports this module only for a trainer command.

Config files are read in jsonargparse's ``omegaconf`` mode (:data:`PARSER_MODE`): a file may refer
to its own keys with OmegaConf interpolation, e.g. ``default_root_dir: outputs/bs${data.batch_size}``
beside ``data: {batch_size: 16}`` in the same file. Each file is resolved on its own, before the
files merge (a ``${...}`` cannot see another file's keys); the saved ``config.yaml`` holds the
resolved values.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import signal
import sys
from collections.abc import Sequence

from lightning.pytorch.callbacks import Callback, RichProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf.errors import OmegaConfBaseException

from datamodules.episode_datamodule import EpisodeDataModule
from equiform.errors import UserInputError, one_line
from equiform.model.policy import EquiFormPolicy
from equiform.progress import FitEstimate, LogProgress
from equiform.runtime import configure_allocator
from equiform.training.checkpointing import (
    AtomicCheckpointIO,
    EquiFormCheckpoint,
    PreemptedExit,
    resolve_ckpt_path,
)

_TRAINER_COMMANDS = tuple(LightningCLI.subcommands())  # fit, validate, test, predict

# OmegaConf interpolation inside each config file (jsonargparse's stable mode; its "omegaconf+"
# mode, which resolves across files, is documented as experimental)
PARSER_MODE = "omegaconf"


def _checkpoint_dir(default_root_dir: str | None) -> str:
    return os.path.join(default_root_dir or os.getcwd(), "checkpoints")


def _config_files(args: Sequence[str]) -> list[str]:
    """The ``--config`` files of a command line, in order."""
    files = []
    for i, arg in enumerate(args):
        if arg == "--config" and i + 1 < len(args):
            files.append(args[i + 1])
        elif arg.startswith("--config="):
            files.append(arg.removeprefix("--config="))
    return files


def _interpolation_error(command: str, files: Sequence[str], err: Exception) -> UserInputError:
    """A failed ``${...}`` of a config file as one line naming the files that interpolate."""
    def interpolates(file: str) -> bool:
        try:
            with open(file) as f:
                return "${" in f.read()
        except OSError:
            return False

    named = [f for f in files if interpolates(f)] or list(files)
    where = ", ".join(repr(f) for f in named) or "the config"
    return UserInputError(f"{command}: --config {where}: interpolation failed: {one_line(str(err))}; a ${{...}} refers "
                          "to keys of its own file (the files are resolved one by one, then merged)")


def default_callbacks(progress_bar: bool = True, log_file: bool | None = None) -> list[Callback]:
    """The callbacks every trainer command adds: the rich bar (unless ``progress_bar`` is off), the
    long-run estimate (always), and the plain progress lines when stdout is a log file
    (``log_file``, default: stdout is not a terminal) and the progress bar is on."""
    log_file = (not sys.stdout.isatty()) if log_file is None else log_file
    callbacks: list[Callback] = [RichProgressBar()] if progress_bar else []
    callbacks.append(FitEstimate())
    if progress_bar and log_file:
        callbacks.append(LogProgress())
    return callbacks


class EquiFormCLI(LightningCLI):
    """LightningCLI with the data → model links, atomic checkpoints, preemption and exact resume.

    ``--checkpoint.*`` are :class:`~equiform.training.checkpointing.EquiFormCheckpoint` (``ModelCheckpoint``)
    arguments: a kept checkpoint and ``last.ckpt`` after every validation epoch (Lightning's
    triggers), plus ``last.ckpt`` every ``last_every_minutes`` (10) and ``last_every_n_train_steps``
    (off) and at the final step. Every write is atomic
    (:class:`~equiform.training.checkpointing.AtomicCheckpointIO`). ``--ckpt_path last`` refuses when there is
    no checkpoint; ``--ckpt_path auto`` resumes if there is one.
    """

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_lightning_class_args(EquiFormCheckpoint, "checkpoint")
        parser.set_defaults({"checkpoint.save_last": True, "checkpoint.filename": "epoch{epoch}-step{step}",
                             "checkpoint.auto_insert_metric_name": False,
                             # save after validation, not at train-epoch end: Lightning resumes an
                             # epoch-end checkpoint into the wrong epoch (shuffle order, current_epoch)
                             "checkpoint.save_on_train_epoch_end": False})
        # a fixed checkpoint folder (not per logger version), so `--ckpt_path last` finds the run
        parser.link_arguments("trainer.default_root_dir", "checkpoint.dirpath", compute_fn=_checkpoint_dir)
        parser.link_arguments("data.schema", "model.schema")
        # the window is validated once, by the datamodule, and handed to the policy as it is
        # (as plain data: a frozen dataclass in the hparams would not serialize for the loggers)
        parser.link_arguments("data.window", "model.window", compute_fn=dataclasses.asdict, apply_on="instantiate")

    def instantiate_classes(self) -> None:
        super().instantiate_classes()
        # the policy records its stages' class_path config (EquiFormPolicy.record_config): what a
        # checkpoint of this run rebuilds from
        config = self.config[self.subcommand] if self.subcommand else self.config
        self.model.record_config(config["model"])

    def instantiate_trainer(self, **kwargs):  # type: ignore[override]
        # the default rich progress bar (and its log-file twin) must not clash with
        # `--trainer.enable_progress_bar=false`; the long-run estimate stays
        config = self.config_init[self.subcommand] if self.subcommand else self.config_init
        if (config.get("trainer") or {}).get("enable_progress_bar") is False:
            self.trainer_defaults = {**self.trainer_defaults, "callbacks": default_callbacks(progress_bar=False)}
        trainer = super().instantiate_trainer(**kwargs)
        # Lightning's default writer copies a temp file over the target (truncated by a kill); a
        # CheckpointIO the user configured is kept as it is
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:
            trainer.strategy.checkpoint_io = AtomicCheckpointIO()
        return trainer

    def before_fit(self) -> None:
        config = self.config_init[self.subcommand]
        callback = self.trainer.checkpoint_callback
        directory = getattr(callback, "dirpath", None) or _checkpoint_dir(self.trainer.default_root_dir)
        config["ckpt_path"] = resolve_ckpt_path(config.get("ckpt_path"), directory)


def _command(args: Sequence[str] | None) -> str:
    return next((a for a in (sys.argv[1:] if args is None else args) if a in _TRAINER_COMMANDS), "fit")


def run_trainer_command(args: Sequence[str] | None) -> None:
    """``args=None`` reads ``sys.argv`` (LightningCLI warns when both are given).

    A preempted ``fit`` (SIGTERM/SIGINT) raises ``PreemptedExit`` (a ``SystemExit``, status 143 or
    130) after saving ``last.ckpt``.
    """
    # exit_on_error=False (jsonargparse's public option): a parse error raises ArgumentError instead
    # of printing the whole usage block (~90 lines); `main` reports it as one line
    command_kwargs = {"exit_on_error": False, "parser_mode": PARSER_MODE}
    configure_allocator()  # no mmap/munmap per large temporary: ~20% of a CPU step (equiform.runtime)
    try:
        EquiFormCLI(
            EquiFormPolicy,
            EpisodeDataModule,
            args=None if args is None else list(args),
            save_config_kwargs={"overwrite": True},
            # a log file (not a terminal) gets a plain line a minute; the rich bar only redraws a terminal
            trainer_defaults={"callbacks": default_callbacks()},
            auto_configure_optimizers=False,
            parser_kwargs={**command_kwargs, **{command: command_kwargs for command in _TRAINER_COMMANDS}},
        )
    except argparse.ArgumentError as err:
        # 'Parser key "data.batch_size": ...' -> '--data.batch_size: ...' (the flag the user typed)
        text = re.sub(r'Parser key "([^"]+)":', r"--\1:", one_line(str(err)))
        command = _command(args)
        raise UserInputError(f"{command}: {text}; run `equiform {command} --help` for the options") from err
    except OmegaConfBaseException as err:  # a ${...} of a config file that does not resolve
        argv = sys.argv[1:] if args is None else list(args)
        raise _interpolation_error(_command(args), _config_files(argv), err) from err
    except SIGTERMException:
        # Lightning's own SIGTERM stop (e.g. during validation) exits with status 0; a preempted
        # run is not a finished one
        raise PreemptedExit(128 + int(signal.SIGTERM)) from None
