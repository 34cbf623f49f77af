"""Rollout evaluation of a policy in simulation, with observation noise and rigid perturbations.

The authors' protocol: episode ``i`` resets with seed ``100000 + i``; it runs until the task is
solved or ``max_steps`` control steps (the task's, as the authors set it); success = solved at any step.
``first_seed`` (``equiform eval --first-seed S``) moves the initial states to seeds ``S + i`` and
changes nothing else (the perturbations and the policy's sampling noise depend on ``seed`` and
``i``); a range that overlaps the seeds the policy's training store was generated with (where the
store records them, ``data/episode_seed``) is reported with a warning.

Perturbations (each episode draws its own from ``seed`` and the episode index):

- ``noise_std``: i.i.d. Gaussian noise (metres) on every point coordinate of every frame;
- ``obs_rotate_deg``: the observation is expressed in a moved frame, ``x' = R x + t`` with ``R`` a
  yaw uniform in ±D and ``t`` uniform in ±``obs_translate`` per axis, applied to the cloud, the
  end-effector pose(s) (every arm of a two-arm task, one shared frame) and the privileged object
  poses alike; predicted actions (in that frame, every arm's) are
  mapped back, ``p = Rᵀ (p' - t)``, ``R_goal = Rᵀ R'_goal``, before execution. An equivariant
  policy (or the scripted expert, which plans from the poses it is given) is unaffected;
- ``partial``: a fraction P of the points is corrupted, a third each: cropped (the points
  nearest to a random point, a missing region), dropped (random points), and replaced by
  outliers inserted uniformly in the cloud's bounding box; removed points are refilled with
  duplicates so the cloud keeps its size; every frame draws its own;
- ``drop_camera``: physical partial visibility, as a camera rig gives it: the cloud is fused
  without one camera (a name, or ``"random"``: one of the task's cameras drawn per episode), so
  what only that camera saw is missing, for the whole episode;
- ``layout_yaw``: physical: the object layout is rotated about the table centre by a yaw in
  [LO, HI] degrees after the seeded placement (see :class:`equiform.sim.env.SimEnv`).
"""

from __future__ import annotations

import collections
import math
import multiprocessing as mp
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torchmetrics
import yaml
import zarr
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)

from equiform.errors import CheckpointError, UserInputError
from equiform.evaluation.remote import RemotePolicy
from equiform.io.entries import HUB_PREFIX, ZOO_PREFIX, is_zoo_name, resolve
from equiform.io.weights import WEIGHTS_FILENAME
from equiform.model.processor import (
    action_from_raw,
    inverse_motion,
    move_points,
    move_rotations,
    transform_action,
    transform_observation,
)
from equiform.model.schema import Schema
from equiform.progress import PlainProgress
from equiform.render.video import check_video_writer, write_video
from equiform.rng import episode_generator_seed
from equiform.runtime import inference_threads
from equiform.sim import pusht
from equiform.sim.actions import CLOUD_KEY, SIM_SCHEMA
from equiform.sim.cloud_backends import check_cloud_backend
from equiform.sim.generate import EVAL_SEED_BASE, SEED_KEY, task_schema, task_spec
from equiform.sim.geometry_np import yaw_matrix_np
from equiform.sim.scripted_experts import make_expert
from equiform.zoo.loading import load_trained

EXPERT = "expert"
VIDEO_FPS = 20  # one frame per control step (equiform.sim.tasks.CONTROL_FREQ, 20 Hz): real time


class SuccessRate(torchmetrics.Metric):
    """Fraction of successful episodes (sums across processes under DDP)."""

    full_state_update = False

    def __init__(self) -> None:
        super().__init__()
        self.add_state("successes", default=torch.tensor(0.0), dist_reduce_fx="sum")
        self.add_state("episodes", default=torch.tensor(0.0), dist_reduce_fx="sum")

    def update(self, success: torch.Tensor) -> None:  # (E,) bool
        self.successes += success.float().sum()
        self.episodes += success.numel()

    def compute(self) -> torch.Tensor:
        return self.successes / self.episodes.clamp(min=1)


