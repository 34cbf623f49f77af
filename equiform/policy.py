"""``EquiFormPolicy``: the four stages in one LightningModule, with normalizer and EMA weights.

Data flow (DESIGN "pipeline"): world-frame observation → denoiser → encoder frame ``(R, c)`` →
everything expressed in that frame (metres) → normalized → encoder features → action head →
normalized canonical actions → unnormalized → mapped back to the world with ``(R, c)``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters
from torch import nn

from equiform.canonical import (
    join_action,
    points_from_frame,
    points_to_frame,
    rotations_to_frame,
    split_action,
    vectors_from_frame,
    vectors_to_frame,
)
from equiform.geometry.rotations import rot6d_from_matrix
from equiform.normalizer import Normalizer
from equiform.schema import Schema, get_schema
from equiform.stages.encoders import Frame, PointEncoder
from equiform.stages.heads.base import ActionHead

Observation = Mapping[str, torch.Tensor | np.ndarray]


class Stages(nn.Module):
    """The trainable stages; the policy keeps a second, EMA-averaged copy for inference."""

    def __init__(
        self, denoiser: nn.Module | None, encoder: PointEncoder, head: ActionHead, contrastive: nn.Module | None
    ) -> None:
        super().__init__()
        self.denoiser = denoiser
        self.encoder = encoder
        self.head = head
        self.contrastive = contrastive


class EquiFormPolicy(L.LightningModule):
    """Point-cloud diffusion policy with a canonical frame.

    Args:
        encoder: frame + features (``MLPPointEncoder`` for DP3, ``VNCanonicalEncoder`` for EquiForm).
        head: action head over a ``ConditionalUnet1D`` (DDIM, DDPM, flow matching).
        denoiser: point set → smaller point set (``FarthestPointSampler``, ``GeometricDenoiser``);
            ``None`` feeds the observed cloud as it is.
        contrastive: training-only auxiliary loss ``loss(encoder, centred_points, features) -> Tensor``
            on the reference step's centred cloud ``(B, M, 3)`` and its equivariant features, or ``None``.
        schema: dataset schema (preset name or ``Schema``); the CLI links it from ``data.schema``.
        horizon, n_obs_steps, n_action_steps: window sizes (linked from the datamodule by the CLI).
        reference_step: which observation step defines the canonical frame (``"oldest"`` is the
            authors' choice).
        lr, betas, weight_decay: AdamW.
        warmup_steps, lr_schedule: linear warm-up, then cosine decay to 0 over the run (or constant).
        ema, ema_power, ema_max_decay: EMA of the weights, decay ``1 - (1 + step) ** -power``
            capped at ``ema_max_decay``; the EMA weights are used for validation, prediction and
            inference from checkpoints.
        normalizer_point_frames: point-cloud frames sampled from the training split to fit the
            normalizer (low-dimensional keys use every training frame).
    """

    def __init__(
        self,
        encoder: PointEncoder,
        head: ActionHead,
        denoiser: nn.Module | None = None,
        contrastive: nn.Module | None = None,
        schema: str | Schema = "mimicgen",
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        reference_step: Literal["oldest", "newest"] = "oldest",
        lr: float = 8e-5,
        betas: tuple[float, float] = (0.95, 0.999),
        weight_decay: float = 1e-6,
        warmup_steps: int = 500,
        lr_schedule: Literal["cosine", "constant"] = "cosine",
        ema: bool = True,
        ema_power: float = 0.75,
        ema_max_decay: float = 0.9999,
        normalizer_point_frames: int = 512,
    ) -> None:
        super().__init__()
        if _given_hyperparameters.get() is not None:
            self.save_hyperparameters()  # the full class_path/init_args config (LightningCLI, build_policy)
        else:
            self.save_hyperparameters(ignore=["encoder", "head", "denoiser", "contrastive"])
            if isinstance(schema, Schema):
                self.hparams["schema"] = dataclasses.asdict(schema)
        self.schema = get_schema(schema)
        if not 1 <= n_obs_steps <= horizon:
            raise ValueError(f"n_obs_steps={n_obs_steps} must be in [1, horizon={horizon}]")
        if n_action_steps < 1 or n_obs_steps - 1 + n_action_steps > horizon:
            raise ValueError(
                f"n_action_steps={n_action_steps}: executed steps start at n_obs_steps-1={n_obs_steps - 1} and must "
                f"fit in horizon={horizon}"
            )
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        self.reference_index = 0 if reference_step == "oldest" else n_obs_steps - 1

        self.lr, self.betas, self.weight_decay = lr, tuple(betas), weight_decay
        self.warmup_steps, self.lr_schedule = warmup_steps, lr_schedule
        self.ema_power, self.ema_max_decay = ema_power, ema_max_decay
        self.normalizer_point_frames = normalizer_point_frames

        # the stage layers whose widths follow from the schema are built here
        arms, grip = self.schema.num_arms, self.schema.state_gripper_dim
        encoder.build(arms * (3 + 6 + grip))  # per arm: eef position, rot6d, gripper
        head.build(self.schema.action_dim, n_obs_steps * encoder.feature_dim, horizon)

        if contrastive is not None and not hasattr(encoder, "equivariant_features"):
            raise ValueError(
                f"contrastive stage {type(contrastive).__name__} needs an equivariant encoder "
                f"(VNCanonicalEncoder); got {type(encoder).__name__}"
            )
        self.stages = Stages(denoiser, encoder, head, contrastive)
        self.ema_stages: Stages | None = None
        if ema:
            self.ema_stages = copy.deepcopy(self.stages).requires_grad_(False)
            self.register_buffer("ema_step", torch.zeros((), dtype=torch.long))
        self.normalizer = Normalizer(arms, grip, self.schema.action_gripper_dim)

    # ------------------------------------------------------------------ inference modules
    @property
    def inference_stages(self) -> Stages:
        """EMA weights when enabled, else the trained weights."""
        return self.ema_stages if self.ema_stages is not None else self.stages

    # ------------------------------------------------------------------ core computation
    def _condition(self, stages: Stages, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, Frame, torch.Tensor]:
        """Role tensors ``(B, To, ...)`` → condition ``(B, C)``, canonical frame, denoised cloud ``(B, To, M, 3)``."""
        points = obs["point_cloud"]
        if stages.denoiser is not None:
            points = stages.denoiser(points)
        frame = stages.encoder.frame(points, self.reference_index)
        R, c = frame.rotation, frame.translation
        norm = self.normalizer
        canon_points = norm.normalize_position(points_to_frame(R, c, points))
        eef_pos = norm.normalize_position(points_to_frame(R, c, obs["eef_pos"]))
        eef_rot6d = rot6d_from_matrix(rotations_to_frame(R, obs["eef_rot"]))
        gripper = norm.normalize_state_gripper(obs["gripper"])
        state = torch.cat([eef_pos, eef_rot6d, gripper], dim=-1).flatten(-2)  # (B, To, A*(9+G))
        cond = stages.encoder.features(canon_points, state)
        return cond, frame, points

    def _action_to_model(self, R: torch.Tensor, c: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """World actions ``(B, H, D)`` → normalized canonical actions."""
        pos, cols, grip = split_action(action, self.schema.num_arms)
        pos = self.normalizer.normalize_position(points_to_frame(R, c, pos))
        cols = vectors_to_frame(R, cols)
        grip = self.normalizer.normalize_action_gripper(grip)
        return join_action(pos, cols, grip)

    def _action_to_world(self, R: torch.Tensor, c: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        pos, cols, grip = split_action(action, self.schema.num_arms)
        pos = points_from_frame(R, c, self.normalizer.unnormalize_position(pos))
        cols = vectors_from_frame(R, cols)
        grip = self.normalizer.unnormalize_action_gripper(grip)
        return join_action(pos, cols, grip)

    def _losses(
        self, stages: Stages, batch: Mapping[str, Any], conditioned: tuple[torch.Tensor, Frame, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """Training losses; ``conditioned`` reuses a ``_condition`` result computed by the caller."""
        cond, frame, points = conditioned if conditioned is not None else self._condition(stages, batch["obs"])
        target = self._action_to_model(frame.rotation, frame.translation, batch["action"])
        losses = {"action_loss": stages.head.loss(target, cond)}
        total = losses["action_loss"]
        if stages.contrastive is not None and self.training:
            centred = points[:, self.reference_index] - frame.translation.unsqueeze(1)
            losses["contrastive_loss"] = stages.contrastive.loss(stages.encoder, centred, frame.features)
            total = total + losses["contrastive_loss"]
        losses["loss"] = total
        return losses

    @torch.no_grad()
    def predict_chunk(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Role tensors ``(B, To, ...)`` → the full predicted world-frame chunk ``(B, H, D)``."""
        stages = self.inference_stages
        cond, frame, _ = self._condition(stages, obs)
        return self._action_to_world(frame.rotation, frame.translation, stages.head.sample(cond, generator))

    def executed(self, chunk: torch.Tensor) -> torch.Tensor:
        """The executed steps of a chunk: ``[n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)``."""
        start = self.n_obs_steps - 1
        return chunk[:, start : start + self.n_action_steps]

    @torch.no_grad()
    def predict_action(self, obs: Observation, generator: torch.Generator | None = None) -> torch.Tensor | np.ndarray:
        """World-frame observation history → world-frame absolute actions for the executed steps.

        Args:
            obs: raw arrays under the schema's keys, each ``(To, ...)`` (single) or ``(B, To, ...)``
                (batched), torch or numpy. A longer history is cut to the last ``n_obs_steps``.
            generator: source of the sampling noise (a fixed seed gives identical actions).

        Returns:
            ``(n_action_steps, D)`` or ``(B, n_action_steps, D)``, per arm ``[position, rot6d, gripper]``;
            numpy if the point cloud was numpy.
        """
        key = self.schema.point_cloud.key
        if key not in obs:
            raise KeyError(f"predict_action: observation is missing key {key!r} (has {sorted(obs)})")
        as_numpy = isinstance(obs[key], np.ndarray)
        rank = obs[key].ndim
        if rank not in (3, 4):
            raise ValueError(
                f"predict_action: {key!r} must be (To, N, C) or (B, To, N, C), got shape {tuple(obs[key].shape)}"
            )
        batched = rank == 4
        param = next(self.parameters())
        tensors: dict[str, torch.Tensor] = {}
        for k in dict.fromkeys([*self.schema.observation_keys()]):
            if k not in obs:
                raise KeyError(f"predict_action: observation is missing key {k!r} (has {sorted(obs)})")
            v = obs[k]
            v = torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
            v = v.to(device=param.device, dtype=param.dtype)
            if not batched:
                v = v.unsqueeze(0)
            if v.shape[1] < self.n_obs_steps:
                raise ValueError(
                    f"predict_action: {k!r} has {v.shape[1]} observation steps, the policy needs {self.n_obs_steps}"
                )
            v = v[:, v.shape[1] - self.n_obs_steps :]
            if not torch.isfinite(v).all():
                raise ValueError(f"predict_action: observation {k!r} contains NaN or inf")
            tensors[k] = v
        roles = self.schema.observation_roles(tensors)
        actions = self.executed(self.predict_chunk(roles, generator))
        if not torch.isfinite(actions).all():
            raise RuntimeError("predict_action: the policy produced non-finite actions (corrupted weights?)")
        if not batched:
            actions = actions[0]
        return actions.cpu().numpy() if as_numpy else actions

    # ------------------------------------------------------------------ Lightning hooks
    def setup(self, stage: str) -> None:
        if stage != "fit" or bool(self.normalizer.fitted):
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is None or not hasattr(datamodule, "normalizer_samples"):
            raise RuntimeError("EquiFormPolicy needs a datamodule with normalizer_samples() to fit its normalizer")
        self.fit_normalizer(datamodule.normalizer_samples(self.normalizer_point_frames))

    def fit_normalizer(self, samples: Mapping[str, torch.Tensor]) -> None:
        """Fit from training-split samples: ``point_cloud (F, N, 3)``, ``eef_pos (T, A, 3)``,
        ``gripper (T, A, G)``, ``action (T, D)`` (world frame)."""
        pos, _, grip = split_action(samples["action"], self.schema.num_arms)
        positions = torch.cat([samples["point_cloud"].reshape(-1, 3), samples["eef_pos"].reshape(-1, 3), pos.reshape(-1, 3)])
        self.normalizer.fit(positions, samples["gripper"], grip, self.stages.encoder.position_mode)

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        losses = self._losses(self.stages, batch)
        bs = batch["action"].shape[0]
        for name, value in losses.items():
            self.log(f"train/{name}", value, prog_bar=name == "loss", batch_size=bs)
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], batch_size=bs)
        return losses["loss"]

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self.ema_stages is None or int(self.ema_step) == self.global_step:
            return  # no optimizer step since the last update (gradient accumulation)
        self.ema_step.fill_(self.global_step)
        decay = self.ema_decay(self.global_step)
        with torch.no_grad():
            for e, p in zip(self.ema_stages.parameters(), self.stages.parameters()):
                e.lerp_(p.detach(), 1.0 - decay)
            for e, b in zip(self.ema_stages.buffers(), self.stages.buffers()):
                e.copy_(b)

    def ema_decay(self, step: int) -> float:
        """EMA decay after ``step`` optimizer steps (0 on the first, so EMA starts at the weights)."""
        k = max(0, step - 1)
        if k == 0:
            return 0.0
        return min(1.0 - (1.0 + k) ** -self.ema_power, self.ema_max_decay)

    def _eval_step(self, batch: Mapping[str, Any], batch_idx: int, prefix: str) -> None:
        stages = self.inference_stages
        bs = batch["action"].shape[0]
        conditioned = self._condition(stages, batch["obs"])  # denoiser + frame once for loss and sample
        losses = self._losses(stages, batch, conditioned)
        self.log(f"{prefix}/loss", losses["action_loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        gen = torch.Generator(device=self.device).manual_seed(batch_idx)
        cond, frame, _ = conditioned
        chunk = self._action_to_world(frame.rotation, frame.translation, stages.head.sample(cond, gen))
        pred = self.executed(chunk)
        true = self.executed(batch["action"])
        pos_err = (split_action(pred, self.schema.num_arms)[0] - split_action(true, self.schema.num_arms)[0]).norm(dim=-1)
        self.log(f"{prefix}/action_position_error_m", pos_err.mean(), batch_size=bs, sync_dist=True)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "val")

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "test")

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        gen = torch.Generator(device=self.device).manual_seed(batch_idx)
        return self.executed(self.predict_chunk(batch["obs"], gen))

    def configure_optimizers(self) -> dict[str, Any]:
        opt = torch.optim.AdamW(self.stages.parameters(), lr=self.lr, betas=self.betas, weight_decay=self.weight_decay)
        warmup = self.warmup_steps
        total = max(1, int(self.trainer.estimated_stepping_batches))
        cosine = self.lr_schedule == "cosine"

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / (warmup + 1)
            if not cosine:
                return 1.0
            progress = min(1.0, (step - warmup) / max(1, total - warmup))
            return 0.5 * (1.0 + math.cos(math.pi * progress))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
