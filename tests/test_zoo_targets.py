"""The cards' target checks (equiform/zoo/targets.py): met and missed, each with its numbers; a miss
names the training budget and the next step."""

from __future__ import annotations

import json
from pathlib import Path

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