@dataclass
class EvalConfig:
    task: str
    checkpoint: str = EXPERT
    episodes: int = 50
    workers: int = 1
    max_steps: int | None = None
    noise_std: float = 0.0
    obs_rotate_deg: float = 0.0
    obs_yaw_deg: float | None = None
    obs_translate: float = 0.1
    partial: float = 0.0
    layout_yaw: tuple[float, float] | None = None
    drop_camera: str | None = None
    first_seed: int = EVAL_SEED_BASE
    seed: int = 0
    video: str | None = None
    cloud_backend: str = "raycast"
    server: str | None = None  # HOST:PORT of `equiform serve`: the same rollouts through its client

    def check(self) -> None:
        """Refuse out-of-range settings before any simulation: a ``UserInputError`` naming the
        ``equiform eval`` flag and its range."""

        def finite(flag: str, value: float) -> None:
            if not math.isfinite(value):
                raise UserInputError(f"{flag} must be a finite number, got {value}")

        if self.episodes < 1:
            raise UserInputError(f"--episodes must be >= 1 (initial states to evaluate), got {self.episodes}")
        if self.workers < 1:
            raise UserInputError(f"--workers must be >= 1 (1 = roll out in this process), got {self.workers}")
        if self.max_steps is not None and self.max_steps < 1:
            raise UserInputError(f"--max-steps must be >= 1 (or left out for the task's own limit), got {self.max_steps}")
        for flag, value in (("--noise-std", self.noise_std), ("--obs-rotate-deg", self.obs_rotate_deg),
                            ("--obs-translate", self.obs_translate), ("--partial", self.partial)):
            finite(flag, value)
        if self.noise_std < 0:
            raise UserInputError(f"--noise-std must be >= 0 (metres of Gaussian point noise), got {self.noise_std}")
        if self.obs_yaw_deg is not None:
            finite("--obs-yaw-deg", self.obs_yaw_deg)
            if self.obs_rotate_deg > 0:
                raise UserInputError("--obs-yaw-deg (a fixed angle) and --obs-rotate-deg (a uniform draw) exclude each other; pass one")
        if not 0.0 <= self.obs_rotate_deg <= 180.0:
            raise UserInputError(f"--obs-rotate-deg must be in [0, 180] (the yaw range ±D), got {self.obs_rotate_deg}")
        if self.obs_translate < 0:
            raise UserInputError(f"--obs-translate must be >= 0 (metres per axis), got {self.obs_translate}")
        if not 0.0 <= self.partial < 1.0:
            raise UserInputError(f"--partial must be in [0, 1) (fraction of corrupted points), got {self.partial}")
        if self.first_seed < 0:
            raise UserInputError(f"--first-seed must be >= 0 (initial state i resets with seed S + i), got {self.first_seed}")

        if self.drop_camera is not None:
            if pusht.is_pusht(self.task):
                raise UserInputError("--drop-camera: Push-T clouds are keypoints, not camera views; use --partial")
            cameras = task_cameras(self.task)
            if self.drop_camera != "random" and self.drop_camera not in cameras:
                raise UserInputError(f"--drop-camera {self.drop_camera!r}: not a camera of {self.task}; "
                                     f"pass one of {list(cameras)} or 'random'")

        if not pusht.is_pusht(self.task):  # Push-T clouds are keypoints (no MuJoCo)

            check_cloud_backend(self.cloud_backend)

        if self.layout_yaw is not None and pusht.is_pusht(self.task):
            raise UserInputError("--layout-yaw rotates a robosuite object layout; Push-T has none (its goal is fixed "
                                 "in the world); use --obs-rotate-deg for a moved observation frame")
        if self.layout_yaw is not None:
            lo, hi = self.layout_yaw
            finite("--layout-yaw", lo)
            finite("--layout-yaw", hi)
            if lo > hi:
                raise UserInputError(f"--layout-yaw LO HI needs LO <= HI, got {lo} {hi}; pass them in increasing order")
        if self.video:

            check_video_writer(f"--video {self.video!r}")


class RolloutPolicy(Protocol):
    """What a rollout needs: ``reset(episode)`` before each episode (its index: a sampling policy
    reseeds from it, so an episode's actions do not depend on which worker ran the episodes before
    it), ``act(history)`` → ``(n, 10 * arms)`` actions."""

    def reset(self, episode: int = 0) -> None: ...

    def act(self, history: dict[str, np.ndarray]) -> np.ndarray: ...


