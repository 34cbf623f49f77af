"""The zoo's acceptance targets, checked on every card (``## Targets``).

``zoo/recipes/targets.yaml`` states them; each check reads only ``metrics.json`` files (the entry's
and, for comparisons, its task's baseline entry), so a card says plainly whether the weights it
ships with meet them, with the numbers, and, for a miss, the budget that was used. A comparison
with another entry is made only when both were trained with the same recipe (the
:data:`RECIPE_KEYS` of their ``config.yaml``); otherwise the card says "not checked" and why:

- ``clean_success``: the minimum clean success rate of an entry.
- ``keeps_clean_under``: a condition (``obs_rotate_deg_180``) under which every equivariant entry
  keeps its clean success: its rate lies within the clean rate's 95 % interval. A world-frame entry
  is expected to drop below it.
- ``beats_baseline_under``: a condition (``noise_std_0.01``) under which every entry with the
  geometric denoiser and a VN encoder succeeds more often than ``<task>/<baseline>``.
- ``condition_success``: per entry, the minimum success rate under named conditions
  (``stack_d1/full: {obs_rotate_deg_180: 0.85}``).
- ``clean_margin``: per entry, its clean success against another entry of its task: at least
  ``margin`` above it (``{above: cp, margin: 0.10}``) or within ``margin`` of it
  (``{within: full, margin: 0.10}``), in success-rate units.

Where an entry's ``metrics.json`` records further training seeds of its recipe
(:data:`SEEDS_KEY`, written by ``equiform experiment ablation --record``), the rates that
``clean_success``, ``condition_success``, ``clean_margin`` and ``beats_baseline_under`` check are
the means over the shipped seed and those (:func:`headline`); ``keeps_clean_under`` is a property
of the shipped weights and checks them alone.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from equiform.stats import PLATEAU_SLOPE, curve_slope

TARGETS_FILE = Path("recipes") / "targets.yaml"  # under the zoo folder

#: the training settings two entries share when their success rates are compared (the budget, the
#: data and the optimizer; not the model's stages, which are what a comparison is about)
RECIPE_KEYS: tuple[tuple[str, str], ...] = (
    ("trainer", "max_steps"), ("trainer", "max_epochs"), ("data", "path"), ("data", "batch_size"), ("model", "lr"),
    ("model", "warmup_steps"), ("model", "lr_schedule"), ("model", "lr_schedule_steps"), ("model", "weight_decay"),
    ("model", "ema"))


#: the key of ``metrics.json`` that lists further training seeds of an entry's recipe, each
#: ``{"seed", "eval": {condition: result}, "entry", "weights_sha256", "measured_by", "date"}``
SEEDS_KEY = "training_seeds"


def recipe_difference(zoo: Path, name: str, other: str) -> str | None:
    """How entry ``other``'s recipe differs from entry ``name``'s (``"model.lr 8e-05 (this entry: 0.0003)"``),
    from their ``config.yaml``; ``None`` when they share :data:`RECIPE_KEYS` or a config is missing."""
    configs = []
    for entry in (name, other):
        path = zoo / entry / "config.yaml"
        if not path.is_file():
            return None
        configs.append(yaml.safe_load(path.read_text()) or {})
    return config_recipe_difference(*configs)


def config_recipe_difference(mine: Mapping[str, Any], theirs: Mapping[str, Any]) -> str | None:
    """How config ``theirs`` differs from ``mine`` in :data:`RECIPE_KEYS` (``None``: not at all)."""
    parts = [f"{section}.{key} {(theirs.get(section) or {}).get(key)} (this entry: {(mine.get(section) or {}).get(key)})"
             for section, key in RECIPE_KEYS if (mine.get(section) or {}).get(key) != (theirs.get(section) or {}).get(key)]
    return ", ".join(parts) or None


def headline(metrics: Mapping[str, Any], condition: str) -> dict[str, Any] | None:
    """The success rate a target checks under ``condition``: ``{"success_rate", "text"}``.

    It is the shipped weights' own evaluation, or, where :data:`SEEDS_KEY` records further training
    seeds evaluated under ``condition``, the mean over the shipped seed and those, its text naming
    every seed's rate and the shipped weights' own result. ``None``: not evaluated."""
    own = (metrics.get("eval") or {}).get(condition)
    if not own:
        return None
    others = [s for s in metrics.get(SEEDS_KEY) or [] if (s.get("eval") or {}).get(condition)]
    if not others:
        return {"success_rate": float(own["success_rate"]), "text": _rate(own)}
    seeds = [(metrics.get("training") or {}).get("seed", "shipped"), *(s["seed"] for s in others)]
    rates = [float(own["success_rate"]), *(float(s["eval"][condition]["success_rate"]) for s in others)]
    mean = sum(rates) / len(rates)
    per_seed = ", ".join(f"{seed}: {rate:.0%}" for seed, rate in zip(seeds, rates))
    return {"success_rate": mean, "text": f"mean over training seeds {mean:.1%} ({per_seed}; the shipped weights {_rate(own)})"}


def read_targets(zoo: Path) -> dict[str, Any]:
    """``zoo/recipes/targets.yaml`` as a dict (``{}`` when the zoo has none)."""
    path = zoo / TARGETS_FILE
    if not path.is_file():
        return {}
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: expected a mapping of targets, got {type(data).__name__}")
    return dict(data)


def _rate(result: Mapping[str, Any] | None) -> str:
    if not result:
        return "not measured"
    lo, hi = result["wilson95"]
    return f"{result['successes']}/{result['episodes']} ({result['success_rate']:.0%}, 95 % [{lo:.0%}, {hi:.0%}])"


def _budget(metrics: Mapping[str, Any]) -> str:
    train = metrics.get("training", {})
    steps, wall = train.get("steps"), train.get("wall_s")
    estimate = (train.get("fit_time") or {}).get("estimate_s")  # the unpaused cost (equiform.training.fit_time)
    minutes = f"{estimate / 60:.0f} min of training" if estimate else f"{wall / 60:.0f} min" if wall else None
    parts = [f"{steps:,} steps" if steps else None, minutes, train.get("machine")]
    return ", ".join(p for p in parts if p) or "budget not recorded"


def _curve_trend(metrics: Mapping[str, Any]) -> str:
    """Where the learning curve stands by the zoo's plateau test (:func:`equiform.stats.curve_slope`,
    the card's own verdict under its curve), or its first and last points when it is too short for it."""
    curve = sorted(metrics.get("learning_curve") or [], key=lambda p: int(p["step"]))
    if len(curve) < 2:
        return ""
    first, last = curve[0], curve[-1]
    slope = curve_slope(curve)
    if slope is None:
        return (f"; the learning curve went from {first['success_rate']:.0%} at step {first['step']:,} to "
                f"{last['success_rate']:.0%} at step {last['step']:,} ({last['episodes']} episodes each)")
    verb = "is on a plateau" if slope < PLATEAU_SLOPE else "is still rising"
    return (f"; the learning curve {verb} by the zoo's test ({slope:+.1f} points per 1,000 steps over its last "
            f"three points; {last['success_rate']:.0%} at step {last['step']:,}, {last['episodes']} episodes each)")


