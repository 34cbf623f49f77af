"""Scripted demonstrations → zarr episode store in the task's schema (``mimicgen`` for the
single-arm tasks, ``robotwin`` for the two-arm ones).

Stored keys of a single-arm task (``data/<key>``, float32 unless noted), one row per control step::

    point_cloud          (T, 1024, 3|6)   world frame (+ rgb with ``rgb=True``)
    robot0_eef_pos       (T, 3)
    robot0_eef_quat      (T, 4)           grip-site orientation, xyzw
    robot0_gripper_qpos  (T, 2)
    action               (T, 10)          absolute [pos, rot6d ROWS, gripper], world frame (the
                                          convention of Diffusion Policy's stores; recorded in the
                                          root attribute ``rotation_encodings``)
    episode_seed         (T,) int64       the reset seed of the episode (for --resume)

A two-arm task (:mod:`equiform.sim.two_arm`) stores the ``robotwin`` layout instead of the
``robot0_*`` keys: ``left_endpose``/``right_endpose`` (T, 7) grip-site xyz + quaternion wxyz,
``left_gripper``/``right_gripper`` (T, 1) opening in [0, 1] (1 = open), ``action`` (T, 20) =
per arm (left, right) [pos 3, rot6d rows 6, commanded opening 1]. The root attribute
``rotation_encodings`` records the conventions, ``schema`` the preset to read the store with.

Episode attempt ``k`` resets with seed ``seed + k``; only successful attempts are written, in
seed order, and ``resume=True`` continues after the largest stored seed.

Reproducibility: the same ``seed`` gives a bit-identical store whatever ``workers`` is (measured:
``lift``, 3 episodes, 1 vs 1 vs 2 workers, every array byte-equal; an interrupted run completed
with ``--resume`` equals an uninterrupted one). An episode depends only on its reset seed: every
env is built with a fixed construction seed (robosuite draws model details such as Lift's cube
size when the env is built; unseeded, that differed per process and made 1e-4 m differences
that grew into different episode lengths), and :meth:`SimEnv.reset` seeds all per-episode draws.
What is not promised: equality across machines or library versions (MuJoCo, numpy, torch and the
GL rasterizer may round differently), and equality with stores written before this fix. The store writer makes an episode visible only once ``meta/episode_ends`` is rewritten, so
a killed run leaves a valid store (a half-written episode is dropped on resume).
Evaluation resets use seeds 100000 + i; keep ``seed + attempts`` below that.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing as mp
import os
import shutil
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from datamodules.store import ZarrEpisodeStore
from datamodules.store_repair import plan_repair
from datamodules.store_writer import EpisodeStoreWriter
from equiform.errors import (
    DatasetError,
    EquiFormError,
    UnknownTaskError,
    UserInputError,
)
from equiform.geometry.clouds import WorkspaceBox
from equiform.model.processor import action_to_raw
from equiform.model.schema import CLOUD_CROP_ATTR, ROTATION_ENCODINGS_ATTR, Schema
from equiform.progress import PlainProgress
from equiform.sim import pusht
from equiform.sim.actions import (
    SIM_SCHEMA as STORE_SCHEMA,  # what the single-arm stores hold (rot6d rows)
)
from equiform.sim.arms import layout_of
from equiform.sim.cloud_backends import DEFAULT_CLOUD_BACKEND, check_cloud_backend
from equiform.sim.scripted_experts import make_expert


SEED_KEY = "episode_seed"
EVAL_SEED_BASE = 100_000


@dataclass
class Episode:
    """One recorded expert episode (arrays ``(T, ...)``)."""

    seed: int
    success: bool
    data: dict[str, np.ndarray]
    states: np.ndarray | None = None  # (T, S) flattened MuJoCo states (HDF5 recorder)
    crop: WorkspaceBox | None = None  # the box the clouds were cropped to (the store's cloud_crop attribute)


def record_episode(env: Any, seed: int, with_states: bool = False, extra_steps: int = 0) -> Episode:
    """Run the task's scripted expert from ``reset(seed)``; record observation + action per step.

    The episode ends when the task is solved and the expert has finished its plan (then
    ``extra_steps`` more), or at the task's ``max_steps``. ``success`` = solved at the last step.
    """

    expert = make_expert(env.spec.name)
    keys = episode_keys(env.spec.name)
    obs = env.reset(seed)
    rows: dict[str, list[np.ndarray]] = collections.defaultdict(list)
    states: list[np.ndarray] = []
    remaining = extra_steps
    success = False
    for _ in range(env.max_steps):
        if with_states:
            states.append(env.get_state())
        action = expert.act(obs)
        for key in keys:
            if key in obs:
                rows[key].append(obs[key])
        rows["action"].append(action)
        obs = env.step(action)
        success = env.success()
        if success and expert.done:
            if remaining <= 0:
                break
            remaining -= 1
    data = {key: np.stack(v).astype(np.float32) for key, v in rows.items()}
    data[SEED_KEY] = np.full(len(rows["action"]), seed, dtype=np.int64)
    crop = getattr(getattr(env, "cloud", None), "box", None)
    return Episode(seed, success, data, np.stack(states) if with_states else None, crop)


# -- tasks: robosuite ones and Push-T (gym_pusht; never imports robosuite) ----------------------
def make_env(task: str, rgb: bool = False, cloud_backend: str = DEFAULT_CLOUD_BACKEND) -> Any:
    """The simulator of ``task`` with point clouds, as generation uses it."""

    if pusht.is_pusht(task):
        return pusht.make_env(task)
    from equiform.sim.env import (
        SimEnv,  # deferred: imports robosuite / MuJoCo (the sim extra)
    )

    return SimEnv(task, point_cloud=True, rgb=rgb, cloud_backend=cloud_backend)


def episode_keys(task: str) -> tuple[str, ...]:
    """The observation keys a recorded episode of ``task`` stores (besides the action)."""

    if pusht.is_pusht(task):
        return pusht.EPISODE_KEYS

    return layout_of(task_spec(task).env_class).episode_keys


def task_spec(task: str) -> Any:
    """The task's spec (``name``, ``max_steps``, ``cameras``); an unknown name lists the known ones."""

    if pusht.is_pusht(task):
        return pusht.PushTSpec(task)
    from equiform.sim.tasks import (
        get_task,  # deferred: imports robosuite / MuJoCo (the sim extra)
    )

    try:
        return get_task(task)
    except UnknownTaskError as err:
        raise UnknownTaskError(f"{err}; Push-T: {', '.join(pusht.PUSHT_TASKS)}") from None


