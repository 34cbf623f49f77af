"""The ``equiform`` command.

``equiform fit|validate|test|predict`` are LightningCLI subcommands (``--config`` files merge in
order, dotted overrides, ``--print_config``; :mod:`equiform.training.lightning_cli`); ``equiform data ...``
holds the dataset tools.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from collections.abc import Sequence
from typing import NoReturn

from equiform.errors import EquiFormError, UserInputError, one_line

# Only the standard library and equiform.errors are imported here: `equiform --help`, `data info`
# and `zoo list` must answer without importing torch or Lightning (tests/test_cli_startup.py).
# Each command imports what it needs when it runs.

TRAINER_COMMANDS = ("fit", "validate", "test", "predict")


def run_trainer_command(args: Sequence[str] | None) -> None:
    """``equiform fit|validate|test|predict`` (:func:`equiform.training.lightning_cli.run_trainer_command`)."""
    from equiform.training.lightning_cli import (
        run_trainer_command as run,  # fast CLI start: each command imports what it needs
    )

    run(args)


class _ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are a one-line :class:`UserInputError` (``main`` prints it).

    Plain argparse prints the usage block and a second line; ``equiform`` answers every mistake
    with one line that names the flag and points at ``--help``.
    """

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        command = self.prog.removeprefix("equiform ").strip()
        raise UserInputError(f"{command}: {message}; run `{self.prog} --help` for the options")


def _check_new_store(flag: str, out: str, overwrite: bool, resume_hint: bool) -> None:
    """Refuse an existing output store up front (before the simulator starts), naming ``flag``."""
    if not os.path.lexists(out) or overwrite:
        return
    todo = "pass --overwrite to replace it or --resume to continue it" if resume_hint else "pass --overwrite to replace it"
    raise UserInputError(f"{flag} {out!r} already exists; {todo}")


