"""The cards' target checks (equiform/zoo/targets.py): met and missed, each with its numbers; a miss
names the training budget and the next step."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from equiform.zoo.targets import target_checks

TARGETS = {"clean_success": {"t/full": 0.6}, "keeps_clean_under": "rot",
           "beats_baseline_under": {"baseline": "dp3", "condition": "noise"}}
VN = {"denoiser": "GeometricDenoiser", "encoder": "VNCanonicalEncoder"}


def result(successes: int, lo: float, hi: float, episodes: int = 50) -> dict:
    return {"successes": successes, "episodes": episodes, "success_rate": successes / episodes, "wilson95": [lo, hi]}


def metrics(clean: dict, rot: dict, noise: dict) -> dict:
    return {"eval": {"clean": clean, "rot": rot, "noise": noise},
            "training": {"steps": 8000, "fit_time": {"estimate_s": 6000.0}, "machine": "2 CPU cores"}}


def write_baseline(zoo: Path, noise: dict) -> None:
    (zoo / "t" / "dp3").mkdir(parents=True)
    (zoo / "t" / "dp3" / "metrics.json").write_text(json.dumps({"eval": {"noise": noise}}))


def test_all_met(tmp_path: Path) -> None:
    write_baseline(tmp_path, result(3, 0.02, 0.16))
    lines = target_checks("t/full", metrics(result(35, 0.56, 0.81), result(34, 0.54, 0.79), result(20, 0.27, 0.54)),
                          VN, tmp_path, TARGETS)
    assert [line.split(":")[0] for line in lines] == ["met", "met", "met"]
    assert "35/50 (70%" in lines[0] and "vs 3/50 (6%" in lines[2]
    assert not any("needs next" in line for line in lines)


def test_misses_say_numbers_budget_and_next_step(tmp_path: Path) -> None:
    write_baseline(tmp_path, result(3, 0.02, 0.16))
    lines = target_checks("t/full", metrics(result(19, 0.26, 0.52), result(5, 0.04, 0.21), result(3, 0.02, 0.16)),
                          VN, tmp_path, TARGETS)
    assert [line.split(":")[0] for line in lines] == ["missed", "missed", "missed"]
    for line in lines:
        assert "8,000 steps, 100 min of training, 2 CPU cores" in line and "zoo/t.yaml, GPU" in line
    assert "19/50 (38%" in lines[0] and "5/50 (10%" in lines[1] and "clean 19/50" in lines[2]


def test_world_frame_entry_is_expected_to_drop(tmp_path: Path) -> None:
    lines = target_checks("t/dp3", metrics(result(9, 0.10, 0.31), result(0, 0.0, 0.07), result(3, 0.02, 0.16)),
                          {"encoder": "MLPPointEncoder"}, tmp_path, TARGETS)
    assert lines == ["met: a world-frame encoder drops under rot: 0/50 (0%, 95 % [0%, 7%]) vs clean 9/50 (18%, 95 % [10%, 31%])"]


def test_condition_floor_and_clean_margins(tmp_path: Path) -> None:
    targets = {"condition_success": {"t/full": {"rot": 0.85}},
               "clean_margin": {"t/full": {"above": "cp", "margin": 0.10}, "t/flow": {"within": "full", "margin": 0.10}}}
    (tmp_path / "t" / "cp").mkdir(parents=True)
    (tmp_path / "t" / "cp" / "metrics.json").write_text(json.dumps({"eval": {"clean": result(30, 0.47, 0.72)}}))
    full = metrics(result(36, 0.58, 0.83), result(44, 0.76, 0.94), result(20, 0.27, 0.54))
    lines = target_checks("t/full", full, VN, tmp_path, targets)
    assert lines == ["met: success under rot >= 85%: 44/50 (88%, 95 % [76%, 94%])",
                     "met: clean success >= t/cp's + 10 points: 36/50 (72%, 95 % [58%, 83%]) vs "
                     "30/50 (60%, 95 % [47%, 72%]) (+12 points)"]
    low = metrics(result(33, 0.52, 0.78), result(40, 0.66, 0.88), result(20, 0.27, 0.54))
    lines = target_checks("t/full", low, VN, tmp_path, targets)
    assert lines[0].startswith("missed: success under rot >= 85%: 40/50 (80%") and "8,000 steps" in lines[0]
    assert lines[1].startswith("missed: clean success >= t/cp's + 10 points") and "(+6 points)" in lines[1]
    (tmp_path / "t" / "full").mkdir()
    (tmp_path / "t" / "full" / "metrics.json").write_text(json.dumps(full))
    flow = target_checks("t/flow", metrics(result(4, 0.02, 0.19), result(4, 0.02, 0.19), result(4, 0.02, 0.19)), VN,
                         tmp_path, targets)
    assert flow[0].startswith("missed: clean success within 10 points of t/full's") and "(-64 points)" in flow[0]
    assert target_checks("t/geo", full, VN, tmp_path, {"clean_margin": {"t/geo": {"above": "nope", "margin": 0.1}}}) == [
        "not checked: clean success >= t/nope's + 10 points (t/nope not evaluated)"]


def test_a_comparison_with_an_entry_of_another_recipe_is_not_checked(tmp_path: Path) -> None:
    targets = {"clean_margin": {"t/full": {"above": "cp", "margin": 0.10}}, **TARGETS}
    write_baseline(tmp_path, result(3, 0.02, 0.16))
    (tmp_path / "t" / "cp").mkdir(parents=True)
    (tmp_path / "t" / "cp" / "metrics.json").write_text(json.dumps({"eval": {"clean": result(21, 0.29, 0.56)}}))
    recipe = {"trainer": {"max_steps": 8000}, "data": {"batch_size": 32}, "model": {"lr": 3e-4, "encoder": {"a": 1}}}
    for entry, lr in (("full", 3e-4), ("cp", 8e-5), ("dp3", 3e-4)):
        (tmp_path / "t" / entry).mkdir(parents=True, exist_ok=True)
        model = {**recipe["model"], "lr": lr, "encoder": {"class": entry}}  # the stages may differ, the recipe not
        (tmp_path / "t" / entry / "config.yaml").write_text(yaml.safe_dump({**recipe, "model": model}))
    full = metrics(result(35, 0.56, 0.81), result(35, 0.56, 0.81), result(25, 0.37, 0.63))
    lines = target_checks("t/full", full, VN, tmp_path, targets)
    assert lines[2] == "met: beats t/dp3 under noise: 25/50 (50%, 95 % [37%, 63%]) vs 3/50 (6%, 95 % [2%, 16%])"
    assert lines[3] == ("not checked: clean success >= t/cp's + 10 points (t/cp was trained with another recipe: "
                        "model.lr 8e-05 (this entry: 0.0003)): 35/50 (70%, 95 % [56%, 81%]) vs 21/50 (42%, 95 % [29%, 56%])")


def test_a_miss_states_the_curve_by_the_same_plateau_test_as_the_card(tmp_path: Path) -> None:
    def curve(*rates: float) -> list[dict]:
        return [{"step": 2000 * (i + 1), "success_rate": r, "episodes": 50} for i, r in enumerate(rates)]

    targets = {"clean_success": {"t/full": 0.9}}
    m = metrics(result(43, 0.74, 0.93), result(42, 0.71, 0.92), result(32, 0.5, 0.76))
    # the last point is above the middle one, but the last three lie on +2 points per 1,000 steps: a plateau
    flat = target_checks("t/full", {**m, "learning_curve": curve(0.48, 0.70, 0.84, 0.78, 0.84, 0.86)}, VN, tmp_path, targets)
    assert "the learning curve is on a plateau by the zoo's test (+2.0 points per 1,000 steps" in flat[0]
    assert "86% at step 12,000, 50 episodes each" in flat[0]
    rising = target_checks("t/full", {**m, "learning_curve": curve(0.2, 0.4, 0.6)}, VN, tmp_path, targets)
    assert "the learning curve is still rising by the zoo's test (+10.0 points per 1,000 steps" in rising[0]
    short = target_checks("t/full", {**m, "learning_curve": curve(0.2, 0.4)}, VN, tmp_path, targets)
    assert "the learning curve went from 20% at step 2,000 to 40% at step 4,000 (50 episodes each)" in short[0]


def test_targets_check_the_mean_over_recorded_training_seeds(tmp_path: Path) -> None:
    targets = {"clean_success": {"t/full": 0.8}, "condition_success": {"t/full": {"rot": 0.8}},
               "clean_margin": {"t/full": {"above": "cp", "margin": 0.10}}}
    full = metrics(result(43, 0.74, 0.93), result(42, 0.71, 0.92), result(30, 0.47, 0.72))
    full["training"]["seed"] = 42
    full["training_seeds"] = [{"seed": 43, "eval": {"clean": result(38, 0.62, 0.86), "rot": result(39, 0.64, 0.87)}},
                              {"seed": 44, "eval": {"clean": result(39, 0.64, 0.87), "rot": result(40, 0.66, 0.88)}}]
    (tmp_path / "t" / "cp").mkdir(parents=True)
    cp = {"eval": {"clean": result(35, 0.56, 0.81)}, "training": {"seed": 42},
          "training_seeds": [{"seed": 43, "eval": {"clean": result(30, 0.47, 0.72)}}]}
    (tmp_path / "t" / "cp" / "metrics.json").write_text(json.dumps(cp))
    clean, rot, margin = target_checks("t/full", full, VN, tmp_path, targets)
    # clean: (86 + 76 + 78) / 3 = 80.0 % >= 80 %, though two of the three seeds are below it
    assert clean == ("met: clean success >= 80%: mean over training seeds 80.0% (42: 86%, 43: 76%, 44: 78%; "
                     "the shipped weights 43/50 (86%, 95 % [74%, 93%]))")
    assert rot.startswith("met: success under rot >= 80%: mean over training seeds 80.7%")
    # cp's mean over its two seeds: (70 + 60) / 2 = 65 %; 80.0 - 65.0 = +15 points
    assert margin.startswith("met: clean success >= t/cp's + 10 points: mean over training seeds 80.0%")
    assert "vs mean over training seeds 65.0% (42: 70%, 43: 60%" in margin and margin.endswith("(+15 points)")
    full["training_seeds"][1]["eval"]["clean"] = result(37, 0.60, 0.84)  # (86 + 76 + 74) / 3 = 78.7 %
    clean, _, margin = target_checks("t/full", full, VN, tmp_path, targets)
    assert clean.startswith("missed: clean success >= 80%: mean over training seeds 78.7%") and "8,000 steps" in clean
    assert margin.startswith("met:") and margin.endswith("(+13.7 points)")
    # the shipped weights alone check their equivariance (keeps_clean_under), not the seeds' mean
    (keep,) = target_checks("t/full", full, VN, tmp_path, {"keeps_clean_under": "rot"})
    assert keep == "met: keeps its clean success under rot: 42/50 (84%, 95 % [71%, 92%]) vs clean 43/50 (86%, 95 % [74%, 93%])"
