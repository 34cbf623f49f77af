"""How a missing episode store gets created: the datamodule's ``recipe``.

:class:`~datamodules.EpisodeDataModule` knows how to read a store, not where one comes from. When
its ``path`` does not exist, ``prepare_data()`` asks the injected recipe to create it, e.g. the
scripted simulated demonstrations of :class:`equiform.sim.SimulatedDemos`::

    data:
      path: data/lift.zarr
      recipe:
        class_path: equiform.sim.SimulatedDemos
        init_args: {task: lift, episodes: 200, workers: 2}

A recipe for another source (a converter, a download) subclasses :class:`DatasetRecipe`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any


class DatasetRecipe(ABC):
    """Creates a complete episode store at a path that does not exist yet."""

    @abstractmethod
    def create(self, path: Path) -> None:
        """Write the store at ``path``. An interrupted call must not leave a store that looks
        complete under ``path`` (write elsewhere, then rename)."""

    def describe(self) -> dict[str, Any]:
        """What the recipe makes, for logs and model cards (e.g. ``{"task": ..., "episodes": ...}``)."""
        return {}