def run_data_command(args: Sequence[str]) -> None:
    """``equiform data info|repair|generate|convert|denoise|view``; generate/convert flags are checked before any work."""
    parser = _ArgumentParser(prog="equiform data", description="Dataset tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="episodes, steps, keys, shapes, dtypes, chunking, per-key min/max")
    info.add_argument("path", help="a zarr episode store (data/<key>, meta/episode_ends)")
    rep = sub.add_parser("repair", help="show what is inconsistent in a store equiform wrote; --truncate removes it")
    rep.add_argument("path", help="a zarr episode store written by equiform (EpisodeStoreWriter / data generate)")
    rep.add_argument("--truncate", action="store_true", help="really remove what is listed (destructive); default: dry run")
    gen = sub.add_parser("generate", help="scripted-expert demonstrations in simulation -> zarr (mimicgen schema; robotwin for "
                         "two-arm tasks; pusht for Push-T)")
    gen.add_argument("task", help="task name (stack_d0, stack_d1, stack_three_d1, nut_assembly_d0, square_d2, lift, two_arm_lift, two_arm_handover; pusht, pusht_goal: gym-pusht, no robosuite)")
    gen.add_argument("--episodes", type=int, required=True, help="successful episodes wanted in the store")
    gen.add_argument("--out", required=True, help="output .zarr store")
    gen.add_argument("--seed", type=int, default=0, help="seed of the first attempt (attempt k resets with seed+k)")
    gen.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    gen.add_argument("--resume", action="store_true", help="continue an existing (possibly interrupted) store")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing store")
    gen.add_argument("--rgb", action="store_true", help="store xyz+rgb point clouds (N, 6)")
    # the names of equiform.sim.cloud_backends.CLOUD_BACKENDS (not imported here: importing equiform.sim configures GL)
    gen.add_argument("--cloud-backend", default=None, choices=("raycast", "render"),
                     help="point-cloud depth: raycast (default; CPU rays against the collision geoms, no GL) or render "
                          "(GL depth images)")
    conv = sub.add_parser("convert", help="recorded demonstrations -> zarr: robomimic/MimicGen HDF5 (mimicgen schema) or "
                                          "RoboTwin 2.0/1.0 episodes (robotwin schema)")
    conv.add_argument("src", help="robomimic: a .hdf5 file (data/demo_i/{states, actions}, env_args attribute); robotwin2: an "
                                  "episode<i>.hdf5 or its folder (data/TASK/CONFIG); robotwin1: a folder of episode<i>/<j>.pkl")
    conv.add_argument("out", help="output .zarr store")
    # the names of equiform.data.robotwin.FORMATS and CLOUD_SOURCES (not imported here: it loads torch)
    conv.add_argument("--format", default="robomimic", choices=("robomimic", "robotwin2", "robotwin1"),
                      help="source layout (default robomimic; robotwin2/robotwin1 need no simulator)")
    conv.add_argument("--workers", type=int, default=1, help="parallel worker processes (robomimic)")
    conv.add_argument("--overwrite", action="store_true", help="replace an existing store")
    conv.add_argument("--rgb", action="store_true", help="store xyz+rgb point clouds (N, 6) (robotwin: recorded clouds only)")
    conv.add_argument("--max-demos", type=int, default=None, help="convert only the first N demos / episodes")
    conv.add_argument("--cloud", default=None, choices=("auto", "recorded", "depth"),
                      help="robotwin: the recorded pointcloud, the cameras' depth back-projected, or auto (recorded when "
                           "present; default)")
    conv.add_argument("--cameras", nargs="+", default=None,
                      help="robotwin depth clouds: cameras to fuse (default head_camera left_camera right_camera)")
    conv.add_argument("--num-points", type=int, default=None, help="robotwin depth clouds: points after FPS (default 1024)")
    conv.add_argument("--crop", type=float, nargs=6, default=None, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                      help="robotwin depth clouds: world crop box, metres (default RoboTwin's -0.6 -0.35 0.7401 0.6 0.35 2)")
    conv.add_argument("--gripper-open", type=float, default=None,
                      help="robotwin1: recorded value of an open gripper (default 0.045, metres; 1 if normalized)")
    den = sub.add_parser("denoise", help="fill a store's denoiser cache ahead of training (what fit would compute)")
    den.add_argument("path", nargs="?", default=None, help="the zarr episode store (default: data.path of --config)")
    den.add_argument("--config", default=None, help="a fit config: its model.denoiser (and data.path/schema/denoise_cache)")
    den.add_argument("--variant", choices=["paper", "official"], default="paper", help="GeometricDenoiser variant")
    den.add_argument("--k", type=int, default=None, help="neighbourhood size (default 16 paper, 11 official)")
    den.add_argument("--num-points", type=int, default=256, help="points per denoised cloud")
    den.add_argument("--orient-normals", choices=["true", "false"], default=None, help="default: the variant's")
    den.add_argument("--normal-step", type=float, default=1.0, help="alpha of the normal step")
    den.add_argument("--tangent-step", type=float, default=1.0, help="beta of the tangent step")
    den.add_argument("--iterations", type=int, default=1, help="passes (paper variant)")
    den.add_argument("--schema", default=None, help="schema preset (default: data.schema of --config, else mimicgen)")
    den.add_argument("--cache-dir", default=None, help="cache folder (default: data.denoise_cache, else <store>.cache)")
    den.add_argument("--batch", type=int, default=64, help="clouds per denoiser call")
    view = sub.add_parser("view", help="PNG of a few frames of a store: point-cloud projections and the end-effector position")
    view.add_argument("path", help="a zarr episode store")
    view.add_argument("--out", required=True, help="output .png (one row per frame; views xy, xz, yz)")
    view.add_argument("--episode", type=int, default=0, help="episode to show (default 0)")
    view.add_argument("--frames", type=int, default=4, help="frames (rows), evenly spaced over the episode (default 4)")
    view.add_argument("--schema", default="mimicgen", help="schema preset naming the cloud and end-effector keys")
    view.add_argument("--augment", default=None, metavar="FIT.yaml",
                      help="also draw each frame through the config's model.augmentation (full strength; red: outliers and insertions)")
    ns = parser.parse_args(list(args))
    if ns.command == "view":
        from equiform.data.view import (
            view_store,  # fast CLI start: each command imports what it needs
        )

        augmentation = None
        if ns.augment is not None:
            from datamodules.denoise_cache import (
                config_stage,  # inside: cli imports only the stdlib at load (fast --help)
            )

            augmentation = config_stage(ns.augment, "augmentation", flag="--augment")
            if augmentation is None:
                raise UserInputError(f"--augment {ns.augment!r}: the config has no model.augmentation")
        print(view_store(ns.path, ns.out, episode=ns.episode, frames=ns.frames, schema=ns.schema,
                         augmentation=augmentation).summary())
    elif ns.command == "info":
        from datamodules.info import (
            print_store_info,  # fast CLI start: each command imports what it needs
        )

        if print_store_info(ns.path)["missing_chunks"]:
            raise SystemExit(1)  # the store reads zeros where data was: a visible failure, not a warning
    elif ns.command == "repair":
        from datamodules.store_repair import (
            repair_store,  # fast CLI start: each command imports what it needs
        )

        raise SystemExit(repair_store(ns.path, truncate=ns.truncate))
    elif ns.command == "generate":
        # Checked here, in the flags' own words, before the simulator is imported or a file is touched.
        if ns.episodes < 1:
            raise UserInputError(f"--episodes must be >= 1 (successful episodes wanted in the store), got {ns.episodes}")
        if ns.workers < 1:
            raise UserInputError(f"--workers must be >= 1 (1 = generate in this process), got {ns.workers}")
        if ns.seed < 0:
            raise UserInputError(f"--seed must be >= 0, got {ns.seed}")
        if ns.resume and ns.overwrite:
            raise UserInputError(f"--resume and --overwrite contradict each other for --out {ns.out!r}; pass only one")
        _check_new_store("--out", ns.out, overwrite=ns.overwrite or ns.resume, resume_hint=True)
        from equiform.sim.generate import (
            generate,  # fast CLI start: each command imports what it needs
        )

        backend = {} if ns.cloud_backend is None else {"cloud_backend": ns.cloud_backend}
        n = generate(ns.task, ns.episodes, ns.out, seed=ns.seed, workers=ns.workers, resume=ns.resume,
                     overwrite=ns.overwrite, rgb=ns.rgb, **backend)
        print(f"{ns.out}: {n} episodes of {ns.task}")
    elif ns.command == "denoise":
        _run_denoise(ns)
    elif ns.command == "convert":
        _run_convert(ns)


def _run_convert(ns: argparse.Namespace) -> None:
    """``equiform data convert``: every flag is checked before a file is read or written."""
    robotwin_flags = {"--cloud": ns.cloud, "--cameras": ns.cameras, "--num-points": ns.num_points, "--crop": ns.crop,
                      "--gripper-open": ns.gripper_open}
    if ns.max_demos is not None and ns.max_demos < 1:
        raise UserInputError(f"--max-demos must be >= 1 (or left out for all demos), got {ns.max_demos}")
    if ns.format == "robomimic":
        given = [flag for flag, value in robotwin_flags.items() if value is not None]
        if given:
            raise UserInputError(f"{', '.join(given)} apply to --format robotwin2|robotwin1, not to robomimic files")
        if not os.path.isfile(ns.src):
            raise UserInputError(f"SRC {ns.src!r}: no such file; pass a robomimic/MimicGen .hdf5 file")
        if ns.workers < 1:
            raise UserInputError(f"--workers must be >= 1 (1 = convert in this process), got {ns.workers}")
        _check_new_store("OUT", ns.out, overwrite=ns.overwrite, resume_hint=False)
        from equiform.data.mimicgen import (
            convert_hdf5,  # fast CLI start: each command imports what it needs
        )

        n = convert_hdf5(ns.src, ns.out, workers=ns.workers, overwrite=ns.overwrite, rgb=ns.rgb, max_demos=ns.max_demos)
        print(f"{ns.out}: {n} episodes converted from {ns.src}")
        return
    if ns.workers != 1:
        raise UserInputError(f"--workers applies to robomimic files; --format {ns.format} converts in this process")
    if ns.gripper_open is not None and ns.format != "robotwin1":
        raise UserInputError("--gripper-open applies to --format robotwin1 (RoboTwin 2.0 grippers are recorded in [0, 1])")
    if not os.path.exists(ns.src):
        raise UserInputError(f"SRC {ns.src!r}: no such file or folder")
    _check_new_store("OUT", ns.out, overwrite=ns.overwrite, resume_hint=False)
    from equiform.data.robotwin import (  # fast CLI start: each command imports what it needs
        CloudOptions,
        ConvertConfig,
        convert_robotwin,
    )
    from equiform.geometry.clouds import (
        WorkspaceBox,  # fast CLI start: each command imports what it needs
    )

    defaults = CloudOptions()
    cloud = CloudOptions(source=ns.cloud or defaults.source, cameras=tuple(ns.cameras or defaults.cameras),
                         num_points=defaults.num_points if ns.num_points is None else ns.num_points,
                         box=defaults.box if ns.crop is None else WorkspaceBox(tuple(ns.crop[:3]), tuple(ns.crop[3:])),
                         rgb=ns.rgb)
    extra = {} if ns.gripper_open is None else {"gripper_open": ns.gripper_open}
    config = ConvertConfig(fmt=ns.format, cloud=cloud, max_demos=ns.max_demos, **extra)
    n = convert_robotwin(ns.src, ns.out, config, overwrite=ns.overwrite)
    print(f"{ns.out}: {n} episodes converted from {ns.src} ({ns.format})")


def _run_denoise(ns: argparse.Namespace) -> None:
    """``equiform data denoise``: the cache EpisodeDataModule.attach_denoiser reads."""
    from datamodules.denoise_cache import (  # fast CLI start: each command imports what it needs
        denoiser_from_config,
        fill_store_cache,
    )
    from equiform.stages.denoisers import (
        GeometricDenoiser,  # fast CLI start: each command imports what it needs
    )

    if ns.batch < 1:
        raise UserInputError(f"--batch must be >= 1, got {ns.batch}")
    data: dict = {}
    augmentation = None
    if ns.config is not None:
        denoiser, augmentation, data = denoiser_from_config(ns.config)
    else:
        try:
            orient = None if ns.orient_normals is None else ns.orient_normals == "true"
            denoiser = GeometricDenoiser(k=ns.k, num_points=ns.num_points, variant=ns.variant, orient_normals=orient,
                                         normal_step=ns.normal_step, tangent_step=ns.tangent_step, iterations=ns.iterations)
        except ValueError as err:
            raise UserInputError(f"data denoise: {err}") from None
    path = ns.path or data.get("path")
    if path is None:
        raise UserInputError("data denoise: give the STORE path (or a --config whose data.path names it)")
    cache = ns.cache_dir or data.get("denoise_cache", "auto")
    schema = ns.schema or data.get("schema", "mimicgen")
    out, frames, filled = fill_store_cache(path, denoiser, schema=schema, cache=cache, batch_size=ns.batch,
                                           augmentation=augmentation)
    variants = "" if augmentation is None else f" ({augmentation.cache_variants} augmented variants each, and clean)"
    print(f"{out}: {frames} frames of {path}{variants} denoised by {denoiser!r}; "
          + (f"{filled} chunk(s) computed now" if filled else "already complete"))


def run_eval_command(args: Sequence[str]) -> None:
    parser = _ArgumentParser(prog="equiform eval", description="Roll a policy out in simulation; report success rate.")
    parser.add_argument("--checkpoint", nargs="+",
                        help="a policy checkpoint (.ckpt or .safetensors), a zoo entry (zoo:<task>/<variant> or its folder), "
                             "`expert` for the scripted expert, or a run folder (its EMA snapshots); several: each, and their mean")
    parser.add_argument("--server", default=None, metavar="HOST:PORT",
                        help="roll out the policy `equiform serve` holds there instead of --checkpoint (token: $EQUIFORM_SERVE_TOKEN)")
    parser.add_argument("--task", required=True, help="task name (stack_d0, stack_d1, stack_three_d1, nut_assembly_d0, square_d2, lift, two_arm_lift, two_arm_handover; pusht, pusht_goal: gym-pusht, no robosuite)")
    parser.add_argument("--episodes", type=int, default=50, help="initial states, seeds S + i (S = --first-seed)")
    parser.add_argument("--first-seed", type=int, default=100_000,
                        help="seed of the first initial state (default 100000, the authors' protocol); warns when the "
                             "range overlaps the seeds the policy's training store was generated with")
    parser.add_argument("--workers", type=int, default=1, help="episodes in parallel processes")
    parser.add_argument("--max-steps", type=int, default=None, help="override the task's max_steps")
    parser.add_argument("--noise-std", type=float, default=0.0, help="Gaussian noise on point coordinates (m)")
    parser.add_argument("--obs-rotate-deg", type=float, default=0.0,
                        help="observation-frame rigid transform: random yaw in ±D plus a random translation")
    parser.add_argument("--obs-yaw-deg", type=float, default=None,
                        help="observation-frame rigid transform with a fixed yaw of D degrees (plus the random translation)")
    parser.add_argument("--obs-translate", type=float, default=0.1, help="translation range (m) of --obs-rotate-deg / --obs-yaw-deg")
    parser.add_argument("--partial", type=float, default=0.0,
                        help="fraction P of points corrupted per frame, a third each: cropped around a random point, "
                             "dropped at random (both refilled with duplicates of surviving points), replaced by "
                             "outliers uniform in the cloud's axis-aligned bounding box")
    parser.add_argument("--drop-camera", default=None, metavar="CAMERA|random",
                        help="fuse the cloud without this camera (or one drawn per episode: random) for the whole episode")
    parser.add_argument("--layout-yaw", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="rotate the physical object layout about the table centre by a yaw in [LO, HI] degrees")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbations and the policy's sampling noise")
    parser.add_argument("--video", default=None, help="write an mp4 of the first episode here")
    parser.add_argument("--out", default=None, help="write the results JSON here (default: print only)")
    parser.add_argument("--cloud-backend", default="raycast", choices=("raycast", "render"),
                        help="point-cloud depth: raycast (default, as `data generate` writes; CPU rays against the "
                             "collision geoms) or render (GL depth images; sub-millimetre agreement, 2.5x slower)")
    ns = parser.parse_args(list(args))
    if (ns.checkpoint is None) == (ns.server is None):
        parser.error("pass --checkpoint or --server (one of them)")
    if ns.server is not None:
        ns.checkpoint = [f"server:{ns.server}"]
    # the output folders are checked before the rollouts, not after minutes of simulation
    for flag, target in (("--out", ns.out), ("--video", ns.video)):
        folder = os.path.dirname(os.path.abspath(target)) if target else None
        if folder is not None and not os.path.isdir(folder):
            raise UserInputError(f"{flag} {target!r}: folder {folder!r} does not exist; create it or pass another path")
    from equiform.evaluation.checkpoints import (
        evaluate_many,
        expand_checkpoints,
        summary_many,
    )  # fast CLI start: each command imports what it needs
    from equiform.evaluation.evaluate import (  # fast CLI start: each command imports what it needs
        EvalConfig,
        evaluate,
        summary_line,
    )

    checkpoints = expand_checkpoints(ns.checkpoint)
    cfg = EvalConfig(task=ns.task, checkpoint=checkpoints[0], episodes=ns.episodes, workers=ns.workers,
                     max_steps=ns.max_steps, noise_std=ns.noise_std, obs_rotate_deg=ns.obs_rotate_deg, obs_yaw_deg=ns.obs_yaw_deg,
                     obs_translate=ns.obs_translate, partial=ns.partial,
                     layout_yaw=tuple(ns.layout_yaw) if ns.layout_yaw else None, drop_camera=ns.drop_camera,
                     first_seed=ns.first_seed, seed=ns.seed, video=ns.video, cloud_backend=ns.cloud_backend, server=ns.server)
    result = evaluate(cfg) if len(checkpoints) == 1 else evaluate_many(cfg, checkpoints)
    text = json.dumps(result, indent=2)
    if ns.out:
        from equiform.io.atomic import write_text_atomically  # fast CLI start: each command imports what it needs

        write_text_atomically(ns.out, text + "\n")
    else:
        print(text)
    print(summary_line(result) if len(checkpoints) == 1 else summary_many(result))


def run_zoo_command(args: Sequence[str]) -> None:
    """``equiform zoo list|show|export|measure|evaluate|card|readme|train`` (the model zoo, :mod:`equiform.zoo`)."""
    parser = _ArgumentParser(prog="equiform zoo",
                             description="Pretrained policies: list, show, export, measure, evaluate, card, readme, train.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--root", default=None, help="the zoo folder (default: the repository's zoo/ or $EQUIFORM_ZOO)")
    sub = parser.add_subparsers(dest="command", required=True)
    ls = sub.add_parser("list", help="a table of the entries and their measured numbers", parents=[common])
    ls.add_argument("--markdown", action="store_true", help="print the table as Markdown (the README's table)")
    show = sub.add_parser("show", help="print an entry's model card", parents=[common])
    show.add_argument("entry", help="zoo:<task>/<variant>, <task>/<variant>, or an entry folder")
    exp = sub.add_parser("export", help="a Lightning checkpoint (+ its run's config.yaml) -> an entry folder", parents=[common])
    exp.add_argument("ckpt", help="a checkpoint written by equiform fit (e.g. RUN/checkpoints/last.ckpt)")
    exp.add_argument("dir", help="the entry folder to write (e.g. zoo/stack_d1/full)")
    exp.add_argument("--config", default=None, help="the run's config.yaml (default: found next to the run)")
    exp.add_argument("--task", default=None, help="the simulated task (default: the task of the config's data.recipe)")
    readme = sub.add_parser("readme", help="regenerate the zoo table in README.md (equiform zoo list --markdown)", parents=[common])
    readme.add_argument("file", nargs="?", default=None, help="the README (default: the repository's README.md)")
    measure = sub.add_parser("measure", help="measure an entry's latency (1 and 2 threads) and equivariance error on this "
                             "machine (its reference observation) into its metrics.json, then regenerate its card", parents=[common])
    measure.add_argument("entry", help="zoo:<task>/<variant>, <task>/<variant>, or an entry folder")
    measure.add_argument("--repeats", type=int, default=20, help="timed predict_action calls per thread count (default 20)")
    ev = sub.add_parser("evaluate", help="evaluate an entry's weights on card conditions it lacks (or --condition ...) "
                        "into its metrics.json, then regenerate its card", parents=[common])
    ev.add_argument("entry", help="zoo:<task>/<variant>, <task>/<variant>, or an entry folder")
    ev.add_argument("--condition", action="append", default=None, dest="conditions",
                    help="a card condition to evaluate (repeat; default: every one the card lacks)")
    ev.add_argument("--episodes", type=int, default=50, help="initial states per condition (seeds 100000+; default 50)")
    ev.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    ev.add_argument("--max-steps", type=int, default=None, help="override the task's evaluation max_steps")
    card = sub.add_parser("card", help="regenerate README.md of an entry from its metrics.json and config.yaml", parents=[common])
    card.add_argument("dir", help="an entry folder")
    train = sub.add_parser("train", help="reproduce an entry: data, fit, export, evaluate, measure, card (resumable)", parents=[common])
    train.add_argument("entry", help="<task>/<variant>, e.g. stack_d1/full")
    train.add_argument("--config", action="append", default=None, dest="configs",
                       help="recipe config files, merged in order (repeat: zoo/stack_d1.yaml zoo/recipes/cpu.yaml ...); "
                            "default: the entry's recipe in zoo/recipes/entries.yaml")
    train.add_argument("--run-dir", default=None, help="training run folder (default outputs/zoo/<task>/<variant>)")
    train.add_argument("--episodes", type=int, default=50, help="evaluation episodes per condition (seeds 100000+)")
    train.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    train.add_argument("--max-steps", type=int, default=None, help="override the task's evaluation max_steps")
    train.add_argument("--redo", default=None, metavar="STEP",
                       help="run STEP (config, data, fit, export, evaluate, curve, final, measure, reference, card) and every later one again")
    train.add_argument("--curve-episodes", type=int, default=0,
                       help="also evaluate every kept checkpoint (clean) on this many episodes: the learning curve")
    train.add_argument("--final-checkpoints", type=int, default=0, metavar="N",
                       help="also evaluate the newest N kept checkpoints (clean, --episodes each, the same initial states): "
                            "the card's mean over final checkpoints with a bootstrap interval (after a run without it: --redo final)")
    ns, extra = parser.parse_known_args(list(args))
    if extra and ns.command != "train":
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    from equiform import zoo  # fast CLI start: each command imports what it needs

    if ns.command == "list":
        entries = zoo.list_entries(ns.root)
        if not entries:
            print(f"no zoo entries under {str(ns.root or zoo.zoo_root())!r}")
            return
        print(zoo.format_table(entries, markdown=ns.markdown))
    elif ns.command == "show":
        folder = zoo.resolve(ns.entry, ns.root) if not os.path.isdir(ns.entry) else ns.entry
        card_file = os.path.join(folder, zoo.CARD_FILE)
        if not os.path.isfile(card_file):
            raise UserInputError(f"zoo entry {ns.entry!r}: no {zoo.CARD_FILE}; generate it with `equiform zoo card {folder}`")
        with open(card_file) as f:
            print(f.read())
    elif ns.command == "export":
        out = zoo.export(ns.ckpt, ns.dir, run_config=ns.config, task=ns.task)
        print(f"{out}: exported from {ns.ckpt}")
    elif ns.command == "measure":
        if ns.repeats < 1:
            raise UserInputError(f"equiform zoo measure: --repeats must be >= 1, got {ns.repeats}")
        folder = zoo.resolve(ns.entry, ns.root) if not os.path.isdir(ns.entry) else ns.entry
        lat = zoo.measure_entry(folder, ns.repeats)["latency"]
        print(f"{folder}: " + zoo.latency_text(lat))
        print(zoo.write_card(folder))
    elif ns.command == "evaluate":
        from equiform.experiments.zoo_train import evaluate_entry  # fast CLI start: each command imports what it needs

        folder = zoo.resolve(ns.entry, ns.root) if not os.path.isdir(ns.entry) else ns.entry
        metrics = evaluate_entry(folder, ns.conditions, ns.episodes, ns.workers, ns.max_steps)
        for name, rec in metrics.get("eval", {}).items():
            if rec and rec.get("measured_by") == "equiform zoo evaluate":
                print(f"{folder}: {name} {rec['successes']}/{rec['episodes']} ({rec['success_rate']:.0%})")
        print(zoo.write_card(folder))
    elif ns.command == "card":
        print(zoo.write_card(ns.dir))
    elif ns.command == "readme":
        target = ns.file or str(zoo.REPO_ROOT / "README.md")
        print(f"{target}: zoo table " + ("updated" if zoo.update_readme(target, ns.root) else "already current"))
    elif ns.command == "train":
        # extra args go to `equiform fit` as overrides; only --section.key[=value] forms are accepted
        if extra and not extra[0].startswith(("--model.", "--data.", "--trainer.", "--seed_everything", "--checkpoint.")):
            parser.error(f"unrecognized arguments: {' '.join(extra)} (fit overrides are --model.*, --data.*, --trainer.* ...)")
        from equiform.experiments.zoo_train import (  # fast CLI start: each command imports what it needs
            TrainPlan,
            recipe_configs,
            train_entry,
        )

        configs = ns.configs or recipe_configs(ns.entry)
        plan = TrainPlan(ns.entry, configs, overrides=extra, run_dir=ns.run_dir, root=ns.root,
                         episodes=ns.episodes, workers=ns.workers, max_steps=ns.max_steps,
                         curve_episodes=ns.curve_episodes, final_checkpoints=ns.final_checkpoints, redo=ns.redo)
        print(f"{train_entry(plan)}: trained, evaluated, card written")


def run_serve_command(args: Sequence[str]) -> None:
    parser = _ArgumentParser(prog="equiform serve", description="Hold one policy and answer observation histories with "
                             "action chunks over websockets + msgpack (equiform/serve/protocol.py).")
    parser.add_argument("--checkpoint", required=True,
                        help="a zoo entry (zoo:<task>/<variant>, its folder, hf:...), a *.safetensors file or a *.ckpt")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: localhost only)")
    parser.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    parser.add_argument("--token", default=os.environ.get("EQUIFORM_SERVE_TOKEN"),
                        help="require this shared token in every request (default: $EQUIFORM_SERVE_TOKEN, else none)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for inference (default 1, as `equiform eval`)")
    ns = parser.parse_args(list(args))
    if ns.threads < 1:
        parser.error(f"--threads must be >= 1, got {ns.threads}")
    if not 0 <= ns.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {ns.port}")
    import logging  # fast CLI start: each command imports what it needs

    from equiform.io.entries import Entry, is_zoo_name, resolve  # fast CLI start: each command imports what it needs
    from equiform.serve.server import PolicyServer  # fast CLI start: each command imports what it needs
    from equiform.zoo.loading import load_trained  # fast CLI start: each command imports what it needs

    logging.basicConfig(level=logging.INFO, format="equiform serve: %(message)s")
    policy, _ = load_trained(ns.checkpoint)
    folder = resolve(ns.checkpoint) if is_zoo_name(ns.checkpoint) or os.path.isdir(ns.checkpoint) else None
    metrics = Entry.read(folder).metrics if folder is not None and folder.is_dir() else {}
    server = PolicyServer(policy, name=ns.checkpoint, metrics=metrics, token=ns.token, threads=ns.threads)
    try:
        listening = server.listen(ns.host, ns.port)
    except OSError as err:
        raise UserInputError(f"--host {ns.host} --port {ns.port}: cannot listen there ({err})") from err
    warm_ms = server.warm_up()  # the first robot request then costs what every other does
    print(f"equiform serve: {ns.checkpoint} on ws://{ns.host}:{server.port} ({ns.threads} thread(s)"
          f"{', token required' if ns.token else ''}; warmed up in {warm_ms / 1e3:.1f} s); Ctrl+C stops", flush=True)
    try:
        listening.serve_forever()
    except KeyboardInterrupt:
        server.stop()


