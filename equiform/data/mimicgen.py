"""robomimic / MimicGen HDF5 ⇄ our simulation.

Layout read and written (robomimic)::

    data                       attrs: env_args (JSON: {"env_name": "Stack_D1", "type": 1, "env_kwargs": {...}}), total
    data/demo_<i>              attrs: num_samples, model_file (MJCF XML string)
    data/demo_<i>/states       (T, 1 + nq + nv) flattened MuJoCo states [time, qpos, qvel] before each action
    data/demo_<i>/actions      (T, 7) delta OSC_POSE commands in [-1, 1] (see equiform.sim.actions)

:func:`convert_hdf5` replays each demo's states in the task's model, renders the same point
clouds as ``equiform data generate`` and converts the delta actions to absolute 10-D pose
actions at the recorded end-effector pose, writing the ``mimicgen`` schema (plus
``source_demo``, the demo index). The per-demo ``model_file`` is not re-loaded: states are
replayed into our task model, which must have the same state layout (a different ``states``
width is an error naming both widths); only the poses of the task's fixed bodies that are not in
the state (Square D2's peg) are read from it. :func:`write_robomimic_hdf5` records
scripted-expert episodes in this layout (for tests and for users of robomimic tools).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import re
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
)

from datamodules.store_writer import EpisodeStoreWriter
from equiform.errors import UserInputError
from equiform.model.schema import ROTATION_ENCODINGS_ATTR
from equiform.sim.actions import (
    EEF_POS_KEY,
    EEF_QUAT_KEY,
    EPISODE_KEYS,
    delta_from_pose_action,
    pose_action_from_delta,
)
from equiform.sim.generate import STORE_SCHEMA, record_episode, to_store_layout

DEMO_RE = re.compile(r"^demo_(\d+)$")


def _open(src: str | os.PathLike[str]) -> Any:
    import h5py  # deferred: optional dependency h5py (the sim / robotwin extras)

    try:
        return h5py.File(str(src), "r")
    except (OSError, ValueError) as err:
        raise UserInputError(f"{str(src)!r}: cannot read as HDF5 ({err})") from err


def read_layout(src: str | os.PathLike[str]) -> tuple[str, list[str]]:
    """Validate a robomimic-layout file; return (robomimic env name, demo names in index order)."""
    with _open(src) as f:
        if "data" not in f:
            hint = "; it looks like a RoboTwin 2.0 episode: pass --format robotwin2" if "endpose" in f else ""
            raise UserInputError(f"{str(src)!r}: no 'data' group; expected the robomimic layout data/demo_<i>/{{states, actions}}"
                                 + hint)
        data = f["data"]
        if "env_args" not in data.attrs:
            raise UserInputError(f"{str(src)!r}: data.attrs has no 'env_args' (JSON with env_name); has {sorted(data.attrs)}")
        try:
            env_name = json.loads(data.attrs["env_args"])["env_name"]
        except (ValueError, KeyError, TypeError) as err:
            raise UserInputError(f"{str(src)!r}: data.attrs['env_args'] is not JSON with an 'env_name' ({err})") from err
        demos = sorted((k for k in data.keys() if DEMO_RE.match(k)), key=lambda k: int(DEMO_RE.match(k).group(1)))
        if not demos:
            raise UserInputError(f"{str(src)!r}: 'data' holds no demo_<i> groups; has {sorted(data.keys())[:10]}")
        for name in demos:
            demo = data[name]
            for key in ("states", "actions"):
                if key not in demo:
                    raise UserInputError(f"{str(src)!r}: data/{name} has no {key!r}; has {sorted(demo.keys())}")
            states, actions = demo["states"], demo["actions"]
            if actions.ndim != 2 or actions.shape[1] != 7:
                raise UserInputError(f"{str(src)!r}: data/{name}/actions must be (T, 7) delta OSC_POSE, got {actions.shape}")
            if states.ndim != 2 or states.shape[0] != actions.shape[0]:
                raise UserInputError(
                    f"{str(src)!r}: data/{name}/states must be (T, S) with T = {actions.shape[0]} (actions), got {states.shape}"
                )
            if "model_file" not in demo.attrs:
                raise UserInputError(f"{str(src)!r}: data/{name} has no 'model_file' attribute (MJCF XML)")
    return env_name, demos


def convert_demo(env: Any, states: np.ndarray, actions: np.ndarray, index: int) -> dict[str, np.ndarray]:
    """Replay one demo; ``(T, ...)`` arrays in the mimicgen schema."""

    expected = env.get_state().shape[0]
    if states.shape[1] != expected:
        raise UserInputError(
            f"demo_{index}: states have width {states.shape[1]} but task {env.spec.name!r} has {expected} "
            "(1 + nq + nv); the file was recorded with a different model"
        )
    rows: dict[str, list[np.ndarray]] = {k: [] for k in (*EPISODE_KEYS, "action")}
    for state, delta in zip(states, actions):
        env.set_state(state)
        obs = env.observe()
        for k in EPISODE_KEYS:
            rows[k].append(obs[k])
        rows["action"].append(pose_action_from_delta(delta, obs[EEF_POS_KEY], obs[EEF_QUAT_KEY]))
    out = to_store_layout({k: np.stack(v).astype(np.float32) for k, v in rows.items()})
    out["source_demo"] = np.full(states.shape[0], index, dtype=np.int64)
    return out


_WORKER: dict[str, Any] = {}


def _worker_init(src: str, task: str, rgb: bool) -> None:
    from equiform.sim.env import (
        SimEnv,  # deferred: imports robosuite / MuJoCo (the sim extra)
    )

    torch.set_num_threads(1)
    _WORKER["src"] = src
    _WORKER["env"] = SimEnv(task, point_cloud=True, rgb=rgb)


def _worker_convert(name: str) -> dict[str, np.ndarray]:
    with _open(_WORKER["src"]) as f:
        demo = f["data"][name]
        states, actions = np.asarray(demo["states"]), np.asarray(demo["actions"])
        model_file = demo.attrs["model_file"]
    # fixtures outside the state vector (Square D2's peg) take the demo's recorded poses
    _WORKER["env"].apply_model_file(model_file.decode() if isinstance(model_file, bytes) else str(model_file))
    return convert_demo(_WORKER["env"], states, actions, int(DEMO_RE.match(name).group(1)))


def convert_hdf5(
    src: str | os.PathLike[str],
    out: str | os.PathLike[str],
    workers: int = 1,
    overwrite: bool = False,
    rgb: bool = False,
    max_demos: int | None = None,
    progress: bool = True,
) -> int:
    """Convert a robomimic/MimicGen HDF5 file to a zarr store; returns the number of episodes."""

    from equiform.sim.tasks import (
        task_from_robomimic_name,  # deferred: imports robosuite / MuJoCo (the sim extra)
    )

    env_name, demos = read_layout(src)
    spec = task_from_robomimic_name(env_name)
    demos = demos[:max_demos] if max_demos else demos
    writer = EpisodeStoreWriter(out, overwrite=overwrite)
    zarr.open_group(str(out), mode="r+").attrs.update(
        {"task": spec.name, "schema": "mimicgen", "source": str(src), "source_env_name": env_name,
         "generator": "equiform data convert", ROTATION_ENCODINGS_ATTR: STORE_SCHEMA.rotation_encodings()})
    bar = Progress(TextColumn(f"convert {Path(src).name}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   disable=not progress)
    with bar:
        t = bar.add_task("", total=len(demos))
        if workers <= 1:
            _worker_init(str(src), spec.name, rgb)
            try:
                for name in demos:
                    writer.append(_worker_convert(name))
                    bar.advance(t)
            finally:
                _WORKER.pop("env").close()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init, initargs=(str(src), spec.name, rgb)) as pool:
                for episode in pool.imap(_worker_convert, demos):  # in demo order
                    writer.append(episode)
                    bar.advance(t)
    return writer.num_episodes


def write_robomimic_hdf5(path: str | os.PathLike[str], task: str, seeds: list[int]) -> list[int]:
    """Record scripted-expert episodes of ``task`` in the robomimic layout (delta actions, states).

    Returns the seeds whose episodes succeeded (only those are written, as demo_0, demo_1, ...).
    """
    import h5py  # deferred: optional dependency h5py (the sim / robotwin extras)

    from equiform.sim.env import (
        SimEnv,  # deferred: imports robosuite / MuJoCo (the sim extra)
    )

    spec_env = SimEnv(task, point_cloud=False)
    kept: list[int] = []
    try:
        with h5py.File(str(path), "w") as f:
            data = f.create_group("data")
            env_name = spec_env.spec.robomimic_names[0]
            data.attrs["env_args"] = json.dumps({"env_name": env_name, "type": 1,
                                                 "env_kwargs": {"robots": ["Panda"], "control_freq": 20}})
            total = 0
            for seed in seeds:
                ep = record_episode(spec_env, seed, with_states=True)
                if not ep.success:
                    continue
                d = ep.data
                deltas = np.stack([
                    np.clip(delta_from_pose_action(a, p, q), -1.0, 1.0)
                    for a, p, q in zip(d["action"].astype(np.float64), d[EEF_POS_KEY].astype(np.float64),
                                       d[EEF_QUAT_KEY].astype(np.float64))
                ])
                g = data.create_group(f"demo_{len(kept)}")
                g.create_dataset("states", data=ep.states)
                g.create_dataset("actions", data=deltas)
                g.attrs["num_samples"] = len(deltas)
                g.attrs["model_file"] = spec_env.model_xml()
                total += len(deltas)
                kept.append(seed)
            data.attrs["total"] = total
    finally:
        spec_env.close()
    return kept
