"""``equiform zoo train ENTRY``: an entry reproduced from its recipe, as resumable steps.

Each step is a function: :func:`step_config`, :func:`step_data`, :func:`step_fit`,
:func:`step_export`, :func:`step_evaluate`, :func:`step_curve`, :func:`step_final`, :func:`step_measure`,
:func:`step_reference`, :func:`step_card`; a finished step is recorded in the run directory's
``zoo_train.json`` and skipped when the command runs again.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml
from lightning.pytorch.cli import instantiate_class

from datamodules.store import ZarrEpisodeStore
from equiform.errors import EquiFormError, UserInputError
from equiform.evaluation.evaluate import EvalConfig, evaluate
from equiform.io.atomic import write_text_atomically
from equiform.io.entries import (
    METRICS_FILE,
    REPO_ROOT,
    Entry,
    entry_name,
    read_json,
    read_yaml,
    zoo_root,
    zoo_roots,
)
from equiform.io.weights import inference_tensors, read_weights
from equiform.model.policy import EquiFormPolicy
from equiform.stats import bootstrap_over_states, outcome_table
from equiform.training.checkpointing import newest_last_checkpoint
from equiform.training.fit_time import fit_time
from equiform.zoo.cards import (
    EVAL_CONDITIONS,
    MIN_CARD_EPISODES,
    eval_summary,
    write_card,
)
from equiform.zoo.export import (
    export,
    find_run_config,
    git_commit,
    machine_description,
    measure_equivariance,
    measure_latency,
    store_observation,
    write_reference,
)
from equiform.zoo.loading import from_pretrained, write_metrics


@dataclass
class TrainPlan:
    """What ``equiform zoo train ENTRY`` does (every path relative to the working directory).

    Attributes:
        entry: ``<task>/<variant>``.
        configs: the recipe's config files, merged in order (e.g. ``zoo/stack_d1.yaml``,
            ``zoo/recipes/cpu.yaml``, ``configs/ablation/full.yaml``).
        overrides: extra ``--section.key=value`` arguments for ``equiform fit``.
        run_dir: the training run's folder (checkpoints, logs, eval JSONs, ``zoo_train.json``).
        root: the zoo folder the entry is written into.
        episodes, workers, max_steps: the evaluation (>= 50 episodes for a card).
        curve_episodes: > 0: also evaluate (clean) every checkpoint the run kept (one per
            validation) on this many episodes: the learning curve (success and progress vs steps).
        final_checkpoints: > 0: also evaluate (clean, ``episodes`` each, the same initial states)
            the newest this many checkpoints the run kept, for the paper's mean over final
            checkpoints with a bootstrap interval over the initial states.
        redo: run this step and every later one again (``evaluate`` / ``curve`` / ``final`` also discard
            their result files), e.g. after a change of the evaluation code.
    """

    entry: str
    configs: list[str]
    overrides: list[str] = field(default_factory=list)
    run_dir: Path | None = None
    root: Path | None = None
    episodes: int = 50
    workers: int = 1
    max_steps: int | None = None
    latency_repeats: int = 20
    curve_episodes: int = 0
    final_checkpoints: int = 0
    redo: str | None = None

    def __post_init__(self) -> None:
        self.entry = entry_name(self.entry)
        self.run_dir = Path(self.run_dir or Path("outputs") / "zoo" / self.entry)
        self.root = Path(self.root or zoo_root())

    @property
    def entry_dir(self) -> Path:
        return self.root / self.entry

    @property
    def state_file(self) -> Path:
        return self.run_dir / "zoo_train.json"

    def fit_args(self) -> list[str]:
        args = [a for c in self.configs for a in ("--config", str(c))]
        return [*args, *self.overrides, f"--trainer.default_root_dir={self.run_dir}"]

    def command(self) -> str:
        parts = ["equiform zoo train", self.entry, *(f"--config {c}" for c in self.configs), *self.overrides]
        return " ".join(parts)


def recipes_file() -> Path:
    """The shipped entries' recipes: ``recipes/entries.yaml`` of the first zoo folder that has one
    (:func:`~equiform.io.entries.zoo_roots`), else the source checkout's (it may not exist)."""
    candidates = [r / "recipes" / "entries.yaml" for r in zoo_roots()] + [REPO_ROOT / "zoo" / "recipes" / "entries.yaml"]
    return next((c for c in candidates if c.is_file()), candidates[-1])


