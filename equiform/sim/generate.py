"""Scripted demonstrations → zarr episode store in the ``mimicgen`` schema.

Stored keys (``data/<key>``, float32 unless noted), one row per control step::

    point_cloud          (T, 1024, 3|6)   world frame (+ rgb with ``rgb=True``)
    robot0_eef_pos       (T, 3)
    robot0_eef_quat      (T, 4)           grip-site orientation, xyzw
    robot0_gripper_qpos  (T, 2)
    action               (T, 10)          absolute [pos, rot6d, gripper], world frame
    episode_seed         (T,) int64       the reset seed of the episode (for --resume)

Episode attempt ``k`` resets with seed ``seed + k``; only successful attempts are written, in
seed order, so a run is reproducible and ``resume=True`` continues after the largest stored
seed. The store writer makes an episode visible only once ``meta/episode_ends`` is rewritten, so
a killed run leaves a valid store (a half-written episode is dropped on resume).
Evaluation resets use seeds 100000 + i; keep ``seed + attempts`` below that.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing as mp
import os
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

EPISODE_KEYS = ("point_cloud", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
SEED_KEY = "episode_seed"
EVAL_SEED_BASE = 100_000


@dataclass
class Episode:
    """One recorded expert episode (arrays ``(T, ...)``)."""

    seed: int
    success: bool
    data: dict[str, np.ndarray]
    states: np.ndarray | None = None  # (T, S) flattened MuJoCo states (HDF5 recorder)


def record_episode(env: Any, seed: int, with_states: bool = False, extra_steps: int = 0) -> Episode:
    """Run the task's scripted expert from ``reset(seed)``; record observation + action per step.

    The episode ends when the task is solved and the expert has finished its plan (then
    ``extra_steps`` more), or at the task's ``max_steps``. ``success`` = solved at the last step.
    """
    from equiform.sim.experts import WaypointExpert

    expert = WaypointExpert(env.spec.name)
    obs = env.reset(seed)
    rows: dict[str, list[np.ndarray]] = collections.defaultdict(list)
    states: list[np.ndarray] = []
    remaining = extra_steps
    success = False
    for _ in range(env.max_steps):
        if with_states:
            states.append(env.get_state())
        action = expert.act(obs)
        for key in EPISODE_KEYS:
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
    return Episode(seed, success, data, np.stack(states) if with_states else None)


# -- worker processes ----------------------------------------------------------------------------
_WORKER_ENV: Any = None


def _worker_init(task: str, rgb: bool) -> None:
    global _WORKER_ENV
    import torch

    torch.set_num_threads(1)  # one core per worker; FPS and rotations are tiny
    from equiform.sim.env import SimEnv

    _WORKER_ENV = SimEnv(task, point_cloud=True, rgb=rgb)


def _worker_run(seed: int) -> Episode:
    return record_episode(_WORKER_ENV, seed)


def _store_seeds(path: Path) -> np.ndarray:
    from datamodules.store import ZarrEpisodeStore

    store = ZarrEpisodeStore(path)
    if SEED_KEY not in store.available_keys():
        raise ValueError(f"{str(path)!r}: cannot resume, the store has no data/{SEED_KEY} (not written by `equiform data generate`)")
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

    Returns:
        the number of episodes in the store afterwards.
    """
    import zarr

    from datamodules.store import EpisodeStoreWriter
    from equiform.sim.tasks import get_task

    spec = get_task(task)  # unknown task: error listing the known ones, before any work
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    path = Path(out)
    start = seed
    if resume and path.exists():
        writer = EpisodeStoreWriter(path, resume=True)
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
        if attrs.get("task") not in (None, spec.name):
            raise ValueError(f"{str(path)!r}: cannot resume, the store holds task {attrs.get('task')!r}, not {spec.name!r}")
        if writer.num_episodes:
            start = int(_store_seeds(path).max()) + 1
    else:
        writer = EpisodeStoreWriter(path, overwrite=overwrite)
        group = zarr.open_group(str(path), mode="r+")
        group.attrs.update({"task": spec.name, "schema": "mimicgen", "cameras": list(spec.cameras),
                            "seed": seed, "generator": "equiform data generate"})
    have = writer.num_episodes
    if have >= episodes:
        return have
    max_attempts = max_attempts if max_attempts is not None else 3 * (episodes - have) + 10
    if start + max_attempts > EVAL_SEED_BASE:
        raise ValueError(f"seeds {start}..{start + max_attempts} would reach the evaluation seeds ({EVAL_SEED_BASE}+); use a smaller --seed")

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(TextColumn(f"generate {spec.name}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                   TimeElapsedColumn(), TimeRemainingColumn(), disable=not progress)
    attempts = failures = 0
    with bar:
        bar_task = bar.add_task("", total=episodes, completed=have, info="")
        for episode in _episodes(spec.name, start, max_attempts, workers, rgb):
            attempts += 1
            if episode.success:
                with _signals_deferred():
                    writer.append(episode.data)
                have += 1
            else:
                failures += 1
            bar.update(bar_task, completed=have, info=f"failed {failures}/{attempts}")
            if have >= episodes:
                break
    if have < episodes:
        raise RuntimeError(f"{spec.name}: only {have}/{episodes} successful episodes after {attempts} attempts (seeds {start}..)")
    return have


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


def _episodes(task: str, start: int, max_attempts: int, workers: int, rgb: bool):
    """Episodes for seeds ``start, start + 1, ...`` in seed order (a generator; closing it stops the workers)."""
    if workers <= 1:
        from equiform.sim.env import SimEnv

        env = SimEnv(task, point_cloud=True, rgb=rgb)
        try:
            for k in range(max_attempts):
                yield record_episode(env, start + k)
        finally:
            env.close()
        return
    # spawn: fresh interpreters (no inherited GL contexts or torch thread pools)
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(task, rgb))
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