def task_schema(task: str) -> Schema:
    """The schema of what ``task``'s simulator observes and its stores hold: the task's
    :class:`~equiform.sim.arms.ArmLayout` schema (mimicgen, robotwin for two arms), Push-T's planar one."""

    if pusht.is_pusht(task):
        return pusht.SCHEMA

    return layout_of(task_spec(task).env_class).schema


def task_schema_name(task: str) -> str:
    """The preset name of :func:`task_schema` (what a generated store records as ``schema``)."""

    if pusht.is_pusht(task):
        return "pusht"

    return layout_of(task_spec(task).env_class).schema_name


# -- worker processes ----------------------------------------------------------------------------
_WORKER_ENV: Any = None


def to_store_layout(data: dict[str, np.ndarray], schema: Schema = STORE_SCHEMA) -> dict[str, np.ndarray]:
    """A recorded episode with its actions in the store's convention (``schema``'s: rot6d as the
    first two ROWS, what the Diffusion Policy family stores); the simulator and the expert work in
    the policy's layout (columns)."""


    action = action_to_raw(schema, torch.from_numpy(data["action"].astype(np.float64)))
    return {**data, "action": action.numpy().astype(np.float32)}


def _worker_init(task: str, rgb: bool, cloud_backend: str = "render") -> None:
    global _WORKER_ENV

    torch.set_num_threads(1)  # one core per worker; FPS and rotations are tiny
    _WORKER_ENV = make_env(task, rgb, cloud_backend)


def _worker_run(seed: int) -> Episode:
    return record_episode(_WORKER_ENV, seed)


GENERATOR = "equiform data generate"  # the store attribute that marks a store this module wrote


