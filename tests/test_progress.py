"""The plain progress line of `equiform fit` when its output is a log file."""

from __future__ import annotations

import time
from types import SimpleNamespace

import torch

from equiform.progress import LogProgress


def trainer(step: int, **kw) -> SimpleNamespace:
    base = dict(global_step=step, max_steps=4000, current_epoch=0, is_global_zero=True, sanity_checking=False,
                callback_metrics={"train/loss": torch.tensor(0.25)})
    return SimpleNamespace(**{**base, **kw})


def test_progress_line_has_step_rate_eta_and_loss(capsys, monkeypatch):
    clock = iter([100.0, 160.0])
    monkeypatch.setattr(time, "monotonic", lambda: next(clock))
    cb = LogProgress(every_s=30)
    cb.on_train_start(trainer(1000), None)
    cb.on_train_batch_end(trainer(1100), None, None, None, 0)  # 100 steps in 60 s
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["equiform fit: training from step 1000 to 4000",
                     "equiform fit: step 1100/4000 (28%), 0.60 s/step, ETA 29 min, train/loss 0.2500"]


def test_no_line_before_the_interval_and_validation_metrics_are_printed(capsys, monkeypatch):
    monkeypatch.setattr(time, "monotonic", lambda: 100.0)
    cb = LogProgress(every_s=60)
    cb.on_train_start(trainer(0), None)
    cb.on_train_batch_end(trainer(5), None, None, None, 0)
    cb.on_validation_end(trainer(5, callback_metrics={"val/loss": torch.tensor(0.0235), "train/loss": torch.tensor(1.0)}), None)
    cb.on_validation_end(trainer(5, sanity_checking=True, callback_metrics={"val/loss": torch.tensor(9.0)}), None)
    assert capsys.readouterr().out.splitlines()[1:] == ["equiform fit: validation at step 5: val/loss 0.0235"]


def test_plain_progress_prints_at_most_every_interval_and_at_the_end(capsys, monkeypatch):
    from equiform.progress import PlainProgress

    clock = iter([0.0, 1.0, 30.0, 61.0, 70.0, 80.0])
    monkeypatch.setattr(time, "monotonic", lambda: next(clock))
    bar = PlainProgress("eval lift", 4, every_s=60, enabled=True)  # created at t=0
    bar.update(1, "success 100%")   # t=1: too soon
    bar.update(2, "success 100%")   # t=30: too soon
    bar.update(3, "success 67%")    # t=61: 3 done in 61 s
    bar.update(4, "success 75%")    # t=70: the end is always printed
    assert capsys.readouterr().out.splitlines() == ["eval lift: 3/4 (75%), 20.3 s each, ETA 20 s, success 67%",
                                                   "eval lift: 4/4 (100%), 17.5 s each, success 75%"]
    assert PlainProgress("x", 1, enabled=False).update(1) is None and capsys.readouterr().out == ""