class ExpertPolicy:
    """The task's scripted expert as a policy: plans from the poses in the observation it is given."""

    n_obs_steps = 1

    def __init__(self, task: str) -> None:
        self.expert = make_expert(task)

    def reset(self, episode: int = 0) -> None:
        self.expert.reset()

    def act(self, history: dict[str, np.ndarray]) -> np.ndarray:
        return self.expert.act({k: v[-1] for k, v in history.items()})[None]  # the newest observation


#: Threads of the policy during rollouts. Matmul results depend on the thread count in their last
#: bits and a rollout amplifies them (lift/full: episode lengths differ by a step or two between 1 and
#: 2 threads), so one fixed count makes `equiform eval` give the same per-episode results whatever
#: OMP_NUM_THREADS says; run episodes in parallel with --workers instead.
EVAL_THREADS = 1


class CheckpointPolicy:
    """An :class:`~equiform.model.policy.EquiFormPolicy` (loaded weights-only, or a live module)."""

    def __init__(self, policy: Any, task: str, generator_seed: int = 0) -> None:
        check_action_layout(policy, task)
        self.policy = policy.eval()
        self.n_obs_steps = int(policy.n_obs_steps)
        self.generator_seed = generator_seed
        self.generator = torch.Generator().manual_seed(generator_seed)

    def reset(self, episode: int = 0) -> None:
        # the sampling noise of episode i comes from (seed, i) only: --workers does not change results
        self.generator.manual_seed(episode_generator_seed(self.generator_seed, episode))

    @torch.no_grad()
    def act(self, history: dict[str, np.ndarray]) -> np.ndarray:
        """``history``: per key ``(To, ...)`` numpy arrays → ``(n_action_steps, D)`` float64 actions."""
        keys = self.policy.schema.observation_keys()
        missing = [k for k in keys if k not in history]
        if missing:
            raise UserInputError(f"rollout observation lacks keys {missing} that the policy's schema reads (has {sorted(history)})")
        # shapes, dtypes and lengths are validated by predict_action (clear errors, no broadcasting)
        obs = {k: np.asarray(history[k], dtype=np.float32) for k in keys}
        with inference_threads(EVAL_THREADS):
            raw = self.policy.predict_action(obs, generator=self.generator)  # in the training store's convention
        return action_from_raw(self.policy.schema, raw, dtype=torch.float64).numpy()  # what the simulator executes


def check_action_layout(policy: Any, task: str) -> None:
    """A policy must output the task's actions: per arm 10-D [pos, rot6d, gripper] (10 for the
    single-arm tasks, 20 for the two-arm ones; Push-T: the planar pusher target, the ``pusht``
    schema's layout), and read only observation keys the task provides."""
    schema = policy.schema

    if pusht.is_pusht(task):
        want = pusht.SCHEMA
        if schema.action_layout != want.action_layout or not set(schema.observation_keys()) <= set(want.observation_keys()):
            raise UserInputError(
                f"checkpoint does not fit task {task!r}: the policy's actions are {schema.action_layout.describe()} "
                f"reading {schema.observation_keys()}; Push-T needs {want.action_layout.describe()} reading "
                f"{want.observation_keys()} (the pusht schema)"
            )
        return
    provided = task_schema(task)
    if schema.num_arms != provided.num_arms or schema.action_dim != provided.action_dim:
        arms = f"{provided.num_arms} arm{'s' if provided.num_arms > 1 else ''}"
        per_arm = "[pos 3, rot6d 6, gripper 1]" if provided.num_arms == 1 else "per arm [pos 3, rot6d 6, gripper 1]"
        raise UserInputError(
            f"checkpoint action layout does not match task {task!r}: the policy has {schema.num_arms} arm(s) and "
            f"action_dim {schema.action_dim}; the task needs {arms} and action_dim {provided.action_dim} ({per_arm})"
        )
    missing = [k for k in schema.observation_keys() if k not in provided.observation_keys()]
    if missing:
        raise UserInputError(f"checkpoint reads observation keys {missing} that task {task!r} does not provide "
                             f"(it provides {provided.observation_keys()})")