def _next_step(task: str) -> str:
    return f"Not tuned: the next thing to try is a longer run, more demonstrations or the paper-size recipe (zoo/{task}.yaml, GPU)"


def target_checks(name: str, metrics: Mapping[str, Any], stages: Mapping[str, str], zoo: Path,
                  targets: Mapping[str, Any] | None = None) -> list[str]:
    """One line per target that applies to entry ``name`` (``<task>/<variant>``), each beginning
    ``met:`` or ``missed:`` (or ``not checked:`` when a number is missing)."""
    targets = read_targets(zoo) if targets is None else targets
    evals = metrics.get("eval", {})
    clean = evals.get("clean")
    task, _, variant = name.partition("/")
    lines = []
    minimum = (targets.get("clean_success") or {}).get(name)
    if minimum is not None:
        rate = headline(metrics, "clean")
        if not rate:
            lines.append(f"not checked: clean success >= {minimum:.0%} (not evaluated)")
        elif rate["success_rate"] >= minimum - 1e-9:
            lines.append(f"met: clean success >= {minimum:.0%}: {rate['text']}")
        else:
            lines.append(f"missed: clean success >= {minimum:.0%}: {rate['text']} after {_budget(metrics)}"
                         f"{_curve_trend(metrics)}. {_next_step(task)}")
    equivariant = stages.get("encoder", "-") != "MLPPointEncoder"
    keep = targets.get("keeps_clean_under")
    if keep and clean:
        other = evals.get(keep)
        lo, _ = clean["wilson95"]
        if not other:
            lines.append(f"not checked: success under {keep} (not evaluated)")
        elif equivariant:
            held = other["success_rate"] >= lo
            lines.append(f"{'met' if held else 'missed'}: keeps its clean success under {keep}: {_rate(other)} "
                         f"vs clean {_rate(clean)}" + ("" if held else f", after {_budget(metrics)}. {_next_step(task)}"))
        else:
            dropped = other["success_rate"] < lo
            lines.append(f"{'met' if dropped else 'missed'}: a world-frame encoder drops under {keep}: {_rate(other)} "
                         f"vs clean {_rate(clean)}")
    beat = targets.get("beats_baseline_under") or {}
    baseline, condition = beat.get("baseline"), beat.get("condition")
    if baseline and condition and variant != baseline and equivariant and stages.get("denoiser") == "GeometricDenoiser":
        mine = headline(metrics, condition)
        theirs = headline(_metrics_of(zoo, f"{task}/{baseline}"), condition)
        differs = recipe_difference(zoo, name, f"{task}/{baseline}")
        if not mine or not theirs:
            lines.append(f"not checked: beats {task}/{baseline} under {condition} "
                         f"({'this entry' if not mine else task + '/' + baseline} not evaluated)")
        elif differs:
            lines.append(f"not checked: beats {task}/{baseline} under {condition} ({task}/{baseline} was trained with "
                         f"another recipe: {differs}): {mine['text']} vs {theirs['text']}")
        else:
            won = mine["success_rate"] > theirs["success_rate"]
            lines.append(f"{'met' if won else 'missed'}: beats {task}/{baseline} under {condition}: {mine['text']} "
                         f"vs {theirs['text']}" + ("" if won else f", clean {_rate(clean)}, after {_budget(metrics)}. "
                                                                f"{_next_step(task)}"))
    for condition, floor in ((targets.get("condition_success") or {}).get(name) or {}).items():
        rate = headline(metrics, condition)
        if not rate:
            lines.append(f"not checked: success under {condition} >= {floor:.0%} (not evaluated)")
        elif rate["success_rate"] >= floor - 1e-9:
            lines.append(f"met: success under {condition} >= {floor:.0%}: {rate['text']}")
        else:
            lines.append(f"missed: success under {condition} >= {floor:.0%}: {rate['text']} after {_budget(metrics)}"
                         f"{_curve_trend(metrics)}. {_next_step(task)}")
    margin_rule = (targets.get("clean_margin") or {}).get(name)
    if margin_rule:
        lines.append(_clean_margin(name, margin_rule, zoo, metrics))
    return lines


