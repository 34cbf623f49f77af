"""Lightning callback: roll the policy out in simulation every K epochs and log the success rate."""

from __future__ import annotations

from typing import Any

import lightning as L
import numpy as np


class SimEvalCallback(L.Callback):
    """Evaluate the policy being trained on ``task`` every ``every_n_epochs`` training epochs.

    Runs in the training process on the live module (EMA weights, as ``predict_action`` uses
    them), on global rank 0 only, with the evaluation protocol of :mod:`equiform.sim.evaluate`
    (seeds 100000 + i). Logs ``sim/<task>/success_rate``; with a TensorBoard logger and
    ``video=True``, also the first episode as a video (``add_video``, needs ``moviepy``).

    Args:
        task: registered task name.
        every_n_epochs: evaluation period.
        episodes: initial states per evaluation.
        max_steps: per-episode step limit (default: the task's).
        video: log a video of the first episode.
    """

    def __init__(self, task: str, every_n_epochs: int = 10, episodes: int = 10, max_steps: int | None = None,
                 video: bool = False) -> None:
        from equiform.sim.tasks import get_task

        get_task(task)  # unknown task: fail when the config is parsed, not after an epoch
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be >= 1, got {every_n_epochs}")
        self.task, self.every_n_epochs, self.episodes = task, every_n_epochs, episodes
        self.max_steps, self.video = max_steps, video
        self.last_result: dict[str, Any] | None = None

    def run(self, pl_module: Any, seed: int = 0) -> dict[str, Any]:
        """One evaluation of ``pl_module`` (an EquiFormPolicy); returns the result dict."""
        from equiform.sim.evaluate import CheckpointPolicy, EvalConfig, evaluate

        was_training = pl_module.training
        try:
            policy = CheckpointPolicy(pl_module, self.task, seed)
            cfg = EvalConfig(task=self.task, checkpoint="<training module>", episodes=self.episodes,
                             max_steps=self.max_steps, seed=seed)
            return evaluate(cfg, policy=policy, progress=False)
        finally:
            pl_module.train(was_training)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        if (trainer.current_epoch + 1) % self.every_n_epochs != 0 or not trainer.is_global_zero:
            return
        result = self.run(pl_module, seed=trainer.current_epoch)
        self.last_result = result
        pl_module.log(f"sim/{self.task}/success_rate", result["success_rate"], rank_zero_only=True)
        if self.video and hasattr(getattr(trainer.logger, "experiment", None), "add_video"):
            self._log_video(trainer, pl_module)

    def _log_video(self, trainer: L.Trainer, pl_module: Any) -> None:
        import torch

        from equiform.sim.env import SimEnv
        from equiform.sim.evaluate import CheckpointPolicy, EvalConfig, run_episode

        env = SimEnv(self.task, point_cloud=True)
        frames: list[np.ndarray] = []
        try:
            cfg = EvalConfig(task=self.task, episodes=1, max_steps=self.max_steps)
            run_episode(env, CheckpointPolicy(pl_module, self.task), cfg, 0, frames)
        finally:
            env.close()
        video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None]  # (1, T, 3, H, W)
        trainer.logger.experiment.add_video(f"sim/{self.task}/rollout", video, trainer.global_step, fps=20)