def load_policy(checkpoint: str, task: str, seed: int = 0, allowed_modules: list[str] | None = None,
                server: str | None = None) -> RolloutPolicy:
    """``--checkpoint`` → a rollout policy: ``expert``, a Lightning ``*.ckpt``, a zoo entry
    (``zoo:<task>/<variant>``, ``hf:<owner>/<repo>``, or a folder holding ``model.safetensors``;
    refused when it was trained on another task) or a ``*.safetensors`` file; with ``server``, the
    policy ``equiform serve`` holds there (:class:`~equiform.evaluation.remote.RemotePolicy`).

    Loaded by :func:`equiform.zoo.loading.load_trained` (no pickled code, allow-listed imports only,
    finite tensors, content hashes verified); a refusal is a ``CheckpointError`` naming the flag and the file.
    """
    if server is not None:
        check_action_layout(remote := RemotePolicy(server, seed), task)
        return remote
    if checkpoint == EXPERT:
        return ExpertPolicy(task)
    path = Path(checkpoint)
    named = checkpoint.startswith((ZOO_PREFIX, HUB_PREFIX)) or (path.is_dir() and (path / WEIGHTS_FILENAME).is_file())
    if not named and path.suffix != ".safetensors" and not path.is_file():
        raise UserInputError(f"--checkpoint {checkpoint!r}: no such file (or pass `{EXPERT}` for the scripted expert)")
    try:
        policy, trained_on = load_trained(checkpoint, allowed_modules=allowed_modules)
    except CheckpointError as err:
        raise CheckpointError(f"--checkpoint: {err}") from err
    if trained_on is not None and trained_on != task:
        raise UserInputError(f"--checkpoint {checkpoint!r} was trained on task {trained_on!r} (its metrics.json / "
                             f"config.yaml), not --task {task!r}; pass --task {trained_on}")
    check_action_layout(policy, task)
    if not bool(policy.normalizer.fitted):
        raise CheckpointError(f"--checkpoint {checkpoint!r}: the policy's normalizer is not fitted (an untrained checkpoint?)")
    return CheckpointPolicy(policy, task, seed)


# -- perturbations --------------------------------------------------------------------------------
@dataclass
class ObsTransform:
    """``x' = R x + t`` applied to observations; :meth:`action_back` inverts it on actions.

    The schema's keys (every arm's pose) move through :mod:`equiform.model.processor`; the object poses
    the scripted expert plans from (``object_pos (K, 3)``, ``object_rot (K, 3, 3)``) move with the
    same primitives. ``schema``: the task's (:func:`task_schema`), the single-arm one by default.
    """

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    schema: Schema = SIM_SCHEMA  # the task's observation layout (pusht: planar, t[2] = 0)

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = transform_observation(self.schema, obs, self.R, self.t)
        if "object_pos" in obs:
            out["object_pos"] = move_points(obs["object_pos"], self.R, self.t)
            out["object_rot"] = move_rotations(obs["object_rot"], self.R)
        return out

    def action_back(self, action: np.ndarray) -> np.ndarray:
        """A policy-layout action in the moved frame (``(10,)``; Push-T ``(2,)``) → the world frame."""

        return np.asarray(transform_action(self.schema, np.asarray(action, dtype=np.float64), *inverse_motion(self.R, self.t)))


def _obs_transform(cfg: EvalConfig, rng: np.random.Generator) -> ObsTransform | None:
    """The episode's observation-frame motion: a yaw uniform in ±``obs_rotate_deg`` or exactly
    ``obs_yaw_deg``, and a translation uniform in ±``obs_translate`` per axis (Push-T: in the
    plane, z = 0); ``None`` for neither."""
    if cfg.obs_rotate_deg <= 0 and cfg.obs_yaw_deg is None:
        return None

    if cfg.obs_yaw_deg is not None:
        yaw = np.deg2rad(cfg.obs_yaw_deg)
    else:
        yaw = np.deg2rad(rng.uniform(-cfg.obs_rotate_deg, cfg.obs_rotate_deg))
    t = rng.uniform(-cfg.obs_translate, cfg.obs_translate, 3)
    schema = task_schema(cfg.task)
    if schema.position_dim == 2:  # planar tasks (Push-T): translate in the plane
        t = t * np.array([1.0, 1.0, 0.0])
    return ObsTransform(yaw_matrix_np(yaw), t, schema)


def task_cameras(task: str) -> tuple[str, ...]:
    """The cameras whose views make ``task``'s point cloud."""
    return tuple(task_spec(task).cameras)


