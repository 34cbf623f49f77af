"""``equiform experiment recipe``: a training-recipe study, each setting's learning curve in CPU hours.

A study file (YAML) names a zoo entry, whose recipe (``zoo/recipes/entries.yaml``) every setting
starts from, and the settings, each a list of extra ``equiform fit`` arguments::

    entry: stack_d1/full
    curve_episodes: 20          # clean episodes per kept checkpoint (initial states 100000+)
    settings:
      lr8e-5: [--trainer.max_steps=40000, --trainer.val_check_interval=2000, --model.lr=8.0e-5]
      lr3e-4: [--trainer.max_steps=4000, --model.lr_schedule_steps=40000, --trainer.val_check_interval=2000,
               --model.lr=3.0e-4]    # the first 4,000 steps of the same 40,000-step schedule

Each setting trains in ``RUNS/<name>`` (default ``outputs/recipe/<task>_<variant>/runs``) with
``--train``: resumable (``--ckpt_path auto``), and changing a setting's arguments (a larger
``max_steps``) resumes it. Every kept checkpoint ``*step<N>.ckpt`` is evaluated into
``RUNS/<name>/curve_step<N>.json`` (kept: a rerun evaluates only what is new), and ``OUT``
(default: the folder of ``RUNS``) gets ``results.json``, ``table.md`` and ``plot.png``: success
against CPU hours (steps x the run's median seconds per step,
:func:`equiform.training.fit_time.fit_time`) and the zoo's plateau test
(:func:`equiform.stats.curve_slope`) on each curve.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from equiform.errors import EquiFormError, UserInputError
from equiform.evaluation.evaluate import EvalConfig
from equiform.experiments.zoo_train import (
    cached_evaluation,
    equiform_subprocess,
    kept_checkpoints,
    recipe_configs,
)
from equiform.io.atomic import write_text_atomically
from equiform.io.entries import entry_name
from equiform.stats import PLATEAU_SLOPE, curve_slope
from equiform.training.fit_time import fit_time
from equiform.zoo.cards import eval_summary


@dataclass
class Setting:
    """One recipe of the study: its name (a folder name) and extra ``equiform fit`` arguments."""

    name: str
    args: list[str]


@dataclass
class Study:
    entry: str
    settings: list[Setting]
    curve_episodes: int = 20
    configs: list[str] = field(default_factory=list)

    @property
    def task(self) -> str:
        return self.entry.split("/")[0]


def read_study(path: str | Path) -> Study:
    """The study file at ``path``; a one-line ``UserInputError`` naming the key for a malformed one."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"experiment recipe: no study file {str(path)!r}")
    raw = yaml.safe_load(path.read_text()) or {}
    if not isinstance(raw, Mapping) or not isinstance(raw.get("entry"), str):
        raise UserInputError(f"experiment recipe: {str(path)!r} must be a mapping with 'entry: <task>/<variant>'")
    settings = raw.get("settings")
    if not isinstance(settings, Mapping) or not settings:
        raise UserInputError(f"experiment recipe: {str(path)!r}: 'settings' must map setting names to lists of fit arguments")
    parsed = []
    for name, spec in settings.items():
        if not isinstance(spec, list) or not all(isinstance(a, str) and a.startswith("--") for a in spec):
            raise UserInputError(f"experiment recipe: {str(path)!r}: settings.{name} must be a list of '--key=value' "
                                 f"fit arguments, got {spec!r}")
        if "/" in str(name) or not str(name).strip():
            raise UserInputError(f"experiment recipe: {str(path)!r}: setting name {name!r} must be a non-empty folder name")
        parsed.append(Setting(str(name), list(spec)))
    episodes = raw.get("curve_episodes", 20)
    if not isinstance(episodes, int) or episodes < 1:
        raise UserInputError(f"experiment recipe: {str(path)!r}: curve_episodes must be a positive integer, got {episodes!r}")
    entry = entry_name(raw["entry"])
    return Study(entry, parsed, episodes, recipe_configs(entry))


def fit_arguments(study: Study, setting: Setting, run_dir: Path) -> list[str]:
    """The ``equiform fit`` arguments of one setting (the entry's recipe, then the setting's own)."""
    return [*(a for c in study.configs for a in ("--config", c)), *setting.args, f"--trainer.default_root_dir={run_dir}"]


def train_setting(study: Study, setting: Setting, run_dir: Path) -> None:
    """``equiform fit`` of one setting, resumed from its ``last.ckpt``; skipped when ``fit_done.json``
    records a finished fit with the same arguments."""
    done = run_dir / "fit_done.json"
    if done.is_file() and json.loads(done.read_text()).get("args") == setting.args:
        return
    r = equiform_subprocess(["fit", *fit_arguments(study, setting, run_dir), "--ckpt_path=auto"])
    if r.returncode in (130, 143):  # preempted: last.ckpt saved; the next run resumes
        raise SystemExit(r.returncode)
    if r.returncode != 0:
        raise EquiFormError(f"experiment recipe: setting {setting.name!r}: equiform fit exited with status {r.returncode} "
                            f"(its error is above); rerun the same command to resume")
    write_text_atomically(done, json.dumps({"args": setting.args}) + "\n")