def _points(gap: float) -> str:
    """A difference of success rates in points: ``+16`` (a whole number, as from one 50-episode
    evaluation each) or ``+15.3`` (a mean over seeds)."""
    points = gap * 100
    return f"{points:+.0f}" if abs(points - round(points)) < 1e-6 else f"{points:+.1f}"


def _metrics_of(zoo: Path, name: str) -> dict[str, Any]:
    """Entry ``name``'s ``metrics.json`` under ``zoo`` (``{}`` when it has none)."""
    path = zoo / name / "metrics.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _clean_margin(name: str, rule: Mapping[str, Any], zoo: Path, metrics: Mapping[str, Any]) -> str:
    """The ``clean_margin`` line of entry ``name``: ``above`` (at least ``margin`` more) or
    ``within`` (at most ``margin`` apart) the clean success of another entry of the task (each
    side's :func:`headline` rate)."""
    task = name.partition("/")[0]
    kind = "above" if "above" in rule else "within"
    other_name = f"{task}/{rule[kind]}"
    margin = float(rule.get("margin", 0.0))
    wanted = (f"clean success >= {other_name}'s + {margin * 100:.0f} points" if kind == "above"
              else f"clean success within {margin * 100:.0f} points of {other_name}'s")
    clean, theirs = headline(metrics, "clean"), headline(_metrics_of(zoo, other_name), "clean")
    if not clean or not theirs:
        return f"not checked: {wanted} ({'this entry' if not clean else other_name} not evaluated)"
    differs = recipe_difference(zoo, name, other_name)
    if differs:
        return f"not checked: {wanted} ({other_name} was trained with another recipe: {differs}): {clean['text']} vs {theirs['text']}"
    gap = clean["success_rate"] - theirs["success_rate"]
    ok = gap >= margin - 1e-9 if kind == "above" else abs(gap) <= margin + 1e-9
    text = f"{'met' if ok else 'missed'}: {wanted}: {clean['text']} vs {theirs['text']} ({_points(gap)} points)"
    return text if ok else f"{text}, after {_budget(metrics)}. {_next_step(task)}"