def _check_resumable(path: Path, task: str, schema: Schema = STORE_SCHEMA) -> None:
    """Refuse (``DatasetError``, nothing written) a store that ``generate --resume`` must not touch:
    one not written by ``equiform data generate``, of another task, without ``data/episode_seed``,
    or inconsistent beyond the partial tail an interrupted append leaves."""

    plan = plan_repair(path)  # read-only
    what = "--resume appends to it and drops a partial episode, so it only resumes its own stores"
    if plan.attrs.get("generator") != GENERATOR:
        raise DatasetError(
            f"{str(path)!r}: cannot resume, the store was not written by `{GENERATOR}` (no generator attribute; "
            f"attributes {sorted(plan.attrs)}); {what}. Nothing was changed: choose another --out, or --overwrite to replace it"
        )
    if plan.attrs.get("task") not in (None, task):
        raise DatasetError(f"{str(path)!r}: cannot resume, the store holds task {plan.attrs.get('task')!r}, not {task!r}; "
                           "nothing was changed")
    if plan.lengths and SEED_KEY not in plan.lengths:
        raise DatasetError(f"{str(path)!r}: cannot resume, the store has no data/{SEED_KEY} (the reset seed of each "
                           f"episode, which says where to continue); {what}. Nothing was changed")
    if plan.attrs.get(ROTATION_ENCODINGS_ATTR) != schema.rotation_encodings():
        raise DatasetError(f"{str(path)!r}: cannot resume, the store records rotation encodings "
                           f"{plan.attrs.get(ROTATION_ENCODINGS_ATTR)} (none: written by an older version, with rot6d "
                           f"columns), this version writes {schema.rotation_encodings()}; appending would mix "
                           "conventions. Nothing was changed: generate into a new --out")
    refusal = plan.refusal()
    if refusal is not None:
        raise DatasetError(refusal)


def _store_seeds(path: Path) -> np.ndarray:
    store = ZarrEpisodeStore(path)
    if SEED_KEY not in store.available_keys():
        raise DatasetError(f"{str(path)!r}: cannot resume, the store has no data/{SEED_KEY} (not written by `{GENERATOR}`)")
    ends = store.episode_ends
    starts = np.concatenate([[0], ends[:-1]])
    return np.asarray(store.read_rows(SEED_KEY, starts), dtype=np.int64)


