"""Lightning callback: roll the policy out in simulation every K epochs and log the success rate."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
from lightning.pytorch.loggers import TensorBoardLogger

from equiform.evaluation.evaluate import (
    VIDEO_FPS,
    CheckpointPolicy,
    EvalConfig,
    evaluate,
    run_episode,
)
from equiform.render.video import add_gif_summary, downsample, write_video


class SimEvalCallback(L.Callback):
    """Evaluate the policy being trained on ``task`` every ``every_n_epochs`` training epochs.

    Runs in the training process on the live module (EMA weights, as ``predict_action`` uses
    them), on global rank 0 only, with the evaluation protocol of :mod:`equiform.evaluation.evaluate`
    (seeds 100000 + i). Logs ``sim/<task>/success_rate``.

    With ``video=True`` it also rolls out the first initial state once more, recording the task's
    video camera (agentview, 256 x 256, one frame per 20 Hz control step), and writes it:

    - as an H.264 mp4 (plays in a browser; :func:`equiform.render.video.write_video`)
      ``<log_dir>/videos/sim-<task>-step<global_step>.mp4``, ``log_dir`` being the trainer's (the
      TensorBoard logger's version folder, else ``default_root_dir``), with any logger or none;
    - with a TensorBoard logger, as the image summary ``sim/<task>/rollout``: an animated GIF of
      every :attr:`GIF_EVERY`-th frame at 1/:attr:`GIF_SHRINK` size (10 fps, real time), which
      TensorBoard's Images dashboard plays (:func:`equiform.render.video.add_gif_summary`). torch's
      ``SummaryWriter.add_video`` writes the same kind of summary but needs ``moviepy.editor``,
      which moviepy 2 removed; this needs only Pillow (a robosuite dependency).

    Args:
        task: registered task name.
        every_n_epochs: evaluation period.
        episodes: initial states per evaluation.
        max_steps: per-episode step limit (default: the task's).
        video: record the first episode as described above.
    """

    GIF_EVERY = 2  # frames kept in the TensorBoard GIF (every 2nd: 10 fps, real time)
    GIF_SHRINK = 2  # its size divisor (256 -> 128 px): ~8 kB per kept frame, ~1.6 MB for a 400-step rollout

    def __init__(self, task: str, every_n_epochs: int = 10, episodes: int = 10, max_steps: int | None = None,
                 video: bool = False) -> None:
        from equiform.sim.tasks import (
            get_task,  # deferred: imports robosuite / MuJoCo (the sim extra)
        )

        get_task(task)  # unknown task: fail when the config is parsed, not after an epoch
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be >= 1, got {every_n_epochs}")
        self.task, self.every_n_epochs, self.episodes = task, every_n_epochs, episodes
        self.max_steps, self.video = max_steps, video
        self.last_result: dict[str, Any] | None = None

    def run(self, pl_module: Any, seed: int = 0) -> dict[str, Any]:
        """One evaluation of ``pl_module`` (an EquiFormPolicy); returns the result dict."""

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
        if self.video:
            self.log_rollout(trainer, self.record_rollout(pl_module))

    def record_rollout(self, pl_module: Any) -> list[np.ndarray]:
        """Frames ``(256, 256, 3)`` uint8 of one rollout of ``pl_module`` from the first initial state."""
        from equiform.sim.env import (
            SimEnv,  # deferred: imports robosuite / MuJoCo (the sim extra)
        )

        was_training = pl_module.training
        env = SimEnv(self.task, point_cloud=True)
        frames: list[np.ndarray] = []
        try:
            cfg = EvalConfig(task=self.task, episodes=1, max_steps=self.max_steps)
            run_episode(env, CheckpointPolicy(pl_module, self.task), cfg, 0, frames)
        finally:
            env.close()
            pl_module.train(was_training)
        return frames

    def log_rollout(self, trainer: L.Trainer, frames: list[np.ndarray]) -> Path:
        """Write ``frames`` as the mp4 and, for each TensorBoard logger, the GIF summary (class
        docstring); returns the mp4's path."""


        folder = Path(trainer.log_dir or trainer.default_root_dir) / "videos"
        path = write_video(frames, folder / f"sim-{self.task}-step{trainer.global_step}.mp4", fps=VIDEO_FPS)
        small = downsample(np.stack(frames), every=self.GIF_EVERY, factor=self.GIF_SHRINK)
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                add_gif_summary(logger.experiment, f"sim/{self.task}/rollout", small, trainer.global_step,
                                fps=VIDEO_FPS / self.GIF_EVERY)
        return path
