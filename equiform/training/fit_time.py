"""How long a training run took, from its TensorBoard logs, also when it was resumed.

A long CPU fit is stopped and resumed (``equiform fit --ckpt_path auto``): each process writes its
own ``lightning_logs/version_<n>/`` event file, and a process that is killed never reports its own
time. The logged ``train/loss`` scalars carry the wall-clock time at which each was written, so
the logs hold every segment's timing:

- ``wall_s``: the sum over segments of the time between their first and last logged step. It
  counts the time a segment was paused (``kill -STOP``) or sharing its cores, as wall time does.
- ``s_per_step``: the median, over consecutive logged points, of seconds per step: a pause is
  one outlier among a run's hundreds of intervals, so this is the rate at which the run trained.
- ``estimate_s``: ``s_per_step`` x the run's steps: what the fit costs on that machine, unpaused.

Steps redone after a resume (from the last checkpoint to where the killed process had got) count
in ``wall_s`` and are in the median like any other. A segment that a later one started over
(that later one begins at or before the earlier one's first step: a fresh start, not a resume)
is abandoned work and is left out.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

#: the scalar whose points time the run (``EquiFormPolicy`` logs it every ``log_every_n_steps``)
TIMED_TAG = "train/loss"


def _points(version_dir: Path) -> list[tuple[int, float]]:
    """``(step, wall time)`` of the timed scalar in one ``version_<n>`` folder, in step order."""
    from tensorboard.backend.event_processing.event_accumulator import (
        SCALARS,
        EventAccumulator,
    )  # deferred: tensorboard's import is slow; only log readers and writers need it

    acc = EventAccumulator(str(version_dir), size_guidance={SCALARS: 0})  # 0: keep every point
    acc.Reload()
    if TIMED_TAG not in acc.Tags().get("scalars", []):
        return []
    return sorted((int(e.step), float(e.wall_time)) for e in acc.Scalars(TIMED_TAG))


def fit_time(run_dir: str | Path, steps: int | None = None) -> dict[str, Any] | None:
    """The timing of the fit in ``run_dir`` (see the module docstring), or ``None`` when its logs
    hold no two timed points. ``steps`` (the run's optimizer steps) gives ``estimate_s``."""
    logs = Path(run_dir) / "lightning_logs"
    versions = sorted((p for p in logs.glob("version_*") if p.name.removeprefix("version_").isdigit()),
                      key=lambda p: int(p.name.removeprefix("version_")))
    logged = [(version.name, pts) for version in versions if len(pts := _points(version)) >= 2]
    chain, start = [], None  # the segments that led to the last one, newest first
    for name, pts in reversed(logged):
        if start is None or pts[0][0] < start:  # a segment that starts later was restarted over: abandoned
            chain.append((name, pts))
            start = pts[0][0]
    if not chain:
        return None
    segments, rates = [], []
    for name, pts in reversed(chain):
        segments.append({"version": name, "first_step": pts[0][0], "last_step": pts[-1][0],
                         "wall_s": round(pts[-1][1] - pts[0][1], 1)})
        rates += [(t1 - t0) / (s1 - s0) for (s0, t0), (s1, t1) in zip(pts, pts[1:]) if s1 > s0]
    rate = statistics.median(rates)
    out: dict[str, Any] = {"source": f"{TIMED_TAG} points of {logs.name}/version_*", "segments": segments,
                           "wall_s": round(sum(s["wall_s"] for s in segments), 1), "s_per_step": round(rate, 4)}
    if steps:
        out["estimate_s"] = round(rate * steps, 1)
    return out


def describe(timing: dict[str, Any], steps: int | None) -> str:
    """One line for a model card, e.g. ``"92.4 min for 8,000 steps at the median 0.69 s/step (wall 212.8 min
    over 2 resumed segments, pauses included)"``."""
    n = len(timing.get("segments", []))
    wall = f"wall {timing['wall_s'] / 60:.1f} min" + (f" over {n} resumed segments, pauses included" if n > 1 else "")
    if timing.get("estimate_s") is not None and steps:
        return f"{timing['estimate_s'] / 60:.1f} min for {steps:,} steps at the median {timing['s_per_step']:.2f} s/step ({wall})"
    return f"{wall}; median {timing['s_per_step']:.2f} s/step"
