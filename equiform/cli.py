"""The ``equiform`` command.

``equiform fit|validate|test|predict`` are LightningCLI subcommands (``--config`` files merge in
order, dotted overrides, ``--print_config``); ``equiform data ...`` holds the dataset tools.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from lightning.pytorch.callbacks import ModelCheckpoint, RichProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from datamodules import EpisodeDataModule
from datamodules.errors import DatasetNotFoundError
from equiform.policy import EquiFormPolicy

TRAINER_COMMANDS = ("fit", "validate", "test", "predict")


def _checkpoint_dir(default_root_dir: str | None) -> str:
    return os.path.join(default_root_dir or os.getcwd(), "checkpoints")


class EquiFormCLI(LightningCLI):
    """LightningCLI with the data → model links and a resumable ``last.ckpt``."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({"checkpoint.save_last": True, "checkpoint.filename": "epoch{epoch}-step{step}",
                             "checkpoint.auto_insert_metric_name": False})
        # a fixed checkpoint folder (not per logger version), so `--ckpt_path last` finds the run
        parser.link_arguments("trainer.default_root_dir", "checkpoint.dirpath", compute_fn=_checkpoint_dir)
        for key in ("schema", "horizon", "n_obs_steps", "n_action_steps"):
            parser.link_arguments(f"data.{key}", f"model.{key}")


    def instantiate_trainer(self, **kwargs):  # type: ignore[override]
        # the default rich progress bar must not clash with `--trainer.enable_progress_bar=false`
        if self._get(self.config_init, "trainer", default={}).get("enable_progress_bar") is False:
            self.trainer_defaults = {k: v for k, v in self.trainer_defaults.items() if k != "callbacks"}
        return super().instantiate_trainer(**kwargs)


def run_trainer_command(args: Sequence[str] | None) -> None:
    """``args=None`` reads ``sys.argv`` (LightningCLI warns when both are given)."""
    EquiFormCLI(
        EquiFormPolicy,
        EpisodeDataModule,
        args=None if args is None else list(args),
        save_config_kwargs={"overwrite": True},
        trainer_defaults={"callbacks": [RichProgressBar()]},
        auto_configure_optimizers=False,
    )


def run_data_command(args: Sequence[str]) -> None:
    parser = argparse.ArgumentParser(prog="equiform data", description="Dataset tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="episodes, steps, keys, shapes, dtypes, chunking, per-key min/max")
    info.add_argument("path", help="a zarr episode store (data/<key>, meta/episode_ends)")
    ns = parser.parse_args(list(args))
    if ns.command == "info":
        from datamodules.info import print_store_info

        print_store_info(ns.path)


USAGE = """usage: equiform COMMAND ...

commands:
  fit | validate | test | predict   train / evaluate with LightningCLI: --config FILE [--config FILE2] [--key value]
  data info PATH                    describe a zarr episode store

Run `equiform COMMAND --help` for the options of a command.
"""


def main(argv: Sequence[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return
    command, rest = args[0], args[1:]
    try:
        if command in TRAINER_COMMANDS:
            run_trainer_command(None if argv is None else args)
        elif command == "data":
            run_data_command(rest)
        else:
            print(f"equiform: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
            raise SystemExit(2)
    except DatasetNotFoundError as err:
        print(f"equiform: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