def recipe_configs(entry: str, recipes: str | Path | None = None) -> list[str]:
    """The config files of a shipped entry's recipe (``zoo/recipes/entries.yaml``), in merge order.

    Paths are relative to the repository root; they are returned relative to the working directory
    when it is the repository root (the recorded command stays short), else absolute.

    Raises:
        UserInputError: ``entry`` is not in the recipes file (the message lists the entries there).
    """
    entry = entry_name(entry)
    recipes = Path(recipes) if recipes is not None else recipes_file()
    if not recipes.is_file():
        raise UserInputError(f"zoo train {entry}: no recipes file {str(recipes)!r}; set EQUIFORM_ZOO to a zoo folder with "
                             f"recipes/entries.yaml (the source checkout's zoo/), or pass the recipe's config files with --config")
    table = read_yaml(recipes)
    if entry not in table:
        raise UserInputError(f"zoo train {entry}: no recipe for this entry in {str(recipes)!r} (it has: {', '.join(sorted(table))}); "
                             f"pass the recipe's config files with --config")
    configs = [str(c) for c in table[entry]]
    base = recipes.resolve().parents[2]  # <repository>/zoo/recipes/entries.yaml: paths are relative to <repository>
    if Path.cwd().resolve() == base:
        return configs
    return [str(base / c) for c in configs]


def equiform_subprocess(args: Sequence[str]) -> subprocess.CompletedProcess:
    """``equiform ARGS`` in a fresh interpreter (fit owns its process: signals, threads, exit status)."""
    return subprocess.run([sys.executable, "-m", "equiform.cli", *args], text=True, stdout=subprocess.PIPE if "--print_config" in args else None)


def load_state(plan: TrainPlan) -> dict[str, Any]:
    state = json.loads(plan.state_file.read_text()) if plan.state_file.is_file() else {}
    recorded = state.get("recipe")
    recipe = {"configs": [str(c) for c in plan.configs], "overrides": plan.overrides}
    if recorded is not None and recorded != recipe:
        raise UserInputError(
            f"zoo train {plan.entry}: run folder {str(plan.run_dir)!r} was started with {recorded}, not {recipe}; "
            f"pass the same --config files, or another --run-dir for a new run"
        )
    state["recipe"] = recipe
    state.setdefault("steps", {})
    return state


def save_state(plan: TrainPlan, state: Mapping[str, Any]) -> None:
    write_text_atomically(plan.state_file, json.dumps(state, indent=2) + "\n")


