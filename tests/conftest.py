"""Fixtures shared by the test modules (helpers they import are in helpers.py / policy_helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import write_synthetic_store
from policy_helpers import SMALL_YAML


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A folder with a small synthetic store ``data.zarr`` (4 episodes of 30 steps, 128 points) and
    ``small.yaml`` (a small U-Net and batch for ``equiform fit`` runs in seconds)."""
    d = tmp_path_factory.mktemp("workdir")
    write_synthetic_store(d / "data.zarr", n_episodes=4, episode_length=30, n_points=128)
    (d / "small.yaml").write_text(SMALL_YAML)
    return d