def generate(
    task: str,
    episodes: int,
    out: str | os.PathLike[str],
    seed: int = 0,
    workers: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    rgb: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
    cloud_backend: str = DEFAULT_CLOUD_BACKEND,
) -> int:
    """Write ``episodes`` successful expert demonstrations of ``task`` to the zarr store ``out``.

    Args:
        task: a registered task name.
        episodes: total successful episodes wanted in the store (with ``resume``, including those
            already there).
        out: the ``.zarr`` store path.
        seed: seed of the first attempt (attempt k uses ``seed + k``).
        workers: parallel worker processes (≤ 1 = in this process).
        resume: continue an existing (possibly interrupted) store.
        overwrite: replace an existing store.
        rgb: store xyz+rgb clouds.
        max_attempts: give up after this many attempts (default ``3 * episodes + 10``).
        progress: show a progress bar.
        cloud_backend: how the clouds' depth is found (``--cloud-backend``): ``"raycast"`` (the
            default: CPU rays against the collision geoms, no GL for xyz clouds) or ``"render"`` (GL
            depth images, what evaluation renders). Their clouds agree to < 0.5 mm (95th
            percentile, ``benchmarks/sim_benchmark.py --agreement``); recorded in the store
            attribute ``cloud_backend``.

    Returns:
        the number of episodes in the store afterwards.

    Raises:
        UserInputError: a bad argument, named by its CLI flag (``--episodes`` < 1, ``--seed`` < 0 or
            so large that the attempt seeds reach the evaluation seeds, ``--workers`` < 1, an existing
            ``--out`` without ``--resume``/``--overwrite``); raised before anything is created.
        GenerationError: fewer successful episodes than asked after ``max_attempts``. A store this
            call created is removed if it holds no episode; one with episodes is kept for ``--resume``
            (the message says which). Any other exception, Ctrl-C included, cleans up the same way.
    """


    spec = task_spec(task)  # unknown task: error listing the known ones, before any work
    schema = task_schema(task)
    if not pusht.is_pusht(task):  # Push-T clouds are keypoints (and MuJoCo is not needed)

        check_cloud_backend(cloud_backend)
    path = Path(out)
    # every argument is checked before anything is created; a new store is created only with the
    # first successful episode, so a refused or failed run leaves no store behind
    _check_arguments(episodes, path, seed, workers, resume, overwrite, max_attempts)
    creates_store = not (resume and path.exists())
    existed_before = os.path.lexists(path)
    start = seed
    if resume and path.exists():
        # validate everything before any write: a refused store stays byte-identical
        _check_resumable(path, spec.name, schema)
        # stores from before the ray caster have no attribute: they were rendered
        stored_backend = zarr.open_group(str(path), mode="r").attrs.get("cloud_backend", "render")
        if stored_backend != cloud_backend and not pusht.is_pusht(spec.name):  # Push-T clouds are keypoints
            raise UserInputError(f"--cloud-backend {cloud_backend}: --out {str(path)!r} holds clouds from the "
                                 f"{stored_backend!r} backend; resuming would mix the two in one store. Nothing was "
                                 f"changed: pass --cloud-backend {stored_backend} to continue it")
        writer = EpisodeStoreWriter(path, resume=True)  # drops (and logs) only a partial episode
        if writer.num_episodes:
            start = int(_store_seeds(path).max()) + 1
    else:
        writer = None  # created with the first successful episode (below)
    have = writer.num_episodes if writer is not None else 0
    if have >= episodes:
        return have
    max_attempts = max_attempts if max_attempts is not None else default_attempts(episodes - have)
    _check_seed_range(start, max_attempts, resumed=not creates_store)


    bar = Progress(TextColumn(f"generate {spec.name}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                   TimeElapsedColumn(), TimeRemainingColumn(), disable=not progress)
    attempts = failures = 0

    plain = PlainProgress(f"generate {spec.name}", episodes, enabled=None if progress else False)
    try:
        with bar:
            bar_task = bar.add_task("", total=episodes, completed=have, info="")
            for episode in _episodes(spec.name, start, max_attempts, workers, rgb, cloud_backend):
                attempts += 1
                if episode.success:
                    with _signals_deferred():
                        if writer is None:
                            writer = EpisodeStoreWriter(path, overwrite=overwrite)
                            group = zarr.open_group(str(path), mode="r+")
                            if pusht.is_pusht(spec.name):
                                attrs = pusht.store_attributes(spec.name, seed)
                            else:
                                attrs = {"task": spec.name, "schema": task_schema_name(spec.name),
                                         "cameras": list(spec.cameras), "seed": seed, "cloud_backend": cloud_backend}
                            if episode.crop is not None:
                                attrs[CLOUD_CROP_ATTR] = episode.crop.as_attribute()
                            group.attrs.update({**attrs, "generator": GENERATOR,
                                                ROTATION_ENCODINGS_ATTR: schema.rotation_encodings()})
                        # Push-T episodes are already in the store's layout (no rotation to convert)
                        writer.append(episode.data if pusht.is_pusht(spec.name) else to_store_layout(episode.data, schema))
                    have += 1
                else:
                    failures += 1
                bar.update(bar_task, completed=have, info=f"failed {failures}/{attempts}")
                plain.update(have, f"failed {failures}/{attempts}")
                if have >= episodes:
                    break
    except BaseException as err:  # includes Ctrl-C / SIGTERM (KeyboardInterrupt, SystemExit)
        kept = _leave_no_empty_store(path, writer, creates_store, existed_before)
        if kept:
            err.add_note(f"--out {str(path)!r} keeps its {kept} episode(s); run the same command with --resume to continue it")
        raise
    if have < episodes:
        kept = _leave_no_empty_store(path, writer, creates_store, existed_before)
        seeds = f"seeds {start}..{start + attempts - 1}"
        if kept:
            raise GenerationError(
                f"{spec.name}: only {have}/{episodes} successful episodes (--episodes) after {attempts} attempts ({seeds}); "
                f"--out {str(path)!r} keeps the {kept} episode(s): run the same command with --resume to try the next seeds"
            )
        raise GenerationError(
            f"{spec.name}: no successful episode in {attempts} attempts ({seeds}); nothing was written to --out "
            f"{str(path)!r}; try another --seed, or check the expert with `equiform eval --checkpoint expert --task {spec.name}`"
        )
    return have


def default_attempts(episodes: int) -> int:
    """Attempts allowed for ``episodes`` more successful episodes (the expert rarely fails)."""
    return 3 * episodes + 10


class GenerationError(EquiFormError, RuntimeError):
    """Generation ran but produced fewer successful episodes than ``--episodes``."""


class OutputExistsError(UserInputError, FileExistsError):
    """``--out`` exists and neither ``--resume`` nor ``--overwrite`` was given."""


def _check_arguments(episodes: int, path: Path, seed: int, workers: int, resume: bool, overwrite: bool,
                     max_attempts: int | None) -> None:
    """Refuse bad arguments with a :class:`UserInputError` naming the CLI flag, before anything is
    created. The seed range of a fresh store is checked here too (a resumed store's start seed is
    known only once its stored seeds are read)."""
    for flag, value in (("--episodes", episodes), ("--seed", seed), ("--workers", workers)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise UserInputError(f"{flag} must be an integer, got {value!r}")
    if episodes < 1:
        raise UserInputError(f"--episodes must be >= 1 (successful episodes wanted in the store), got {episodes}")
    if seed < 0:
        raise UserInputError(f"--seed must be >= 0 (numpy reset seeds are non-negative), got {seed}")
    if workers < 1:
        raise UserInputError(f"--workers must be >= 1 (1 = generate in this process), got {workers}")
    if max_attempts is not None and max_attempts < 1:
        raise UserInputError(f"max_attempts must be >= 1 (or None for {default_attempts(episodes)}), got {max_attempts}")
    if resume and overwrite:
        raise UserInputError(f"--resume and --overwrite contradict each other for --out {str(path)!r}; pass only one")
    if os.path.lexists(path) and not (resume or overwrite):
        raise OutputExistsError(f"--out {str(path)!r} already exists; pass --resume to continue it, --overwrite to replace "
                                "it, or choose another --out")
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UserInputError(f"--out {str(path)!r}: {str(parent)!r} is not a directory; choose an --out inside a directory")
    if not (resume and path.exists()):
        _check_seed_range(seed, max_attempts if max_attempts is not None else default_attempts(episodes), resumed=False)


def _check_seed_range(start: int, attempts: int, resumed: bool) -> None:
    """Attempt seeds ``start .. start + attempts - 1`` must stay below the evaluation seeds."""
    last = start + attempts - 1
    if last < EVAL_SEED_BASE:
        return
    where = f"the store's next seed is {start}" if resumed else f"--seed {start}"
    raise UserInputError(
        f"{where} with up to {attempts} attempts uses reset seeds {start}..{last}, which reach the evaluation seeds "
        f"({EVAL_SEED_BASE}+, `equiform eval`); training on them would leak the test set. Use --seed <= "
        f"{max(0, EVAL_SEED_BASE - attempts)}" + (" or a new --out" if resumed else "")
    )


def _leave_no_empty_store(path: Path, writer: Any, creates_store: bool, existed_before: bool) -> int:
    """After a failed run: remove a store this call created if it holds no episode (it would make
    the re-run fail with "already exists"); return the number of episodes kept (0 = none left)."""
    if not creates_store:
        return writer.num_episodes if writer is not None else 0  # the user's store: never removed
    if writer is not None and writer.num_episodes > 0:
        return writer.num_episodes
    if writer is not None or (not existed_before and os.path.lexists(path)):
        # an empty store from this call, or what a store creation that failed half-way left
        shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    return 0


@contextlib.contextmanager
def _signals_deferred():
    """Hold Ctrl-C / SIGTERM while one episode is appended, so they stop the run between
    episodes (a SIGKILL mid-append still leaves a store that ``resume=True`` repairs)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, signals)


def _episodes(task: str, start: int, max_attempts: int, workers: int, rgb: bool, cloud_backend: str = "render"):
    """Episodes for seeds ``start, start + 1, ...`` in seed order (a generator; closing it stops the workers)."""
    if workers <= 1:
        env = make_env(task, rgb, cloud_backend)
        try:
            for k in range(max_attempts):
                yield record_episode(env, start + k)
        finally:
            env.close()
        return
    # spawn: fresh interpreters (no inherited GL contexts or torch thread pools)
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(task, rgb, cloud_backend))
    try:
        pending: collections.deque = collections.deque()
        next_k = 0
        while next_k < max_attempts or pending:
            # a bounded window of outstanding seeds keeps every worker busy without over-running
            while next_k < max_attempts and len(pending) < 2 * workers:
                pending.append(pool.apply_async(_worker_run, (start + next_k,)))
                next_k += 1
            yield pending.popleft().get()
    finally:
        pool.terminate()
        pool.join()
