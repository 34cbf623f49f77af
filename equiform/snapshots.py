"""Stored class path, kept: configs and checkpoints written before the layout of
``docs/architecture.md`` name ``equiform.snapshots.EMASnapshots``; the callback lives in
:mod:`equiform.training.snapshots`."""

from equiform.training.snapshots import EMASnapshots

__all__ = ["EMASnapshots"]
