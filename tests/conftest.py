"""Fixtures shared by the test modules (helpers they import are in helpers.py / policy_helpers.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from helpers import write_synthetic_store
from policy_helpers import SMALL_YAML


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (the README's test command runs ``-n auto``), each worker gets an equal
    share of the cores for torch, numba and the subprocesses it starts: workers that each ran on
    every core would wait on one another's OpenMP threads (a 2-core run slowed ~20x that way)."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if not workers:
        return
    threads = str(max(1, (os.cpu_count() or 1) // int(workers)))
    for name in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = threads
    import torch

    torch.set_num_threads(int(threads))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A folder with a small synthetic store ``data.zarr`` (4 episodes of 30 steps, 128 points) and
    ``small.yaml`` (a small U-Net and batch for ``equiform fit`` runs in seconds)."""
    d = tmp_path_factory.mktemp("workdir")
    write_synthetic_store(d / "data.zarr", n_episodes=4, episode_length=30, n_points=128)
    (d / "small.yaml").write_text(SMALL_YAML)
    return d