def dropped_camera(cfg: EvalConfig, index: int) -> str | None:
    """The camera episode ``index`` fuses its cloud without: ``cfg.drop_camera``, or for
    ``"random"`` one drawn from ``(seed, index)`` on its own stream (the other perturbations keep
    their draws)."""
    if cfg.drop_camera != "random":
        return cfg.drop_camera
    cameras = task_cameras(cfg.task)
    return cameras[int(np.random.default_rng([cfg.seed, index, 1]).integers(len(cameras)))]


def corrupt_cloud(pc: np.ndarray, noise_std: float, partial: float, rng: np.random.Generator) -> np.ndarray:
    """Apply ``partial`` (crop / dropout / insertion, a third each) then Gaussian noise; ``(N, C) -> (N, C)``."""
    pc = pc.copy()
    n = pc.shape[0]
    if partial > 0:
        k = int(round(partial * n / 3))
        keep = np.ones(n, dtype=bool)
        if k:
            centre = pc[rng.integers(n), :3]
            keep[np.argsort(np.linalg.norm(pc[:, :3] - centre, axis=1))[:k]] = False  # crop a region
            alive = np.flatnonzero(keep)
            keep[rng.choice(alive, size=min(k, alive.size - 1), replace=False)] = False  # dropout
        survivors = pc[keep]
        refill = survivors[rng.integers(survivors.shape[0], size=n - survivors.shape[0])]
        pc = np.concatenate([survivors, refill])
        if k:  # insertion: outliers uniform in the bounding box
            lo, hi = pc[:, :3].min(0), pc[:, :3].max(0)
            idx = rng.choice(n, size=k, replace=False)
            pc[idx, :3] = rng.uniform(lo, hi, size=(k, 3))
        pc = pc[rng.permutation(n)]
    if noise_std > 0:
        pc[:, :3] += rng.normal(0.0, noise_std, size=(n, 3)).astype(pc.dtype)
    return pc


