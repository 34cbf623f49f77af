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
    cb.on_train_batch_end(trainer(1001), None, None, None, 0)  # the end of the run's first step: t = 100
    cb.on_train_batch_end(trainer(1101), None, None, None, 0)  # 100 steps in 60 s
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["equiform fit: training from step 1000 to 4000",
                     "equiform fit: step 1101/4000 (28%), 0.60 s/step, ETA 29 min, train/loss 0.2500"]


def feed(cb: LogProgress, times_steps: list[tuple[float, int]], monkeypatch, **kw) -> None:
    """Batch ends at the given (time, global step) pairs."""
    for now, step in times_steps:
        monkeypatch.setattr(time, "monotonic", lambda now=now: now)
        cb.on_train_batch_end(trainer(step, **kw), None, None, None, 0)


def test_eta_uses_the_recent_rate_not_the_start_up_or_the_early_steps(capsys, monkeypatch):
    cb = LogProgress(every_s=60, window_s=300)
    monkeypatch.setattr(time, "monotonic", lambda: 0.0)
    cb.on_train_start(trainer(0), None)
    # a 20-minute first step (cache fill, workers), 2.0 s/step up to step 601, then 0.5 s/step
    early = [(1200.0 + 2.0 * i, 1 + i) for i in range(0, 601, 50)]  # t = 1200 .. 2400, steps 1 .. 601
    late = [(2400.0 + 0.5 * i, 601 + i) for i in range(10, 1201, 10)]  # t = 2405 .. 3000, steps 611 .. 1801
    feed(cb, early + late, monkeypatch)
    lines = capsys.readouterr().out.splitlines()
    # the first line (t = 1300) measures from the end of the first step, not from the start-up
    assert lines[1] == "equiform fit: step 51/4000 (1%), 2.00 s/step, ETA 132 min, train/loss 0.2500"
    last = lines[-1]
    # the last line is at t = 3000 (step 1801); its window (the last 300 s) holds only 0.5 s/step
    assert last == "equiform fit: step 1801/4000 (45%), 0.50 s/step, ETA 18 min, train/loss 0.2500"  # 2199 steps left


def test_eta_counts_the_steps_left_of_a_resumed_run_and_max_epochs(capsys, monkeypatch):
    cb = LogProgress(every_s=60)
    monkeypatch.setattr(time, "monotonic", lambda: 0.0)
    # max_steps unset: max_epochs x steps per epoch (Lightning's estimated_stepping_batches) = 3000
    cb.on_train_start(trainer(2000, max_steps=-1, estimated_stepping_batches=3000), None)
    feed(cb, [(10.0, 2001), (110.0, 2101)], monkeypatch, max_steps=-1)  # 1 s/step, 899 steps left
    assert capsys.readouterr().out.splitlines() == ["equiform fit: training from step 2000 to 3000",
                                                    "equiform fit: step 2101/3000 (70%), 1.00 s/step, ETA 15 min, "
                                                    "train/loss 0.2500"]


def test_no_line_before_the_interval_and_validation_metrics_are_printed(capsys, monkeypatch):
    monkeypatch.setattr(time, "monotonic", lambda: 100.0)
    cb = LogProgress(every_s=60)
    cb.on_train_start(trainer(0), None)
    cb.on_train_batch_end(trainer(1), None, None, None, 0)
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


def estimate_lines(capsys, monkeypatch, seconds_per_step: float, **kw) -> list[str]:
    """FitEstimate over a fake run: 5 warm-up steps of 30 s each, then ``seconds_per_step``."""
    from equiform.progress import FitEstimate

    start = kw.pop("start", 0)
    cb = FitEstimate(warmup_steps=5, measure_steps=15, threshold_s=3600)
    monkeypatch.setattr(time, "monotonic", lambda: 0.0)
    cb.on_train_start(trainer(start, **kw), None)
    now = 0.0
    for step in range(start + 1, start + 60):
        now += 30.0 if step <= start + 5 else seconds_per_step
        monkeypatch.setattr(time, "monotonic", lambda now=now: now)
        cb.on_train_batch_end(trainer(step, **kw), None, None, None, 0)
    return capsys.readouterr().out.splitlines()


def test_fit_estimate_prints_one_line_beyond_an_hour(capsys, monkeypatch):
    from equiform.progress import machine_words

    lines = estimate_lines(capsys, monkeypatch, 0.72, max_steps=8000)
    assert lines == [f"equiform fit: 8000 steps at 0.72 s/step (measured over steps 6-20) = about 1.6 h on this "
                     f"machine ({machine_words(trainer(0))})"]
    assert machine_words(trainer(0)).endswith("CPU cores, no GPU")


def test_fit_estimate_is_silent_below_an_hour(capsys, monkeypatch):
    # 4000 x 0.72 s = 48 min; the slow warm-up steps are not measured
    assert estimate_lines(capsys, monkeypatch, 0.72, max_steps=4000) == []


def test_fit_estimate_uses_max_epochs_and_counts_from_a_resumed_step(capsys, monkeypatch):
    # max_steps unset: 250 epochs x 87 steps = 21750 (estimated_stepping_batches); resumed at 1750
    lines = estimate_lines(capsys, monkeypatch, 2.0, max_steps=-1, estimated_stepping_batches=21750, start=1750)
    assert len(lines) == 1
    assert lines[0].startswith("equiform fit: 20000 steps at 2.00 s/step (measured over steps 1756-1770) = about 11.1 h ")
    # unbounded (no max_steps, max_epochs -1): nothing to estimate
    assert estimate_lines(capsys, monkeypatch, 2.0, max_steps=-1, estimated_stepping_batches=float("inf")) == []


def test_every_fit_gets_the_estimate_and_a_log_file_also_the_progress_lines():
    from lightning.pytorch.callbacks import RichProgressBar

    from equiform.progress import FitEstimate
    from equiform.training.lightning_cli import default_callbacks

    def kinds(callbacks):
        return [type(c) for c in callbacks]

    assert kinds(default_callbacks(log_file=False)) == [RichProgressBar, FitEstimate]
    assert kinds(default_callbacks(log_file=True)) == [RichProgressBar, FitEstimate, LogProgress]
    # --trainer.enable_progress_bar=false: no bar, no progress lines, the estimate stays
    assert kinds(default_callbacks(progress_bar=False, log_file=True)) == [FitEstimate]