def run_experiment_command(args: Sequence[str]) -> None:
    """``equiform experiment noise|rigid|stability|ablation`` (:mod:`equiform.experiments.sweeps`) and
    ``recipe`` (:mod:`equiform.experiments.recipe`)."""
    parser = _ArgumentParser(prog="equiform experiment",
                             description="The paper's robustness experiments: results.json, table.md and plot.png in --out.")
    sub = parser.add_subparsers(dest="command", required=True)
    evals = argparse.ArgumentParser(add_help=False)
    evals.add_argument("--task", required=True, help="task name (stack_d1, lift, ...)")
    evals.add_argument("--checkpoints", nargs="+", required=True, help="zoo:<task>/<variant> names, entry folders or checkpoint files")
    evals.add_argument("--episodes", type=int, default=50, help="initial states per cell (seeds S + i, S = --first-seed)")
    evals.add_argument("--first-seed", type=int, default=None, help="seed of the first initial state (default 100000)")
    evals.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    evals.add_argument("--seed", type=int, default=0, help="seed of the perturbations and the policy's sampling noise")
    evals.add_argument("--max-steps", type=int, default=None, help="override the task's max_steps")
    noise = sub.add_parser("noise", parents=[evals], help="success vs point-noise sigma (Fig. noise_bar)")
    noise.add_argument("--sigmas", type=float, nargs="+", default=None, help="noise std in metres (default 0 0.005 0.01 0.02 0.03)")
    noise.add_argument("--out", default="results/noise")
    rigid = sub.add_parser("rigid", parents=[evals], help="success vs fixed observation yaw, with partial visibility (Fig. rot_bar)")
    rigid.add_argument("--angles", type=float, nargs="+", default=None, help="yaw of each level in degrees (default 0 45 90 135 180)")
    rigid.add_argument("--no-partial", action="store_true", help="rotation and translation only (no cropping/dropout/insertion)")
    rigid.add_argument("--translate", type=float, default=0.1, help="translation range per axis (m)")
    rigid.add_argument("--partial-mode", choices=("points", "camera"), default="points",
                       help="points: P = 0.2 θ/180 of the points cropped/dropped/replaced by outliers per frame (default); "
                            "camera: one camera drawn per episode left out of the fused cloud")
    rigid.add_argument("--out", default="results/rigid")
    stab = sub.add_parser("stability", help="temporal Chamfer distance of adjacent frames: raw / FPS / geometric denoiser (Fig. noise_scatter)")
    stab.add_argument("--store", required=True, help="a zarr episode store (its first episodes)")
    stab.add_argument("--episodes", type=int, default=4)
    stab.add_argument("--frames", type=int, default=40, help="frames per episode")
    stab.add_argument("--sigmas", type=float, nargs="+", default=None, help="noise std in metres (default 0 and 0.024 = the paper's 0.08)")
    stab.add_argument("--seed", type=int, default=0)
    stab.add_argument("--out", default="results/stability")
    abl = sub.add_parser("ablation", help="the ablation rows (+ dp3) x training seeds, mean ± std (Table III)")
    abl.add_argument("--task", default="stack_d1")
    abl.add_argument("--variants", nargs="+", default=None, help="zoo variants (default cp geo contra full dp3)")
    abl.add_argument("--seeds", type=int, nargs="+", default=[42], help="training seeds (the zoo's entries are seed 42)")
    abl.add_argument("--train", action="store_true", help="train the (variant, seed) pairs the zoo lacks (zoo recipe; resumable)")
    abl.add_argument("--episodes", type=int, default=50)
    abl.add_argument("--workers", type=int, default=1)
    abl.add_argument("--out", default="results/ablation", help="the table, plot and results.json")
    abl.add_argument("--runs", default=None,
                     help="where the (variant, seed) pairs the zoo lacks are trained and kept (default outputs/ablation/<task>)")
    abl.add_argument("--record", action="store_true",
                     help="write the other seeds' evaluations into each zoo entry's metrics.json and regenerate the task's "
                          "cards: their targets then check the means over the seeds")
    rec = sub.add_parser("recipe", help="a training-recipe study: each setting's learning curve against CPU hours")
    rec.add_argument("--study", required=True, help="study file (YAML: entry, curve_episodes, settings; see equiform/experiments/recipe.py)")
    rec.add_argument("--train", action="store_true", help="train (or resume) the settings (hours on a CPU; resumable)")
    rec.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    rec.add_argument("--settings", nargs="+", default=None, help="only these settings of the study (default: all)")
    rec.add_argument("--runs", default=None, help="the settings' run folders (default outputs/recipe/<task>_<variant>/runs)")
    rec.add_argument("--out", default=None, help="folder of results.json, table.md, plot.png (default: the folder of --runs)")
    ns = parser.parse_args(list(args))
    if ns.command == "recipe":
        from equiform.experiments.recipe import recipe_experiment  # fast CLI start: each command imports what it needs

        out = recipe_experiment(ns.study, ns.out, ns.train, ns.workers, ns.settings, ns.runs)
        print(f"{out}: results.json, table.md, plot.png")
        print((out / "table.md").read_text())
        return
    from equiform.experiments import (
        sweeps as ex,  # fast CLI start: each command imports what it needs
    )

    if ns.command == "noise":
        out = ex.noise_experiment(ns.task, ns.checkpoints, ns.sigmas or ex.DEFAULT_SIGMAS_M, ns.out, ns.episodes, ns.workers,
                                  ns.seed, ns.max_steps, ns.first_seed)
    elif ns.command == "rigid":
        out = ex.rigid_experiment(ns.task, ns.checkpoints, ns.angles or ex.DEFAULT_ANGLES_DEG, not ns.no_partial, ns.translate,
                                  ns.out, ns.episodes, ns.workers, ns.seed, ns.max_steps, ns.partial_mode, ns.first_seed)
    elif ns.command == "stability":
        out = ex.stability_experiment(ns.store, ns.episodes, ns.frames, ns.sigmas or ex.DEFAULT_STABILITY_SIGMAS_M, ns.out, ns.seed)
    else:
        out = ex.ablation_experiment(ns.task, ns.variants or ex.ABLATION_VARIANTS, ns.seeds, ns.out, ns.train, ns.episodes, ns.workers,
                                     ns.runs, ns.record)
    print(f"{out}: results.json, table.md, plot.png")
    print((out / "table.md").read_text())


