"""The paper's robustness experiments as commands (``equiform experiment noise|rigid|stability|ablation``).

Each command writes into its output folder ``results.json`` (every raw number), ``table.md`` (the
table) and ``plot.png`` (the figure), and keeps one JSON per finished cell under ``cells/``: a
killed sweep, run again with the same arguments, evaluates only the cells that are missing. A
cell records the SHA-256 of the weights it measured (:func:`weights_identity`); a checkpoint
whose file changed since (a zoo entry retrained under the same name) has its cells evaluated
again.

Perturbations, beside the paper's wording (Section V):

- **Point noise** (Fig. noise_bar: "Gaussian noise with standard deviation sigma is added
  isotropically to point cloud observations"): ``--noise-std`` in metres on every coordinate of
  every point, fresh each step. The paper states sigma in normalized units, with the cloud
  normalized to [-1, 1]; our workspace crop is a box of +-0.3 m in x and y and 0.6 m in z
  (:meth:`equiform.sim.pointcloud.WorkspaceBox.above_table`), so sigma_normalized = sigma_m / 0.3
  (:data:`METRES_PER_NORMALIZED_UNIT`): the paper's sigma = 0.08 of Fig. noise_scatter is 2.4 cm.
- **Rigid perturbation levels** (Fig. rot_bar: "in-plane rotation angle theta applied to point cloud
  observations ... in addition, point clouds are randomly translated and subjected to partial
  observation effects, including cropping, dropout, and point insertion"; Fig. rot_vis: "the
  severity of occlusion increases with the magnitude of the rotation"): level i is a **fixed**
  yaw ``theta_i`` of the observation frame about the world z axis (``--obs-yaw-deg``, not a
  uniform draw), a translation uniform in +-0.1 m per axis, and, with partial visibility on,
  a fraction ``0.2 * theta_i / 180`` of the points cropped / dropped / replaced by outliers
  (``--partial``); the policy's actions are mapped back to the world frame.
- **Layout rotation** (``equiform eval --layout-yaw``): the physical objects rotated about the
  table centre, outside the training placement range.

Every perturbation is drawn from ``numpy.random.default_rng([seed, episode])``: the same seed and
episode give the same perturbation, whatever ran before.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import date
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from datamodules.store import ZarrEpisodeStore
from equiform import zoo
from equiform.errors import CheckpointError, UserInputError
from equiform.evaluation.evaluate import EXPERT, EvalConfig, evaluate, summary_line
from equiform.experiments.zoo_train import TrainPlan, recipe_configs, train_entry
from equiform.geometry.distances import chamfer_distance
from equiform.io.atomic import write_text_atomically
from equiform.io.weights import WEIGHTS_FILENAME, file_sha256, weights_file
from equiform.sim.generate import EVAL_SEED_BASE
from equiform.stages import FarthestPointSampler, GeometricDenoiser
from equiform.stats import success_summary
from equiform.zoo.targets import SEEDS_KEY, config_recipe_difference

METRES_PER_NORMALIZED_UNIT = 0.3  # half the workspace crop's x/y extent: [-1, 1] normalized = +-0.3 m
DEFAULT_SIGMAS_M = (0.0, 0.005, 0.01, 0.02, 0.03)
DEFAULT_ANGLES_DEG = (0.0, 45.0, 90.0, 135.0, 180.0)
MAX_RIGID_PARTIAL = 0.2  # partial visibility at 180 degrees (the paper's Level 3: 20 %)
PartialMode = Literal["points", "camera"]
PARTIAL_MODES: tuple[str, ...] = ("points", "camera")


def sigma_normalized(sigma_m: float) -> float:
    """Point noise in metres → the paper's normalized units (cloud in [-1, 1])."""
    return sigma_m / METRES_PER_NORMALIZED_UNIT