def step_config(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Resolve the recipe (``equiform fit --print_config``) into ``run_dir/recipe.yaml``."""
    r = equiform_subprocess(["fit", *plan.fit_args(), "--print_config"])
    if r.returncode != 0:
        raise UserInputError(f"zoo train {plan.entry}: the recipe does not parse (`equiform fit {' '.join(plan.fit_args())}` "
                             f"exited with status {r.returncode}; its error is printed above)")
    write_text_atomically(plan.run_dir / "recipe.yaml", r.stdout)
    state["steps"]["config"] = {"done": True}


def _recipe(plan: TrainPlan) -> dict[str, Any]:
    return yaml.safe_load((plan.run_dir / "recipe.yaml").read_text())


def step_data(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Create the recipe's demonstrations (``data.recipe``) unless the store exists."""
    data = _recipe(plan).get("data") or {}
    path = Path(str(data.get("path")))
    record: dict[str, Any] = {"path": str(path), "generated": False}
    if not path.exists():
        if not isinstance(data.get("recipe"), Mapping):
            raise UserInputError(f"zoo train {plan.entry}: data.path {str(path)!r} does not exist and the recipe sets no "
                                 f"data.recipe; generate it (`equiform data generate`) or set that key")

        recipe = instantiate_class((), data["recipe"])
        start = time.perf_counter()
        recipe.create(path)  # as the datamodule's prepare_data does
        record.update(generated=True, **recipe.describe(), wall_s=round(time.perf_counter() - start, 1))
    else:
        store = ZarrEpisodeStore(path)
        record["episodes"] = int(store.num_episodes)
        if "seed" in store.attrs:  # `equiform data generate` records its first seed
            record["generator_seed"] = int(store.attrs["seed"])
    state["steps"]["data"] = {**record, "done": True}


def step_fit(plan: TrainPlan, state: dict[str, Any]) -> None:
    """``equiform fit`` with the recipe, resuming from ``last.ckpt`` (``--ckpt_path auto``); wall time adds up."""
    start = time.perf_counter()
    r = equiform_subprocess(["fit", *plan.fit_args(), "--ckpt_path=auto"])
    rec = state["steps"].setdefault("fit", {"wall_s": 0.0})
    rec["wall_s"] = round(rec.get("wall_s", 0.0) + time.perf_counter() - start, 1)
    if r.returncode != 0:
        save_state(plan, state)
        if r.returncode in (130, 143):  # preempted: last.ckpt saved; the next run resumes
            raise SystemExit(r.returncode)
        raise EquiFormError(f"zoo train {plan.entry}: equiform fit exited with status {r.returncode} (its error is above); "
                            f"rerun the same command to resume from {str(plan.run_dir / 'checkpoints' / 'last.ckpt')!r}")
    rec.update(done=True, machine=machine_description(), commit=git_commit())


def step_export(plan: TrainPlan, state: dict[str, Any]) -> None:
    """``last.ckpt`` of the run → the entry folder."""
    fit = state["steps"].get("fit", {})
    data = state["steps"].get("data", {})
    entry = plan.entry_dir
    training = {"command": plan.command(), "wall_s": fit.get("wall_s"), "machine": fit.get("machine"), "commit": fit.get("commit")}
    entry.mkdir(parents=True, exist_ok=True)
    prior = read_json(entry / METRICS_FILE) if (entry / METRICS_FILE).is_file() else {}
    write_metrics(entry, {**prior, "training": {**prior.get("training", {}), **training},
                          "data": {**prior.get("data", {}), **{k: data[k] for k in ("episodes", "generator_seed") if k in data}}})
    ckpt = newest_last_checkpoint(plan.run_dir / "checkpoints")
    if ckpt is None:
        raise UserInputError(f"zoo train {plan.entry}: no last.ckpt in {str(plan.run_dir / 'checkpoints')!r} to export; "
                             f"run the fit step (`--redo fit`)")
    export(ckpt, entry, run_config=find_run_config(ckpt) or plan.run_dir / "recipe.yaml",
           task=entry_name(plan.entry).split("/")[0])
    state["steps"]["export"] = {"done": True, "sha256": Entry.read(entry).metrics["weights"]["sha256"]}


def step_evaluate(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The evaluation conditions (:data:`EVAL_CONDITIONS`), each into ``run_dir/eval_<condition>.json``;
    a condition already evaluated on these weights is skipped."""
    sha = state["steps"]["export"]["sha256"]
    task = Entry.read(plan.entry_dir).task
    for name, overrides in EVAL_CONDITIONS.items():
        out = plan.run_dir / f"eval_{name}.json"
        if out.is_file() and json.loads(out.read_text()).get("weights_sha256") == sha:
            continue
        cfg = EvalConfig(task=str(task), checkpoint=str(plan.entry_dir), episodes=plan.episodes, workers=plan.workers,
                         max_steps=plan.max_steps, **overrides)  # type: ignore[arg-type]
        result = evaluate(cfg)
        result["weights_sha256"] = sha
        write_text_atomically(out, json.dumps(result, indent=2) + "\n")
    state["steps"]["evaluate"] = {"done": True, "sha256": sha}


_STEP_IN_NAME = re.compile(r"step(\d+)\.ckpt$")


def cached_evaluation(out: Path, cfg: EvalConfig) -> dict[str, Any]:
    """``evaluate(cfg)``, kept in ``out``: a rerun reads it back unless it holds another number of episodes."""
    result = json.loads(out.read_text()) if out.is_file() else None
    if result is None or result.get("episodes") != cfg.episodes:
        result = evaluate(cfg)
        write_text_atomically(out, json.dumps(result, indent=2) + "\n")
    return result


def step_curve(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The learning curve: every kept checkpoint ``*step<N>.ckpt`` of the run evaluated clean on
    ``curve_episodes`` episodes (seeds 100000+), each into ``run_dir/curve_step<N>.json``."""
    sha = state["steps"]["export"]["sha256"]
    if plan.curve_episodes <= 0:
        state["steps"]["curve"] = {"done": True, "sha256": sha, "points": []}
        return
    task = str(Entry.read(plan.entry_dir).task)
    found = kept_checkpoints(plan.run_dir)
    points = []
    for step, ckpt in found:
        out = plan.run_dir / f"curve_step{step}.json"
        if not out.is_file() and (headline := _headline_clean_evaluation(plan, sha, ckpt)) is not None:
            write_text_atomically(out, json.dumps(headline, indent=2) + "\n")
        result = cached_evaluation(out, EvalConfig(
            task=task, checkpoint=str(ckpt), episodes=plan.curve_episodes, workers=plan.workers, max_steps=plan.max_steps))
        summary = eval_summary(result)
        points.append({"step": step, **{k: summary[k] for k in ("episodes", "successes", "success_rate", "wilson95", "progress")}})
    state["steps"]["curve"] = {"done": True, "sha256": sha, "points": points}


def _headline_clean_evaluation(plan: TrainPlan, sha: str, ckpt: Path) -> dict[str, Any] | None:
    """The evaluate step's clean result (``eval_clean.json``) for the learning-curve point of
    ``ckpt`` when that checkpoint holds exactly the exported weights (the run's final kept
    checkpoint, saved with ``last.ckpt``) and the result has ``curve_episodes`` episodes: the same
    weights on the same initial states, so evaluating them again would repeat it episode by episode."""
    clean = plan.run_dir / "eval_clean.json"
    if not clean.is_file():
        return None
    result = json.loads(clean.read_text())
    if result.get("weights_sha256") != sha or result.get("episodes") != plan.curve_episodes:
        return None
    exported, _ = read_weights(plan.entry_dir)
    kept = inference_tensors(EquiFormPolicy.load_checkpoint_safely(str(ckpt)))
    if kept.keys() != exported.keys() or not all(torch.equal(kept[k], exported[k]) for k in kept):
        return None
    return {**result, "reused_from": f"{clean.name} (the exported weights, the same initial states)"}


def kept_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """The run's kept checkpoints ``*step<N>.ckpt`` as ``(N, path)``, oldest first."""
    return sorted(((int(m.group(1)), p) for p in (run_dir / "checkpoints").glob("*.ckpt")
                   if (m := _STEP_IN_NAME.search(p.name))), key=lambda x: x[0])


def step_final(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The newest ``final_checkpoints`` kept checkpoints evaluated clean on ``episodes`` episodes
    each (the same initial states), into ``run_dir/final_step<N>.json`` (or read from the learning
    curve's ``curve_step<N>.json`` of as many episodes); the step records their
    mean success with a bootstrap interval over the initial states (:func:`equiform.stats.bootstrap_over_states`)."""
    sha = state["steps"]["export"]["sha256"]
    if plan.final_checkpoints <= 0:
        state["steps"]["final"] = {"done": True, "sha256": sha, "summary": None}
        return
    found = kept_checkpoints(plan.run_dir)[-plan.final_checkpoints:]
    if len(found) < plan.final_checkpoints:
        raise UserInputError(f"zoo train {plan.entry}: --final-checkpoints {plan.final_checkpoints} but the run kept "
                             f"{len(found)} checkpoints in {str(plan.run_dir / 'checkpoints')!r}")
    task = str(Entry.read(plan.entry_dir).task)
    runs = [_final_evaluation(plan, task, step, ckpt) for step, ckpt in found]
    table, seeds = outcome_table(runs)
    lo, hi = bootstrap_over_states(table)
    summary = {"steps": [s for s, _ in found], "episodes": len(seeds), "mean_success_rate": float(table.mean()),
               "bootstrap95": [round(lo, 6), round(hi, 6)]}
    state["steps"]["final"] = {"done": True, "sha256": sha, "summary": summary}


def _final_evaluation(plan: TrainPlan, task: str, step: int, ckpt: Path) -> dict[str, Any]:
    """One final checkpoint's clean evaluation: the learning curve's point when it holds the same
    number of episodes (the same checkpoint on the same initial states), else ``final_step<N>.json``."""
    curve = plan.run_dir / f"curve_step{step}.json"
    if curve.is_file():
        point = json.loads(curve.read_text())
        if point.get("episodes") == plan.episodes:
            return point
    return cached_evaluation(plan.run_dir / f"final_step{step}.json", EvalConfig(
        task=task, checkpoint=str(ckpt), episodes=plan.episodes, workers=plan.workers, max_steps=plan.max_steps))


def step_measure(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Latency at batch 1 and (VN entries) the equivariance error, on a frame of the training store."""
    policy = from_pretrained(plan.entry_dir)
    store = (_recipe(plan).get("data") or {}).get("path")
    obs = store_observation(policy, store)
    state["steps"]["measure"] = {"done": True, "sha256": state["steps"]["export"]["sha256"],
                                 "latency": measure_latency(policy, obs, plan.latency_repeats),
                                 "equivariance_error": measure_equivariance(policy, obs)}


def step_reference(plan: TrainPlan, state: dict[str, Any]) -> None:
    """The backward-compatibility record (:func:`write_reference`) on a frame of the training store."""
    policy = from_pretrained(plan.entry_dir)
    obs = store_observation(policy, (_recipe(plan).get("data") or {}).get("path"))
    write_reference(plan.entry_dir, obs)
    state["steps"]["reference"] = {"done": True, "sha256": state["steps"]["export"]["sha256"]}


def step_card(plan: TrainPlan, state: dict[str, Any]) -> None:
    """Everything measured → ``metrics.json``, then the card."""
    entry = plan.entry_dir
    metrics = read_json(entry / METRICS_FILE)
    data = dict(metrics.get("data", {}))
    store = Path(str((_recipe(plan).get("data") or {}).get("path")))
    if "generator_seed" not in data and store.exists():  # a store made by `equiform data generate` records its seed
        attrs = ZarrEpisodeStore(store).attrs
        if "seed" in attrs:
            data["generator_seed"] = int(attrs["seed"])
    metrics["data"] = data
    training = dict(metrics.get("training", {}))
    timing = fit_time(plan.run_dir, training.get("steps"))
    if timing is not None:  # from the run's logs: also counts the segments of a resumed fit that were killed
        training["fit_time"] = timing
    metrics["training"] = training
    metrics["eval"] = {name: eval_summary(json.loads((plan.run_dir / f"eval_{name}.json").read_text()))
                       for name in EVAL_CONDITIONS}
    measured = state["steps"]["measure"]
    metrics["latency"], metrics["equivariance_error"] = measured["latency"], measured["equivariance_error"]
    points = state["steps"].get("curve", {}).get("points") or []
    if points:
        metrics["learning_curve"] = points
    else:
        metrics.pop("learning_curve", None)
    final = state["steps"].get("final", {}).get("summary")
    if final:
        metrics["final_checkpoints"] = final
    else:
        metrics.pop("final_checkpoints", None)
    write_metrics(entry, metrics)
    write_card(entry, plan.entry)
    state["steps"]["card"] = {"done": True, "sha256": state["steps"]["export"]["sha256"]}


def _entry_holds_the_export(plan: TrainPlan, state: Mapping[str, Any]) -> bool:
    """False when the export step is recorded as done but the entry folder's weights are not the
    ones it exported (the folder was restored, e.g. by ``git checkout``, or removed): the later
    steps evaluate and describe the folder's weights, so they must be those of this run."""
    export_rec = state["steps"].get("export", {})
    if not export_rec.get("done"):
        return True
    try:
        entry = Entry.read(plan.entry_dir)
    except (OSError, EquiFormError):
        return False
    return entry.has_weights and entry.metrics.get("weights", {}).get("sha256") == export_rec.get("sha256")


TRAIN_STEPS: tuple[tuple[str, Callable[[TrainPlan, dict[str, Any]], None]], ...] = (
    ("config", step_config), ("data", step_data), ("fit", step_fit), ("export", step_export),
    ("evaluate", step_evaluate), ("curve", step_curve), ("final", step_final), ("measure", step_measure), ("reference", step_reference), ("card", step_card),
)


def train_entry(plan: TrainPlan, log: Callable[[str], None] = print) -> Path:
    """Run the steps of ``zoo train`` in order, skipping those ``zoo_train.json`` records as done
    (the later steps also re-run when the exported weights changed). Returns the entry folder."""
    if plan.episodes < 1:
        raise UserInputError(f"--episodes must be >= 1 (>= {MIN_CARD_EPISODES} for a card), got {plan.episodes}")
    plan.run_dir.mkdir(parents=True, exist_ok=True)
    state = load_state(plan)
    if plan.redo is not None:
        names = [n for n, _ in TRAIN_STEPS]
        if plan.redo not in names:
            raise UserInputError(f"--redo {plan.redo!r}: not a step of zoo train (steps: {', '.join(names)})")
        for name in names[names.index(plan.redo):]:
            state["steps"].pop(name, None)
            if name == "evaluate":
                for f in plan.run_dir.glob("eval_*.json"):
                    f.unlink()
            if name == "curve":
                for f in plan.run_dir.glob("curve_step*.json"):
                    f.unlink()
            if name == "final":
                for f in plan.run_dir.glob("final_step*.json"):
                    f.unlink()
    if not _entry_holds_the_export(plan, state):
        log(f"zoo train {plan.entry}: {str(plan.entry_dir)!r} no longer holds the weights this run exported; exporting again")
        state["steps"].pop("export", None)
    for name, step in TRAIN_STEPS:
        rec = state["steps"].get(name, {})
        current = state["steps"].get("export", {}).get("sha256")
        if rec.get("done") and ("sha256" not in rec or rec["sha256"] == current):
            log(f"zoo train {plan.entry}: {name}: done earlier, skipped")
            continue
        log(f"zoo train {plan.entry}: {name} ...")
        step(plan, state)
        save_state(plan, state)
    return plan.entry_dir


def evaluate_entry(entry_dir: str | Path, conditions: Sequence[str] | None = None, episodes: int = 50,
                   workers: int = 1, max_steps: int | None = None) -> dict[str, Any]:
    """Evaluate a shipped entry folder on card conditions (:data:`EVAL_CONDITIONS`) with its own
    weights, and record each in its ``metrics.json`` (after each condition, so an interrupted run
    keeps what it finished); default: every condition its card lacks. For entries whose training
    run is gone (``zoo train``'s evaluate step needs the run folder). Returns the metrics; the
    card is rewritten by the caller (:func:`equiform.zoo.cards.write_card`)."""
    entry = Entry.read(Path(entry_dir))
    metrics = read_json(entry.path / METRICS_FILE)
    evals = dict(metrics.get("eval", {}))
    names = list(conditions) if conditions else [c for c in EVAL_CONDITIONS if not evals.get(c)]
    unknown = [c for c in names if c not in EVAL_CONDITIONS]
    if unknown:
        raise UserInputError(f"equiform zoo evaluate: unknown condition {unknown[0]!r}; the card's are {', '.join(EVAL_CONDITIONS)}")
    if entry.task is None:
        raise UserInputError(f"zoo entry {str(entry.path)!r}: its config names no simulated task to evaluate on")
    for name in names:
        cfg = EvalConfig(task=str(entry.task), checkpoint=str(entry.path), episodes=episodes, workers=workers,
                         max_steps=max_steps, **EVAL_CONDITIONS[name])  # type: ignore[arg-type]
        record = eval_summary(evaluate(cfg))
        record.update(measured_by="equiform zoo evaluate", date=time.strftime("%Y-%m-%d"),
                      weights_sha256=metrics.get("weights", {}).get("sha256"))
        evals[name] = record
        metrics["eval"] = evals
        write_metrics(entry.path, metrics)
    return metrics