# -- rollouts ---------------------------------------------------------------------------------------
def run_episode(env: Any, policy: RolloutPolicy, cfg: EvalConfig, index: int, frames: list | None = None) -> dict[str, Any]:
    """One evaluation episode; returns ``{"seed", "success", "steps", "progress"}``.

    ``progress``: the task stages (:func:`equiform.sim.tasks.progress`; Push-T: the coverage levels
    of :meth:`equiform.sim.pusht.PushTSimEnv.progress`) reached at any step of the episode, each a
    bool (the maximum over the episode), so a failure says how far the policy got.
    """

    if pusht.is_pusht(cfg.task):
        task_progress = pusht.PushTSimEnv.progress
    else:
        from equiform.sim.tasks import (
            progress as task_progress,  # deferred: imports robosuite / MuJoCo (the sim extra)
        )
    rng = np.random.default_rng([cfg.seed, index])
    transform = _obs_transform(cfg, rng)
    max_steps = cfg.max_steps or env.max_steps
    n_obs = max(1, int(getattr(policy, "n_obs_steps", 2)))

    def view(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if CLOUD_KEY in obs and (cfg.noise_std > 0 or cfg.partial > 0):
            obs = {**obs, CLOUD_KEY: corrupt_cloud(obs[CLOUD_KEY], cfg.noise_std, cfg.partial, rng)}
        return transform.observation(obs) if transform is not None else obs

    policy.reset(index)
    seed = cfg.first_seed + index
    cloud_source = getattr(env, "cloud", None)
    if cloud_source is not None and hasattr(cloud_source, "drop_camera"):
        cloud_source.drop_camera(dropped_camera(cfg, index) if cfg.drop_camera else None)
    obs = view(env.reset(seed))
    history = collections.deque([obs] * n_obs, maxlen=n_obs)  # edge padding at the start
    success, steps = False, 0
    reached = {k: False for k in task_progress(env)}
    coverage = getattr(env, "coverage", None)  # Push-T: the fraction of the goal covered (gym_pusht's reward basis)
    best_coverage = 0.0
    # the next prediction reads a chunk's last n_obs observations: the steps before skip the cloud (most of
    # a step's cost), unless a per-frame corruption draws from every cloud (the later draws would change)
    every_cloud = cfg.noise_std > 0 or cfg.partial > 0
    while steps < max_steps and not success:
        stacked = {k: np.stack([h[k] for h in history]) for k in history[-1]}
        actions = policy.act(stacked)
        for i, a in enumerate(actions):
            world = transform.action_back(a) if transform is not None else a
            obs = view(env.step(world, with_cloud=every_cloud or i >= len(actions) - n_obs))
            history.append(obs)
            steps += 1
            if frames is not None:
                frames.append(env.render_rgb())
            reached = {k: reached[k] or v for k, v in task_progress(env).items()}
            if coverage is not None:
                best_coverage = max(best_coverage, float(coverage()))
            if env.success():
                success = True
                break
            if steps >= max_steps:
                break
    result = {"seed": seed, "success": success, "steps": steps, "progress": reached}
    if coverage is not None:
        result["max_coverage"] = round(best_coverage, 6)
    return result


def progress_summary(results: list[dict[str, Any]]) -> dict[str, float]:
    """Per stage, the fraction of episodes that reached it (stages in the order the task lists them)."""
    stages = list(results[0].get("progress", {})) if results else []
    return {k: sum(bool(r["progress"][k]) for r in results) / len(results) for k in stages}


def _needs_cloud(cfg: EvalConfig) -> bool:
    return cfg.checkpoint != EXPERT or cfg.noise_std > 0 or cfg.partial > 0 or cfg.drop_camera is not None


def _make_env(cfg: EvalConfig) -> Any:
    if pusht.is_pusht(cfg.task):
        return pusht.make_env(cfg.task)
    from equiform.sim.env import (
        SimEnv,  # deferred: imports robosuite / MuJoCo (the sim extra)
    )

    # the scripted expert plans from poses only; skip rendering unless a perturbation acts on the cloud
    return SimEnv(cfg.task, point_cloud=_needs_cloud(cfg), layout_yaw=cfg.layout_yaw, cloud_backend=cfg.cloud_backend)


_WORKER: dict[str, Any] = {}


def _worker_init(cfg: EvalConfig) -> None:
    torch.set_num_threads(1)
    _WORKER["cfg"] = cfg
    _WORKER["env"] = _make_env(cfg)
    _WORKER["policy"] = load_policy(cfg.checkpoint, cfg.task, cfg.seed, server=cfg.server)


def _worker_episode(index: int) -> dict[str, Any]:
    return _recorded_episode(_WORKER["env"], _WORKER["policy"], _WORKER["cfg"], index)


def _recorded_episode(env: Any, policy: RolloutPolicy, cfg: EvalConfig, index: int) -> dict[str, Any]:
    """:func:`run_episode`; episode 0 is also written to ``cfg.video`` (H.264 mp4) when that is set,
    by whichever process runs it."""
    if not (cfg.video and index == 0):
        return run_episode(env, policy, cfg, index)

    frames: list[np.ndarray] = []
    result = run_episode(env, policy, cfg, index, frames)
    write_video(frames, cfg.video, fps=VIDEO_FPS)
    return result


def evaluate(cfg: EvalConfig, policy: RolloutPolicy | None = None, progress: bool = True) -> dict[str, Any]:
    """Evaluate ``cfg.checkpoint`` (or a given in-memory ``policy``) on ``cfg.episodes`` initial states.

    Returns a JSON-ready dict: config, per-episode results, ``success_rate``, ``wall_s``.
    """
    spec = task_spec(cfg.task)
    cfg.check()  # every range, before the checkpoint is loaded or a worker starts
    if policy is None:
        load_policy(cfg.checkpoint, cfg.task, cfg.seed, server=cfg.server)  # fail fast (layout check) before any worker starts
    overlap = training_seed_overlap(cfg)
    if overlap is not None:
        warnings.warn(overlap, stacklevel=2)
    start = time.perf_counter()

    bar = Progress(TextColumn(f"eval {spec.name}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                   TimeElapsedColumn(), disable=not progress)
    results: list[dict[str, Any]] = []
    metric = SuccessRate()
    plain = PlainProgress(f"eval {spec.name}", cfg.episodes, enabled=None if progress else False)
    with bar:
        t = bar.add_task("", total=cfg.episodes, info="")

        def record(r: dict[str, Any]) -> None:
            results.append(r)
            metric.update(torch.tensor([r["success"]]))
            bar.update(t, completed=len(results), info=f"success {float(metric.compute()):.0%}")
            plain.update(len(results), f"success {float(metric.compute()):.0%}")

        if cfg.workers <= 1 or policy is not None:
            env = _make_env(cfg)
            pol = policy if policy is not None else load_policy(cfg.checkpoint, cfg.task, cfg.seed, server=cfg.server)
            try:
                for i in range(cfg.episodes):
                    record(_recorded_episode(env, pol, cfg, i))
            finally:
                env.close()
        else:
            ctx = mp.get_context("spawn")  # fresh interpreters: no inherited GL contexts / torch threads
            with ctx.Pool(cfg.workers, initializer=_worker_init, initargs=(cfg,)) as pool:
                for r in pool.imap(_worker_episode, range(cfg.episodes)):
                    record(r)
    results.sort(key=lambda r: r["seed"])
    return {
        "task": spec.name,
        "checkpoint": cfg.checkpoint,
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("task", "checkpoint")},
        "episodes": len(results),
        "successes": int(sum(r["success"] for r in results)),
        "success_rate": float(metric.compute()),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "progress": progress_summary(results),
        **({"mean_max_coverage": float(np.mean([r["max_coverage"] for r in results]))}
           if results and "max_coverage" in results[0] else {}),
        "results": results,
        "wall_s": round(time.perf_counter() - start, 2),
    }


def training_store(checkpoint: str) -> Path | None:
    """The episode store a policy was trained on, where its files say (a zoo entry's or an exported
    folder's ``config.yaml``, a Lightning checkpoint's datamodule hyper-parameters: ``data.path``)
    and it exists here; else ``None``."""

    try:
        if checkpoint == EXPERT:
            return None
        folder = resolve(checkpoint) if is_zoo_name(checkpoint) else Path(checkpoint)
        path = None
        if folder.is_dir() and (folder / "config.yaml").is_file():
            path = ((yaml.safe_load((folder / "config.yaml").read_text()) or {}).get("data") or {}).get("path")
        elif folder.suffix == ".ckpt" and folder.is_file():
            ckpt = torch.load(folder, map_location="cpu", weights_only=True)
            path = (ckpt.get("datamodule_hyper_parameters") or {}).get("path")
    except Exception:  # an unreadable description only loses the warning; loading reports real problems
        return None
    return Path(path) if path and Path(path).exists() else None


def training_seed_overlap(cfg: EvalConfig) -> str | None:
    """A warning when the initial-state seeds ``[first_seed, first_seed + episodes)`` include seeds
    the training store's episodes were generated with (its ``data/episode_seed``), else ``None``."""
    store = training_store(cfg.checkpoint)
    if store is None:
        return None
    try:
        seeds = np.unique(np.asarray(zarr.open(str(store), mode="r")["data"][SEED_KEY][:]))
    except Exception:  # a store without recorded seeds (converted, or older): nothing to compare
        return None
    hit = seeds[(seeds >= cfg.first_seed) & (seeds < cfg.first_seed + cfg.episodes)]
    if hit.size == 0:
        return None
    return (f"equiform eval: {hit.size} of the initial states (seeds {cfg.first_seed}..{cfg.first_seed + cfg.episodes - 1}) "
            f"are demonstrations of the training store {str(store)!r} (its data/{SEED_KEY}: {int(seeds.min())}.."
            f"{int(seeds.max())}); pass --first-seed outside that range to measure unseen initial states")


def summary_line(result: dict[str, Any]) -> str:
    c = result["config"]
    perturb = [f"{k}={c[k]}" for k in ("noise_std", "obs_rotate_deg", "obs_yaw_deg", "partial", "layout_yaw", "drop_camera")
               if c.get(k) is not None and c.get(k) != 0]
    if c.get("first_seed", EVAL_SEED_BASE) != EVAL_SEED_BASE:
        perturb.append(f"seeds {c['first_seed']}+")
    stages = ", ".join(f"{k} {v:.0%}" for k, v in result.get("progress", {}).items())
    return (f"{result['task']}: success {result['successes']}/{result['episodes']} = {result['success_rate']:.1%} "
            f"({result['checkpoint']}{', ' + ', '.join(perturb) if perturb else ''}; {result['wall_s']:.0f} s)"
            + (f"; reached: {stages}" if stages else ""))