@dataclass(frozen=True)
class RigidLevel:
    """One rigid-perturbation level: a fixed yaw, the translation range, the partial fraction."""

    yaw_deg: float
    translate_m: float = 0.1
    partial: float = 0.0
    drop_camera: str | None = None

    @classmethod
    def at(cls, yaw_deg: float, with_partial: bool = True, translate_m: float = 0.1,
           partial_mode: PartialMode = "points") -> RigidLevel:
        """The level at ``yaw_deg``: partial visibility ``P = 0.2 θ / 180`` of the points
        (``partial_mode="points"``: crop, dropout, bounding-box outliers per frame) or, for
        ``"camera"``, one camera dropped per episode at every ``θ > 0``."""
        if partial_mode not in PARTIAL_MODES:
            raise UserInputError(f"--partial-mode must be one of {list(PARTIAL_MODES)}, got {partial_mode!r}")
        if partial_mode == "camera":
            return cls(float(yaw_deg), translate_m, 0.0, "random" if with_partial and yaw_deg != 0 else None)
        partial = MAX_RIGID_PARTIAL * abs(yaw_deg) / 180.0 if with_partial else 0.0
        return cls(float(yaw_deg), translate_m, round(partial, 6))

    def eval_overrides(self) -> dict[str, Any]:
        """The :class:`~equiform.evaluation.evaluate.EvalConfig` fields of this level."""
        if self.yaw_deg == 0 and self.partial == 0 and self.drop_camera is None:
            return {}  # level 0 is the clean evaluation
        out: dict[str, Any] = {"obs_yaw_deg": self.yaw_deg, "obs_translate": self.translate_m, "partial": self.partial}
        if self.drop_camera is not None:
            out["drop_camera"] = self.drop_camera
        return out


# ------------------------------------------------------------------------------ cells and folders
def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


