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
from equiform.sim.errors import UserInputError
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
        parser.link_arguments("data.schema", "model.schema")
        # the window is validated once, by the datamodule, and handed to the policy as it is
        parser.link_arguments("data.window", "model.window", apply_on="instantiate")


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
    gen = sub.add_parser("generate", help="scripted-expert demonstrations in simulation -> zarr (mimicgen schema)")
    gen.add_argument("task", help="task name (stack_d0, stack_d1, stack_three_d1, lift)")
    gen.add_argument("--episodes", type=int, required=True, help="successful episodes wanted in the store")
    gen.add_argument("--out", required=True, help="output .zarr store")
    gen.add_argument("--seed", type=int, default=0, help="seed of the first attempt (attempt k resets with seed+k)")
    gen.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    gen.add_argument("--resume", action="store_true", help="continue an existing (possibly interrupted) store")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing store")
    gen.add_argument("--rgb", action="store_true", help="store xyz+rgb point clouds (N, 6)")
    conv = sub.add_parser("convert", help="robomimic/MimicGen HDF5 (delta actions, states) -> zarr (mimicgen schema)")
    conv.add_argument("src", help="source .hdf5 (data/demo_i/{states, actions}, env_args attribute)")
    conv.add_argument("out", help="output .zarr store")
    conv.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    conv.add_argument("--overwrite", action="store_true", help="replace an existing store")
    conv.add_argument("--rgb", action="store_true", help="store xyz+rgb point clouds (N, 6)")
    conv.add_argument("--max-demos", type=int, default=None, help="convert only the first N demos")
    ns = parser.parse_args(list(args))
    if ns.command == "info":
        from datamodules.info import print_store_info

        print_store_info(ns.path)
    elif ns.command == "generate":
        from equiform.sim.generate import generate

        n = generate(ns.task, ns.episodes, ns.out, seed=ns.seed, workers=ns.workers, resume=ns.resume,
                     overwrite=ns.overwrite, rgb=ns.rgb)
        print(f"{ns.out}: {n} episodes of {ns.task}")
    elif ns.command == "convert":
        from equiform.sim.convert import convert_hdf5

        n = convert_hdf5(ns.src, ns.out, workers=ns.workers, overwrite=ns.overwrite, rgb=ns.rgb, max_demos=ns.max_demos)
        print(f"{ns.out}: {n} episodes converted from {ns.src}")


def run_eval_command(args: Sequence[str]) -> None:
    parser = argparse.ArgumentParser(prog="equiform eval", description="Roll a policy out in simulation; report success rate.")
    parser.add_argument("--checkpoint", required=True,
                        help="a policy checkpoint (.ckpt), or `expert` / `expert-from-obs` for the task's scripted expert")
    parser.add_argument("--task", required=True, help="task name (stack_d0, stack_d1, stack_three_d1, lift)")
    parser.add_argument("--episodes", type=int, default=50, help="initial states, seeds 100000 + i")
    parser.add_argument("--workers", type=int, default=1, help="episodes in parallel processes")
    parser.add_argument("--max-steps", type=int, default=None, help="override the task's max_steps")
    parser.add_argument("--noise-std", type=float, default=0.0, help="Gaussian noise on point coordinates (m)")
    parser.add_argument("--obs-rotate-deg", type=float, default=0.0,
                        help="observation-frame rigid transform: random yaw in ±D plus a random translation")
    parser.add_argument("--obs-translate", type=float, default=0.1, help="translation range (m) of --obs-rotate-deg")
    parser.add_argument("--partial", type=float, default=0.0, help="fraction P of points cropped/dropped/inserted")
    parser.add_argument("--layout-yaw", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="rotate the physical object layout about the table centre by a yaw in [LO, HI] degrees")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbations and the policy's sampling noise")
    parser.add_argument("--video", default=None, help="write an mp4 of the first episode here")
    parser.add_argument("--out", default=None, help="write the results JSON here (default: print only)")
    ns = parser.parse_args(list(args))
    from equiform.sim.evaluate import EvalConfig, evaluate, summary_line

    cfg = EvalConfig(task=ns.task, checkpoint=ns.checkpoint, episodes=ns.episodes, workers=ns.workers,
                     max_steps=ns.max_steps, noise_std=ns.noise_std, obs_rotate_deg=ns.obs_rotate_deg,
                     obs_translate=ns.obs_translate, partial=ns.partial,
                     layout_yaw=tuple(ns.layout_yaw) if ns.layout_yaw else None, seed=ns.seed, video=ns.video)
    result = evaluate(cfg)
    import json

    text = json.dumps(result, indent=2)
    if ns.out:
        with open(ns.out, "w") as f:
            f.write(text + "\n")
    else:
        print(text)
    print(summary_line(result))


USAGE = """usage: equiform COMMAND ...

commands:
  fit | validate | test | predict   train / evaluate with LightningCLI: --config FILE [--config FILE2] [--key value]
  data info PATH                    describe a zarr episode store
  data generate TASK --episodes N --out PATH.zarr [--seed S] [--workers W] [--resume]
                                    scripted demonstrations in simulation
  data convert SRC.hdf5 OUT.zarr    robomimic/MimicGen HDF5 -> zarr (replays states, renders point clouds)
  eval --checkpoint PATH --task TASK --episodes N [--noise-std S] [--obs-rotate-deg D] [--partial P] [--layout-yaw LO HI]
                                    roll a policy out in simulation, report success rate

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
        elif command == "eval":
            run_eval_command(rest)
        else:
            print(f"equiform: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
            raise SystemExit(2)
    except DatasetNotFoundError as err:
        print(f"equiform: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except UserInputError as err:
        print(f"equiform: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
