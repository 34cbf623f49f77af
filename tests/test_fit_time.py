"""The training time of a resumed run, read back from its TensorBoard logs (equiform.training.fit_time)."""

from __future__ import annotations

from pathlib import Path

import pytest

from equiform.training.fit_time import describe, fit_time


def _segment(run: Path, version: int, steps: range, t0: float, s_per_step: float, pause_after: int | None = None,
             pause_s: float = 0.0) -> None:
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run / "lightning_logs" / f"version_{version}"))
    t = t0
    for i, step in enumerate(steps):
        if i:
            t += s_per_step * (step - steps[i - 1])
        if pause_after is not None and step == pause_after + steps.step:
            t += pause_s
        writer.add_scalar("train/loss", 1.0 / (step + 1), step, walltime=t)
        writer.add_scalar("val/loss", 0.5, step, walltime=t)  # another tag: ignored
    writer.close()


def test_a_resumed_run_with_a_pause_and_an_abandoned_start(tmp_path: Path) -> None:
    # version_0: started, abandoned at step 649 (version_1 starts over from step 49)
    _segment(tmp_path, 0, range(49, 650, 50), t0=0.0, s_per_step=2.0)
    # version_1: steps 49..3299 at 0.7 s/step, paused 1,000 s after step 1049 (kill -STOP), then killed
    _segment(tmp_path, 1, range(49, 3300, 50), t0=10_000.0, s_per_step=0.7, pause_after=1049, pause_s=1000.0)
    # version_2: resumed from the step-3000 checkpoint, to the end
    _segment(tmp_path, 2, range(3049, 8000, 50), t0=20_000.0, s_per_step=0.7)

    t = fit_time(tmp_path, steps=8000)
    assert t is not None
    assert [s["version"] for s in t["segments"]] == ["version_1", "version_2"]
    assert t["segments"][0]["wall_s"] == pytest.approx(0.7 * 3250 + 1000.0, abs=0.1)
    assert t["segments"][1]["wall_s"] == pytest.approx(0.7 * 4950, abs=0.1)
    assert t["wall_s"] == pytest.approx(0.7 * (3250 + 4950) + 1000.0, abs=0.2)
    assert t["s_per_step"] == pytest.approx(0.7, abs=1e-4)  # the pause is one interval of 165
    assert t["estimate_s"] == pytest.approx(0.7 * 8000, abs=0.5)
    line = describe(t, 8000)
    assert line.startswith("93.3 min for 8,000 steps at the median 0.70 s/step") and "over 2 resumed segments" in line


def test_no_logs_or_one_point_gives_none(tmp_path: Path) -> None:
    assert fit_time(tmp_path) is None
    _segment(tmp_path, 0, range(49, 50, 50), t0=0.0, s_per_step=1.0)
    assert fit_time(tmp_path) is None
