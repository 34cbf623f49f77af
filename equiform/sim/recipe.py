"""The simulated-demonstration recipe of a datamodule (``data.recipe``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from datamodules.recipe import DatasetRecipe
from equiform.errors import UserInputError


class SimulatedDemos(DatasetRecipe):
    """Scripted expert demonstrations of a simulated task (``equiform data generate``).

    Args:
        task: the task name (``equiform data generate --help`` lists them), e.g. ``stack_d1``.
        episodes: successful demonstrations to record.
        workers: parallel simulator processes.
        seed: reset seed of the first attempt (attempt k uses ``seed + k``).
        cloud_backend: ``"raycast"`` or ``"render"`` (see :func:`equiform.sim.generate.generate`).
    """

    def __init__(self, task: str, episodes: int = 200, workers: int = 2, seed: int = 0,
                 cloud_backend: str = "raycast") -> None:
        if episodes < 1:
            raise UserInputError(f"data.recipe.episodes (--data.recipe.init_args.episodes) must be >= 1, got {episodes}")
        if workers < 1:
            raise UserInputError(f"data.recipe.workers (--data.recipe.init_args.workers) must be >= 1, got {workers}")
        self.task = task
        self.episodes = episodes
        self.workers = workers
        self.seed = seed
        self.cloud_backend = cloud_backend

    def create(self, path: Path) -> None:
        from equiform.sim.generate import (
            generate,  # deferred: LightningCLI imports this class for every config that names it; generation (and its imports) only when a store must be created
        )

        path = Path(path)
        # into a temporary name first: an interrupted generation must not look like a finished store
        partial = path.with_name(path.name + ".partial")
        path.parent.mkdir(parents=True, exist_ok=True)
        generate(self.task, self.episodes, partial, seed=self.seed, workers=self.workers, resume=partial.exists(),
                 cloud_backend=self.cloud_backend)
        partial.rename(path)

    def describe(self) -> dict[str, Any]:
        return {"task": self.task, "episodes": self.episodes, "generator_seed": self.seed}

    def __repr__(self) -> str:
        return f"SimulatedDemos(task={self.task!r}, episodes={self.episodes}, workers={self.workers}, seed={self.seed})"