USAGE = """usage: equiform [--debug] COMMAND ...

commands:
  fit | validate | test | predict   train / evaluate with LightningCLI: --config FILE [--config FILE2] [--key value]
  data info PATH                    describe a zarr episode store
  data repair PATH [--truncate]     show (then, with --truncate, remove) the inconsistent tail of a store equiform wrote
  data generate TASK --episodes N --out PATH.zarr [--seed S] [--workers W] [--resume | --overwrite]
                    [--cloud-backend raycast|render]
                                    scripted demonstrations in simulation
  data convert SRC.hdf5 OUT.zarr    robomimic/MimicGen HDF5 -> zarr (replays states, renders point clouds)
  data convert --format robotwin2|robotwin1 SRC OUT.zarr [--cloud auto|recorded|depth] [--cameras ...]
                                    RoboTwin episodes -> zarr (robotwin schema: two arms, end poses, 20-D actions)
  data denoise STORE [--k 16 --num-points 256 --variant paper] | --config FIT.yaml
                                    fill the store's denoiser cache ahead of training
  eval --checkpoint PATH|zoo:TASK/VARIANT --task TASK --episodes N [--noise-std S] [--obs-rotate-deg D] [--partial P] [--layout-yaw LO HI]
                                    roll a policy out in simulation, report success rate
  zoo list | show ENTRY | export CKPT DIR | card DIR | readme | train ENTRY [--config FILE ...]
                                    pretrained policies (zoo:<task>/<variant> works as --checkpoint and --model.init_from)
  experiment noise|rigid --task TASK --checkpoints zoo:... | stability --store PATH | ablation [--seeds ...]
                                    the paper's robustness experiments: results.json, table.md, plot.png
  experiment recipe --study FILE [--train]
                                    a training-recipe study: learning curves against CPU hours
  serve --checkpoint PATH|zoo:TASK/VARIANT [--host H] [--port P] [--token T] [--threads N]
                                    answer observation histories with action chunks (websockets + msgpack)

A mistake is answered with one line `equiform: ...` and exit status 2; `--debug` (before COMMAND,
or the environment variable EQUIFORM_DEBUG=1) also prints the traceback.
Run `equiform COMMAND --help` for the options of a command.
"""