def setting_curve(study: Study, setting: Setting, run_dir: Path, workers: int) -> dict[str, Any]:
    """Every kept checkpoint of one setting evaluated clean (cached), with its CPU hours."""
    timing = fit_time(run_dir)
    rate = timing["s_per_step"] if timing else None
    points = []
    for step, ckpt in kept_checkpoints(run_dir):
        result = cached_evaluation(run_dir / f"curve_step{step}.json",
                                   EvalConfig(task=study.task, checkpoint=str(ckpt), episodes=study.curve_episodes, workers=workers))
        summary = eval_summary(result)
        points.append({"step": step, "cpu_hours": round(step * rate / 3600, 3) if rate else None,
                       **{k: summary[k] for k in ("episodes", "successes", "success_rate", "wilson95", "progress")}})
    slope = curve_slope(points)
    best = max(points, key=lambda p: (p["success_rate"], -p["step"])) if points else None
    return {"setting": setting.name, "args": setting.args, "s_per_step": rate, "points": points, "slope_last3": slope,
            "plateau": slope is not None and slope < PLATEAU_SLOPE, "best": best}


def recipe_experiment(study_file: str | Path, out: str | Path | None = None, train: bool = False, workers: int = 1,
                      only: Sequence[str] | None = None, runs: str | Path | None = None) -> Path:
    """Run (``train``) and evaluate the study in ``study_file`` (its settings named in ``only``, or
    all), each setting in ``runs/<name>`` (default ``outputs/recipe/<task>_<variant>/runs``); write
    the three files into ``out`` (default: the folder above ``runs``). Without ``train`` a setting's
    kept checkpoints are evaluated as they are (a run still in progress too). Returns ``out``."""
    study = read_study(study_file)
    base = Path("outputs") / "recipe" / study.entry.replace("/", "_")
    runs = Path(runs) if runs is not None else base / "runs"
    out = Path(out) if out is not None else runs.parent
    names = [s.name for s in study.settings]
    unknown = sorted(set(only or ()) - set(names))
    if unknown:
        raise UserInputError(f"experiment recipe: --settings {' '.join(unknown)}: not in {str(study_file)!r} (it has: {', '.join(names)})")
    curves = []
    for setting in (s for s in study.settings if not only or s.name in only):
        run_dir = runs / setting.name
        if train:
            run_dir.mkdir(parents=True, exist_ok=True)
            train_setting(study, setting, run_dir)
        elif not kept_checkpoints(run_dir):
            raise UserInputError(f"experiment recipe: setting {setting.name!r} has no kept checkpoints in "
                                 f"{str(run_dir / 'checkpoints')!r}; pass --train to train it (hours on a CPU; resumable)")
        curves.append(setting_curve(study, setting, run_dir, workers))
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomically(out / "results.json", json.dumps({"experiment": "recipe", "entry": study.entry, "configs": study.configs,
                                                            "curve_episodes": study.curve_episodes, "settings": curves}, indent=2) + "\n")
    write_text_atomically(out / "table.md", recipe_table(study, curves))
    plot_curves(out / "plot.png", study, curves)
    return out


def recipe_table(study: Study, curves: Sequence[Mapping[str, Any]]) -> str:
    """The study as a markdown table: one row per setting."""
    rows = ["| setting | extra fit arguments | s/step | points | best success (step, CPU h) | last | slope of last 3 (pts/1k steps) |",
            "|---|---|---:|---:|---|---|---:|"]
    for c in curves:
        pts, best = c["points"], c["best"]
        rate = f"{c['s_per_step']:.2f}" if c["s_per_step"] else "n/a"
        best_text = (f"{best['successes']}/{best['episodes']} ({best['step']:,}, {best['cpu_hours']:.1f} h)"
                     if best and best["cpu_hours"] is not None else (f"{best['successes']}/{best['episodes']}" if best else "n/a"))
        last = f"{pts[-1]['successes']}/{pts[-1]['episodes']} at {pts[-1]['step']:,}" if pts else "n/a"
        slope = f"{c['slope_last3']:+.1f}" + (" (plateau)" if c["plateau"] else "") if c["slope_last3"] is not None else "n/a"
        rows.append(f"| {c['setting']} | {' '.join(c['args']) or '(the recipe)'} | {rate} | {len(pts)} | {best_text} | {last} | {slope} |")
    head = (f"Recipe study of `{study.entry}` (its recipe: {', '.join(f'`{c}`' for c in study.configs)}): each kept checkpoint "
            f"evaluated clean on {study.curve_episodes} initial states (seeds 100000+). CPU hours = step x the run's median "
            f"s/step. Plateau: the least-squares slope of the last three points under {PLATEAU_SLOPE:g} points per 1,000 steps.\n\n")
    return head + "\n".join(rows) + "\n"


def plot_curves(path: Path, study: Study, curves: Sequence[Mapping[str, Any]]) -> None:
    """Success rate (with its Wilson interval) against CPU hours, one line per setting."""
    import matplotlib  # deferred: optional dependency (the plots extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: optional dependency (the plots extra)

    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    for c in curves:
        pts = [p for p in c["points"] if p["cpu_hours"] is not None]
        if not pts:
            continue
        x = [p["cpu_hours"] for p in pts]
        y = [100 * p["success_rate"] for p in pts]
        err = [[y_ - 100 * p["wilson95"][0] for y_, p in zip(y, pts)], [100 * p["wilson95"][1] - y_ for y_, p in zip(y, pts)]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=c["setting"])
    ax.set_xlabel("CPU hours (steps x median s/step of the run)")
    ax.set_ylabel(f"success rate (%), {study.curve_episodes} clean episodes")
    ax.set_ylim(0, 105)
    ax.set_title(f"{study.entry}: recipe study (bars: 95 % Wilson interval)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