@dataclass
class Sweep:
    """A grid of evaluation cells ``(checkpoint, x)`` written into ``out`` (resumable)."""

    kind: str  # "noise" or "rigid"
    task: str
    checkpoints: list[str]
    xs: list[float]
    overrides: Callable[[float], dict[str, Any]]
    episodes: int = 50
    workers: int = 1
    seed: int = 0
    max_steps: int | None = None
    out: Path = field(default_factory=lambda: Path("results"))
    first_seed: int | None = None  # None: the evaluation default (equiform.sim.generate.EVAL_SEED_BASE)

    def cell_file(self, checkpoint: str, x: float) -> Path:
        seeds = "" if self.first_seed in (None, EVAL_SEED_BASE) else f"_seeds{self.first_seed}"
        return self.out / "cells" / f"{_slug(checkpoint)}__{self.kind}_{x:g}{seeds}.json"

    def run(self, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
        cells = []
        total = len(self.checkpoints) * len(self.xs)
        for i, ckpt in enumerate(self.checkpoints):
            weights = weights_identity(ckpt)
            for j, x in enumerate(self.xs):
                cfg = EvalConfig(task=self.task, checkpoint=ckpt, episodes=self.episodes, workers=self.workers,
                                 max_steps=self.max_steps, seed=self.seed, first_seed=EVAL_SEED_BASE if self.first_seed is None else self.first_seed,
                                 **self.overrides(x))
                file = self.cell_file(ckpt, x)
                wanted = {k: v for k, v in asdict(cfg).items() if k not in ("task", "checkpoint")}
                done = json.loads(file.read_text()) if file.is_file() else None
                n = i * len(self.xs) + j + 1
                same_config = done is not None and _same_result(done.get("config", {}), wanted)
                if same_config and done.get(WEIGHTS_KEY) == weights:
                    log(f"experiment {self.kind}: cell {n}/{total} ({ckpt}, {x:g}) done earlier, skipped")
                    cells.append({"checkpoint": ckpt, "x": x, **_summary(done)})
                    continue
                if same_config:
                    why = "records no weights hash" if done.get(WEIGHTS_KEY) is None else "measured other weights"
                    log(f"experiment {self.kind}: cell {n}/{total} ({ckpt}, {x:g}): {file} {why}; not reused")
                measured = entry_evaluation(ckpt, self.task, wanted)
                if measured is not None:
                    done = measured
                    log(f"experiment {self.kind}: cell {n}/{total} ({ckpt}, {x:g}) taken from {done['source']}")
                else:
                    log(f"experiment {self.kind}: cell {n}/{total} ({ckpt}, {x:g}) ...")
                    done = evaluate(cfg)
                    log(summary_line(done))
                done = {**done, WEIGHTS_KEY: weights}
                write_text_atomically(file, json.dumps(done, indent=2) + "\n")  # a killed sweep never leaves a half cell
                cells.append({"checkpoint": ckpt, "x": x, **_summary(done)})
        return cells


#: A cell's key for the SHA-256 of the weights file it measured (:func:`weights_identity`).
WEIGHTS_KEY = "weights_sha256"


def weights_identity(checkpoint: str) -> str | None:
    """The SHA-256 of the file ``checkpoint`` loads its weights from: a zoo entry's (or entry
    folder's) ``model.safetensors``, a ``*.safetensors`` file or a Lightning ``*.ckpt``; ``None``
    for the scripted expert and for a name that does not resolve (:func:`evaluate` reports it)."""
    if checkpoint == EXPERT:
        return None
    try:
        path = zoo.resolve(checkpoint)
        return file_sha256(weights_file(path))
    except (UserInputError, CheckpointError, OSError):
        return None


#: EvalConfig fields that do not change an evaluation's result (worker count: every episode is
#: seeded on its own; video: recording only; server: the same rollouts through `equiform serve`)
_RESULT_NEUTRAL = ("workers", "video", "server")


def _legacy_defaults() -> dict[str, Any]:
    """EvalConfig fields added after results were recorded, with the value every earlier result used."""
    return {"first_seed": EVAL_SEED_BASE, "drop_camera": None}


def _same_result(config: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """Whether an evaluation run with ``config`` is the one ``wanted`` asks for (up to the worker
    count; the seed range and every perturbation included)."""
    def strip(c: dict[str, Any]) -> dict[str, Any]:
        full = {**_legacy_defaults(), **json.loads(json.dumps(c))}
        return {k: v for k, v in full.items() if k not in _RESULT_NEUTRAL}
    return strip(config) == strip(wanted)


def entry_evaluation(checkpoint: str, task: str, wanted: dict[str, Any]) -> dict[str, Any] | None:
    """The zoo entry's own measured evaluation (its ``metrics.json``, written by ``equiform zoo train``)
    whose configuration equals ``wanted`` (up to the worker count), as a cell, else ``None``.

    Evaluation is deterministic for a seed range, so a sweep cell that repeats one of the card's
    evaluations (``--noise-std 0.01`` on the same 50 seeds, say) would reproduce it exactly; the
    cell records where it came from (``source``)."""

    try:
        folder = zoo.resolve(checkpoint) if zoo.is_zoo_name(checkpoint) else Path(checkpoint)
        if not (folder.is_dir() and (folder / WEIGHTS_FILENAME).is_file()):
            return None
        entry = zoo.Entry.read(folder)
    except (UserInputError, CheckpointError):  # not an entry (or a broken one): evaluate() reports it
        return None
    if entry.task not in (None, task):
        return None
    for name, result in entry.metrics.get("eval", {}).items():
        if _same_result(result.get("config", {}), wanted) and "successes" in result and "episodes" in result:
            return {**result, "config": json.loads(json.dumps(wanted)),
                    "source": f"{checkpoint} metrics.json eval.{name} (equiform zoo train)"}
    return None


def _summary(result: dict[str, Any]) -> dict[str, Any]:
    out = {**success_summary(result["successes"], result["episodes"]),
           "progress": result.get("progress", {}), "config": result.get("config", {})}
    if "source" in result:
        out["source"] = result["source"]
    return out


def _label(checkpoint: str) -> str:
    return checkpoint.removeprefix(zoo.ZOO_PREFIX)


def rate_with_interval(cell: dict[str, Any]) -> str:
    """A cell's success rate with its 95 % Wilson interval, e.g. ``"38% [26%, 52%]"``."""
    lo, hi = cell["wilson95"]
    return f"{cell['success_rate']:.0%} [{lo:.0%}, {hi:.0%}]"


def write_outputs(out: Path, kind: str, meta: dict[str, Any], cells: list[dict[str, Any]], xlabel: str,
                  x_format: Callable[[float], str] = lambda x: f"{x:g}", condition: str = "") -> None:
    """``results.json``, ``table.md`` (rows: checkpoints, columns: x) and ``plot.png`` (success vs x
    with 95 % Wilson intervals, one line per checkpoint); ``condition`` says what else every cell
    applies (in the caption and under the plot's title)."""
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomically(out / "results.json", json.dumps({"experiment": kind, **meta, "cells": cells}, indent=2) + "\n")
    checkpoints = list(dict.fromkeys(c["checkpoint"] for c in cells))
    xs = list(dict.fromkeys(c["x"] for c in cells))
    by = {(c["checkpoint"], c["x"]): c for c in cells}
    lines = [f"| policy | {' | '.join(x_format(x) for x in xs)} |", "|---|" + "---|" * len(xs)]
    for ck in checkpoints:
        row = []
        for x in xs:
            c = by.get((ck, x))
            row.append("-" if c is None else rate_with_interval(c))
        lines.append(f"| {_label(ck)} | {' | '.join(row)} |")
    episodes = sorted({c["episodes"] for c in cells})
    write_text_atomically(out / "table.md", 
        f"Success rate (95 % Wilson interval) vs {xlabel}{'; ' + condition if condition else ''}; task `{meta.get('task')}`, "
        f"{'/'.join(map(str, episodes))} episodes per cell ({seed_ranges(cells)}).\n\n" + "\n".join(lines) + "\n")
    title = f"{meta.get('task')}: success vs {xlabel}" + (f"\n{condition}" if condition else "")
    plot_success(out / "plot.png", checkpoints, xs, by, xlabel, title)


def seed_ranges(cells: list[dict[str, Any]]) -> str:
    """The initial-state seeds the cells used, e.g. ``"seeds 100000-100049"``."""
    spans = sorted({(int(c.get("config", {}).get("first_seed", EVAL_SEED_BASE)), int(c["episodes"])) for c in cells})
    return "seeds " + ", ".join(f"{lo}-{lo + n - 1}" for lo, n in spans)


def plot_success(path: Path, checkpoints: Sequence[str], xs: Sequence[float], by: dict, xlabel: str, title: str) -> None:
    import matplotlib  # deferred: optional dependency (the plots extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: optional dependency (the plots extra)

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for k, ck in enumerate(checkpoints):
        pts = [(x, by[(ck, x)]) for x in xs if (ck, x) in by]
        x = np.array([p[0] for p in pts], dtype=float)
        y = np.array([p[1]["success_rate"] for p in pts]) * 100
        lo = y - np.array([p[1]["wilson95"][0] for p in pts]) * 100
        hi = np.array([p[1]["wilson95"][1] for p in pts]) * 100 - y
        offset = (k - (len(checkpoints) - 1) / 2) * (max(xs) - min(xs) or 1) * 0.008  # keep the bars apart
        ax.errorbar(x + offset, y, yerr=[lo, hi], marker="o", capsize=3, label=_label(ck))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------ the commands
def noise_experiment(task: str, checkpoints: list[str], sigmas: Sequence[float] = DEFAULT_SIGMAS_M, out: str | Path = "results/noise",
                     episodes: int = 50, workers: int = 1, seed: int = 0, max_steps: int | None = None,
                     first_seed: int | None = None) -> Path:
    """Fig. noise_bar: success vs point-noise sigma (metres) for each checkpoint."""
    if any(s < 0 or not math.isfinite(s) for s in sigmas):
        raise UserInputError(f"--sigmas must be finite and >= 0 (metres), got {list(sigmas)}")
    out = Path(out)
    sweep = Sweep("noise", task, checkpoints, [float(s) for s in sigmas], lambda s: {"noise_std": s}, episodes, workers,
                  seed, max_steps, out, first_seed)
    cells = sweep.run()
    write_outputs(out, "noise", {"task": task, "sigmas_m": list(sweep.xs),
                                 "sigmas_normalized": [round(sigma_normalized(s), 6) for s in sweep.xs],
                                 "metres_per_normalized_unit": METRES_PER_NORMALIZED_UNIT}, cells,
                  "point noise sigma (m)", lambda s: f"σ={s:g} m ({sigma_normalized(s):.2f})")
    return out


def rigid_experiment(task: str, checkpoints: list[str], angles: Sequence[float] = DEFAULT_ANGLES_DEG, with_partial: bool = True,
                     translate_m: float = 0.1, out: str | Path = "results/rigid", episodes: int = 50, workers: int = 1,
                     seed: int = 0, max_steps: int | None = None, partial_mode: PartialMode = "points",
                     first_seed: int | None = None) -> Path:
    """Fig. rot_bar: success vs the fixed in-plane rotation of the observation frame (levels);
    ``partial_mode`` says which partial visibility the levels with ``θ > 0`` add (:meth:`RigidLevel.at`)."""
    if any(not 0 <= a <= 180 for a in angles):
        raise UserInputError(f"--angles must be in [0, 180] degrees, got {list(angles)}")
    out = Path(out)
    levels = {float(a): RigidLevel.at(a, with_partial, translate_m, partial_mode) for a in angles}
    sweep = Sweep("rigid", task, checkpoints, list(levels), lambda a: levels[a].eval_overrides(), episodes, workers, seed,
                  max_steps, out, first_seed)
    cells = sweep.run()
    points = with_partial and partial_mode == "points"
    if not with_partial:
        visibility = ", no partial visibility"
    elif partial_mode == "points":
        visibility = (f", partial visibility P = {MAX_RIGID_PARTIAL:g}·θ/180 per frame (a third each: a cropped region, "
                      "random dropout, outliers uniform in the bounding box)")
    else:
        visibility = ", partial visibility: one camera (drawn per episode) left out of the fused cloud"
    write_outputs(out, "rigid", {"task": task, "partial_mode": partial_mode if with_partial else None,
                                 "levels": [asdict(v) for v in levels.values()]}, cells,
                  "observation yaw θ (degrees)", lambda a: f"θ={a:g}°" + (f", P={levels[a].partial:.2f}" if points else ""),
                  f"θ > 0: translation uniform in ±{translate_m:g} m per axis" + visibility)
    return out


# ------------------------------------------------------------------------------ stability
def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: the mean nearest-neighbour distance, averaged over both ways (metres)."""


    ta, tb = torch.as_tensor(a[None, :, :3], dtype=torch.float64), torch.as_tensor(b[None, :, :3], dtype=torch.float64)
    return float(0.5 * chamfer_distance(ta, tb, squared=False))


DEFAULT_STABILITY_SIGMAS_M = (0.0, 0.08 * METRES_PER_NORMALIZED_UNIT)  # the paper's sigma = 0 and 0.08


def stability_methods(num_points: int = 256) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """Fig. noise_scatter's three groups: the raw cloud, FPS to ``num_points``, and the geometric
    denoiser (paper variant, k = 16) to ``num_points``; each ``(N, 3) -> (M, 3)``."""


    fps, geo = FarthestPointSampler(num_points=num_points), GeometricDenoiser(k=16, num_points=num_points, variant="paper")

    def wrap(module: torch.nn.Module) -> Callable[[np.ndarray], np.ndarray]:
        def apply(cloud: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return module(torch.as_tensor(cloud[None, :, :3], dtype=torch.float32))[0].numpy()
        return apply

    return {"raw": lambda c: np.asarray(c[:, :3]), "fps": wrap(fps), "geometric": wrap(geo)}


def temporal_chamfer(episodes: Sequence[np.ndarray], sigmas: Sequence[float], methods: dict[str, Callable[[np.ndarray], np.ndarray]],
                     seed: int = 0) -> dict[str, dict[str, Any]]:
    """Chamfer distance between adjacent frames of each episode (``(T, N, 3+)`` arrays) after
    adding Gaussian noise ``sigma`` (metres, fresh per frame: a sensor's noise) and applying each
    method: ``{f"{method}@{sigma}": {"distances": [...], "mean", "std", "pairs"}}``."""
    out: dict[str, dict[str, Any]] = {}
    for sigma in sigmas:
        rng = np.random.default_rng([seed, int(round(sigma * 1e6))])
        noisy = [ep[:, :, :3] + rng.normal(0.0, sigma, ep[:, :, :3].shape) if sigma > 0 else ep[:, :, :3] for ep in episodes]
        for name, method in methods.items():
            d = [chamfer(method(ep[t]), method(ep[t + 1])) for ep in noisy for t in range(len(ep) - 1)]
            out[f"{name}@{sigma:g}"] = {"method": name, "sigma_m": sigma, "distances": d, "pairs": len(d),
                                        "mean": float(np.mean(d)) if d else float("nan"), "std": float(np.std(d)) if d else float("nan")}
    return out


def stability_experiment(store: str | Path, episodes: int = 4, frames: int = 40, sigmas: Sequence[float] = DEFAULT_STABILITY_SIGMAS_M,
                         out: str | Path = "results/stability", seed: int = 0, num_points: int = 256) -> Path:
    """Fig. noise_scatter (temporal Chamfer distance of adjacent frames, raw / FPS / geometric
    denoiser, at each sigma) and Fig. noise_vis (one cloud: noisy, FPS, denoised), from the first
    ``frames`` frames of the first ``episodes`` episodes of a store."""

    out = Path(out)
    st = ZarrEpisodeStore(store)
    if st.num_episodes < 1:
        raise UserInputError(f"--store {str(store)!r} holds no episodes")
    clouds = []
    for e in range(min(episodes, st.num_episodes)):
        lo, hi = st.episode_range(e)
        clouds.append(st.read("point_cloud", lo, min(hi, lo + frames)))
    methods = stability_methods(num_points)
    result = temporal_chamfer(clouds, sigmas, methods, seed)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"experiment": "stability", "store": str(store), "episodes": len(clouds), "frames_per_episode": frames,
            "sigmas_m": list(sigmas), "sigmas_normalized": [round(sigma_normalized(x), 6) for x in sigmas], "num_points": num_points}
    write_text_atomically(out / "results.json", json.dumps({**meta, "groups": result}, indent=2) + "\n")
    rows = ["| method | " + " | ".join(f"σ={x:g} m ({sigma_normalized(x):.2f})" for x in sigmas) + " |", "|---|" + "---|" * len(sigmas)]
    for name in methods:
        cells = [f"{result[f'{name}@{x:g}']['mean'] * 1000:.2f} ± {result[f'{name}@{x:g}']['std'] * 1000:.2f} mm" for x in sigmas]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    write_text_atomically(out / "table.md", f"Temporal Chamfer distance between adjacent frames (mean ± std over {result[next(iter(result))]['pairs']} "
                                  f"pairs; {len(clouds)} episodes of `{store}`, {frames} frames each).\n\n" + "\n".join(rows) + "\n")
    _plot_stability(out / "plot.png", result, list(methods), list(sigmas))
    _plot_cloud(out / "cloud.png", clouds[0][0], max(sigmas), methods, seed)
    return out


def _plot_stability(path: Path, result: dict[str, dict[str, Any]], methods: list[str], sigmas: list[float]) -> None:
    import matplotlib  # deferred: optional dependency (the plots extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: optional dependency (the plots extra)

    fig, axes = plt.subplots(1, len(sigmas), figsize=(5.2 * len(sigmas), 3.8), dpi=120, squeeze=False)
    for ax, sigma in zip(axes[0], sigmas):
        for k, name in enumerate(methods):
            g = result[f"{name}@{sigma:g}"]
            d = np.array(g["distances"]) * 1000
            line = ax.plot(np.arange(d.size), d, ".", ms=3, label=f"{name} (mean {g['mean'] * 1000:.2f} mm)")[0]
            ax.axhline(g["mean"] * 1000, ls="--", color=line.get_color(), lw=1)
        ax.set_xlabel("adjacent-frame pair")
        ax.set_ylabel("Chamfer distance (mm)")
        ax.set_title(f"σ = {sigma:g} m ({sigma_normalized(sigma):.2f} normalized)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_cloud(path: Path, cloud: np.ndarray, sigma: float, methods: dict[str, Callable[[np.ndarray], np.ndarray]], seed: int) -> None:
    import matplotlib  # deferred: optional dependency (the plots extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: optional dependency (the plots extra)

    noisy = cloud[:, :3] + np.random.default_rng(seed).normal(0.0, sigma, cloud[:, :3].shape)
    views = [("clean", cloud[:, :3]), (f"noisy σ={sigma:g} m", noisy), *((f"{n} of noisy", m(noisy)) for n, m in methods.items() if n != "raw")]
    fig = plt.figure(figsize=(4.0 * len(views), 4.0), dpi=120)
    for i, (title, pts) in enumerate(views):
        ax = fig.add_subplot(1, len(views), i + 1, projection="3d")
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=2, c=pts[:, 2], cmap="viridis")
        ax.set_title(f"{title} ({len(pts)} points)", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------ ablation
ABLATION_VARIANTS = ("cp", "geo", "contra", "full", "dp3")  # Table III's rows, then the DP3 baseline


def _entry_for_seed(task: str, variant: str, seed: int, runs: Path, train: bool, episodes: int, workers: int) -> Path:
    """The entry folder of ``<task>/<variant>`` trained with ``seed``: the zoo's own when it was
    trained with that seed, else one trained under ``runs`` (``train``) with the zoo recipe and that
    seed: its run in ``runs/runs/<variant>/seed<S>``, its entry in ``runs/entries/seed<S>``."""

    name = f"{task}/{variant}"
    shipped = zoo.entry_path(name)
    if shipped.is_dir() and zoo.Entry.read(shipped).config.get("seed_everything") == seed and zoo.Entry.read(shipped).metrics.get("eval"):
        return shipped
    plan = TrainPlan(name, recipe_configs(name), overrides=[f"--seed_everything={seed}"],
                     run_dir=runs / "runs" / variant / f"seed{seed}", root=runs / "entries" / f"seed{seed}",
                     episodes=episodes, workers=workers)
    if zoo.Entry.read(plan.entry_dir).metrics.get("eval") and not train:
        return plan.entry_dir
    if not train:
        raise UserInputError(f"experiment ablation: no {name} trained with seed {seed} (the zoo entry's seed is "
                             f"{zoo.Entry.read(shipped).config.get('seed_everything') if shipped.is_dir() else 'n/a'}); "
                             f"pass --train to train it with the zoo recipe (hours on a CPU; resumable)")
    return train_entry(plan)


def ablation_experiment(task: str = "stack_d1", variants: Sequence[str] = ABLATION_VARIANTS, seeds: Sequence[int] = (42,),
                        out: str | Path = "results/ablation", train: bool = False, episodes: int = 50, workers: int = 1,
                        runs: str | Path | None = None, record: bool = False) -> Path:
    """Table III: each variant x each training seed, evaluated under the zoo's conditions
    (:data:`equiform.zoo.EVAL_CONDITIONS` that every entry has), mean +- std over the seeds.

    ``out`` gets the table, plot and ``results.json``; the (variant, seed) pairs the zoo lacks are
    trained and kept under ``runs`` (default ``outputs/ablation/<task>``: checkpoints and entry
    folders with their weights, which do not belong beside results that are committed).
    ``record``: also write the other seeds' evaluations into each zoo entry (:func:`record_seeds`)."""

    out = Path(out)
    runs = Path(runs) if runs is not None else Path("outputs") / "ablation" / task
    entries = {(variant, int(seed)): zoo.Entry.read(_entry_for_seed(task, variant, int(seed), runs, train, episodes, workers))
               for variant in variants for seed in seeds}
    # the zoo's conditions that every entry was evaluated under (an entry trained here for a seed
    # has them all; an older folder may lack one)
    conditions = [c for c in zoo.EVAL_CONDITIONS if all(c in e.metrics["eval"] for e in entries.values())]
    cells = []
    for variant in variants:
        for seed in seeds:
            entry = entries[(variant, int(seed))]
            for cond in conditions:
                r = entry.metrics["eval"][cond]
                cells.append({"variant": variant, "seed": int(seed), "condition": cond, "entry": str(entry.path),
                              "successes": r["successes"], "episodes": r["episodes"], "success_rate": r["success_rate"],
                              "wilson95": r["wilson95"], "progress": r.get("progress", {})})
    out.mkdir(parents=True, exist_ok=True)
    stats: dict[tuple[str, str], dict[str, float]] = {}
    for variant in variants:
        for cond in conditions:
            rates = [c["success_rate"] for c in cells if c["variant"] == variant and c["condition"] == cond]
            stats[(variant, cond)] = {"mean": float(np.mean(rates)), "std": float(np.std(rates)), "seeds": len(rates)}
    write_text_atomically(out / "results.json", json.dumps({"experiment": "ablation", "task": task, "seeds": list(seeds), "cells": cells,
                                                  "summary": [{"variant": v, "condition": c, **s} for (v, c), s in stats.items()]},
                                                 indent=2) + "\n")
    def cell_text(variant: str, cond: str) -> str:
        if len(seeds) > 1:
            return f"{stats[(variant, cond)]['mean']:.1%} ± {stats[(variant, cond)]['std']:.1%}"
        return rate_with_interval(next(c for c in cells if c["variant"] == variant and c["condition"] == cond))  # one seed: no std

    rows = ["| variant | " + " | ".join(conditions) + " |", "|---|" + "---|" * len(conditions)]
    for variant in variants:
        rows.append(f"| {variant} | " + " | ".join(cell_text(variant, c) for c in conditions) + " |")
    spread = "mean ± std over training seeds" if len(seeds) > 1 else "with its 95 % Wilson interval, training seed"
    write_text_atomically(out / "table.md", f"Success rate, {spread} {list(seeds)} (each: {episodes} episodes, seeds "
                                  f"100000+), task `{task}`, zoo CPU recipe.\n\n" + "\n".join(rows) + "\n")
    _plot_ablation(out / "plot.png", task, list(variants), conditions, stats, cells, len(seeds))
    if record:
        command = (f"equiform experiment ablation --task {task} --variants {' '.join(variants)} "
                   f"--seeds {' '.join(str(s) for s in seeds)} --record")
        record_seeds(task, {v: [entries[(v, int(s))] for s in seeds] for v in variants}, command)
    return out


def record_seeds(task: str, trained: Mapping[str, Sequence[zoo.Entry]], command: str) -> list[Path]:
    """Write into each zoo entry ``<task>/<variant>`` the evaluations of the same recipe trained with
    its other seeds (``trained[variant]``, the zoo's own entry among them) as ``metrics.json``'s
    :data:`equiform.zoo.targets.SEEDS_KEY`, then regenerate the cards of the task's entries (their
    targets check the means over the seeds, and the entries compared with them). Raises
    ``UserInputError`` when the zoo's own seed is not among them or another seed's config differs
    from the entry's in its recipe or model, before any entry is written. Returns the entry folders written."""

    updates: list[tuple[zoo.Entry, list[dict[str, Any]]]] = []  # every variant checked before any entry is written
    for variant, found in trained.items():
        name = f"{task}/{variant}"
        own = zoo.Entry.read(zoo.entry_path(name), name)
        own_seed = own.config.get("seed_everything")
        if all(e.path != own.path for e in found):
            raise UserInputError(f"experiment ablation --record: {name}'s own training seed ({own_seed}) is not among --seeds "
                                 f"{sorted(e.config.get('seed_everything') for e in found)}")
        records = []
        for entry in (e for e in found if e.path != own.path):
            differs = config_recipe_difference(own.config, entry.config)
            if differs or entry.config.get("model") != own.config.get("model"):
                raise UserInputError(f"experiment ablation --record: {entry.path / zoo.CONFIG_FILE} is not {name}'s recipe with "
                                     f"another seed: {differs or 'its model section differs'}")
            records.append({"seed": entry.config.get("seed_everything"), "entry": str(entry.path),
                            "weights_sha256": (entry.metrics.get("weights") or {}).get("sha256"),
                            "eval": {c: {k: r[k] for k in ("successes", "episodes", "success_rate", "wilson95", "progress") if k in r}
                                     for c, r in (entry.metrics.get("eval") or {}).items()},
                            "measured_by": command, "date": date.today().isoformat()})
        if records:
            updates.append((own, records))
    written = []
    for own, records in updates:
        zoo.write_metrics(own.path, {**own.metrics, SEEDS_KEY: records})
        written.append(own.path)
    if written:
        for entry in zoo.list_entries():
            if entry.name.startswith(f"{task}/") and entry.metrics:
                zoo.write_card(entry.path, entry.name)
    return written


def _plot_ablation(path: Path, task: str, variants: list[str], conditions: list[str], stats: dict, cells: list[dict], n_seeds: int) -> None:
    import matplotlib  # deferred: optional dependency (the plots extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: optional dependency (the plots extra)

    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=120)
    width = 0.8 / len(conditions)
    for j, cond in enumerate(conditions):
        x = np.arange(len(variants)) + (j - (len(conditions) - 1) / 2) * width
        y = np.array([stats[(v, cond)]["mean"] for v in variants]) * 100
        if n_seeds > 1:
            err = np.array([stats[(v, cond)]["std"] for v in variants]) * 100
            yerr: Any = err
        else:  # one seed: the Wilson interval of its episodes
            one = {c["variant"]: c for c in cells if c["condition"] == cond}
            yerr = [y - np.array([one[v]["wilson95"][0] for v in variants]) * 100,
                    np.array([one[v]["wilson95"][1] for v in variants]) * 100 - y]
        ax.bar(x, y, width, yerr=yerr, capsize=3, label=cond)
    ax.set_xticks(np.arange(len(variants)), variants)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{task}: ablation ({n_seeds} seed{'s' if n_seeds > 1 else ''}; bars: "
                 f"{'std over seeds' if n_seeds > 1 else '95 % Wilson interval'})", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