COMMANDS = (*TRAINER_COMMANDS, "data", "eval", "zoo", "experiment", "serve")


def _debug_from_env() -> bool:
    return os.environ.get("EQUIFORM_DEBUG", "").strip().lower() not in ("", "0", "false", "no", "off")


def _fail(err: BaseException, debug: bool) -> NoReturn:
    """Print ``err`` as the one line ``equiform: <message>`` (after its traceback with ``debug``); exit 2."""
    if debug:
        traceback.print_exception(err)
    print(f"equiform: {one_line(str(err)) or type(err).__name__}", file=sys.stderr)
    raise SystemExit(2) from None


def main(argv: Sequence[str] | None = None) -> None:
    """The ``equiform`` command. A user mistake (an :class:`EquiFormError`, an existing output
    file, a parse error) ends as one line on stderr and exit status 2; ``--debug`` (before the
    command) or ``EQUIFORM_DEBUG=1`` also prints its traceback. Anything else is a bug and keeps
    its traceback.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_from_env()
    while args and args[0] == "--debug":
        debug = True
        args.pop(0)
    if argv is None:
        sys.argv[1:] = args  # LightningCLI reads sys.argv itself; it must not see --debug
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
        elif command == "zoo":
            run_zoo_command(rest)
        elif command == "experiment":
            run_experiment_command(rest)
        elif command == "serve":
            run_serve_command(rest)
        else:
            raise UserInputError(f"unknown command {command!r}; the commands are {', '.join(COMMANDS)} "
                                 "(run `equiform --help`; a global flag such as --debug goes before the command)")
    except (EquiFormError, FileExistsError) as err:
        _fail(err, debug)

