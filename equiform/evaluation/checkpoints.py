"""The checkpoints behind one ``--checkpoint`` flag (a run folder's EMA snapshots or kept
checkpoints), evaluated on the same initial states with their mean."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from equiform.errors import UserInputError
from equiform.evaluation.evaluate import EvalConfig, evaluate, summary_line
from equiform.io.weights import WEIGHTS_FILENAME
from equiform.stats import bootstrap_over_states, outcome_table, success_summary
from equiform.training.snapshots import snapshot_files


def expand_checkpoints(specs: Sequence[str]) -> list[str]:
    """``--checkpoint`` values → the checkpoints to evaluate, in order. A run folder (one that is not
    a zoo entry) stands for its EMA snapshots (:class:`equiform.training.snapshots.EMASnapshots`), else for
    its kept ``checkpoints/*.ckpt`` (``last*.ckpt`` excluded: it repeats the newest); anything else
    is itself.

    Raises:
        UserInputError: a run folder with neither snapshots nor kept checkpoints.
    """
    out: list[str] = []
    for spec in specs:
        path = Path(spec)
        if not path.is_dir() or (path / WEIGHTS_FILENAME).is_file():
            out.append(spec)
            continue
        found = snapshot_files(path)
        if not found:
            ckpts = path / "checkpoints" if (path / "checkpoints").is_dir() else path
            found = sorted((p for p in ckpts.glob("*.ckpt") if not p.name.startswith("last")), key=lambda p: (len(p.name), p.name))
        if not found:
            raise UserInputError(f"--checkpoint {spec!r}: a folder with no EMA snapshots (snapshots/*.safetensors) and no "
                                 f"kept checkpoints (checkpoints/*.ckpt); pass checkpoint files or a zoo entry")
        out.extend(str(p) for p in found)
    return out


def evaluate_many(cfg: EvalConfig, checkpoints: Sequence[str]) -> dict[str, Any]:
    """:func:`evaluate` on each checkpoint (same initial states and perturbations), and the mean:
    the paper's protocol (mean success over the last checkpoints of a run), with the spread across
    checkpoints and the Wilson interval of the pooled episodes."""
    runs = [evaluate(replace(cfg, checkpoint=c)) for c in checkpoints]
    rates = [r["success_rate"] for r in runs]
    table, _ = outcome_table(runs)
    lo, hi = bootstrap_over_states(table)
    return {
        "task": runs[0]["task"],
        "checkpoints": [r["checkpoint"] for r in runs],
        "config": runs[0]["config"],
        "mean_success_rate": float(np.mean(rates)),
        "std_success_rate": float(np.std(rates)),
        # the checkpoints share their initial states: the interval resamples states, not episodes
        "bootstrap95": [round(lo, 6), round(hi, 6)],
        "pooled": success_summary(sum(r["successes"] for r in runs), sum(r["episodes"] for r in runs)),
        "runs": runs,
    }


def summary_many(result: dict[str, Any]) -> str:
    lines = [summary_line(r) for r in result["runs"]]
    p = result["pooled"]
    lines.append(f"{result['task']}: mean success over {len(result['runs'])} checkpoints {result['mean_success_rate']:.1%} "
                 f"(std {result['std_success_rate']:.1%}; 95 % bootstrap over initial states "
                 f"[{result['bootstrap95'][0]:.1%}, {result['bootstrap95'][1]:.1%}]; pooled {p['successes']}/{p['episodes']})")
    return "\n".join(lines)
