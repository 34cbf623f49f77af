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
from equiform.errors import UserInputError
from equiform.geometry.rotations import rot6d_from_matrix
from equiform.normalizer import Normalizer
from equiform.schema import Schema, get_schema
from equiform.stages.encoders import Frame, PointEncoder
from equiform.stages.heads.base import ActionHead

Observation = Mapping[str, torch.Tensor | np.ndarray]
RNG_STATE_KEY = "equiform_rng_state"  # checkpoint entry written by EquiFormPolicy.on_save_checkpoint


class ObservationKeyError(UserInputError, KeyError):
    """``predict_action`` got an observation without a key the schema reads (also a ``KeyError``)."""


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

    def _check_observation(self, obs: Observation) -> bool:
        """Validate raw observation arrays against the schema before any computation.

        Every schema key must be a numeric numpy array or tensor of shape ``(To, *step)`` or, when
        the point cloud is batched, ``(B, To, *step)``, with the per-step shape the schema implies
        (cloud ``(N, C>=3)`` with ``N`` at least what the denoiser samples, eef position 3,
        orientation per its encoding, gripper ``G``), the same ``B`` and ``To`` for every key and
        ``To >= n_obs_steps``. Raises ``UserInputError`` (a ``ValueError``), or
        ``ObservationKeyError`` (also a ``KeyError``) for a missing key, naming key, expected and
        actual shape; returns whether the input is batched.
        """
        import inspect

        from equiform.geometry.rotations import rotation_dim

        if not isinstance(obs, Mapping):
            raise UserInputError(f"predict_action: obs must be a mapping of key -> array, got {type(obs).__name__}")
        given = self.hparams.get("schema", inspect.signature(EquiFormPolicy.__init__).parameters["schema"].default)
        schema_name = given if isinstance(given, str) else "custom"
        where = f"schema {schema_name!r}"
        for k in self.schema.observation_keys():
            if k not in obs:
                raise ObservationKeyError(f"predict_action: observation is missing key {k!r} ({where}; has {sorted(obs)})")
            v = obs[k]
            if not isinstance(v, (np.ndarray, torch.Tensor)):
                raise UserInputError(f"predict_action: {k!r} must be a numpy array or torch tensor, got {type(v).__name__}")
            numeric = (
                v.dtype.kind in "iuf"
                if isinstance(v, np.ndarray)
                else (v.dtype.is_floating_point or not (v.dtype.is_complex or v.dtype == torch.bool))
            )
            if not numeric:
                raise UserInputError(f"predict_action: {k!r} has dtype {v.dtype}; expected a real number type (float or int)")
        key = self.schema.point_cloud.key
        rank = obs[key].ndim
        if rank not in (3, 4):
            raise UserInputError(
                f"predict_action: {key!r} must be (To, N, C) or (B, To, N, C), got shape {tuple(obs[key].shape)}"
            )
        batched = rank == 4
        lead = "(B, To" if batched else "(To"
        # per-step requirements: key -> [(slice start, stop, width, role)]
        fields: dict[str, list[tuple[int | None, int | None, int, str]]] = {}
        for i, arm in enumerate(self.schema.arms):
            for f, want, role in (
                (arm.eef_pos, 3, f"arm {i} eef position"),
                (arm.eef_rot, rotation_dim(arm.eef_rot_encoding), f"arm {i} orientation ({arm.eef_rot_encoding})"),
                (arm.gripper, arm.gripper_dim, f"arm {i} gripper"),
            ):
                fields.setdefault(f.key, []).append((f.start, f.stop, want, role))
        needed = self.required_points() or 1
        steps: dict[str, int] = {}
        batches: dict[str, int] = {}
        for k in self.schema.observation_keys():
            shape = tuple(obs[k].shape)
            step = shape[2:] if batched else shape[1:]
            if k == key:
                if step[1] < 3 or step[0] < needed:
                    raise UserInputError(
                        f"predict_action: {k!r} has per-step shape {step}, expected (N, C) with C >= 3 (xyz first) "
                        f"and N >= {needed} (point cloud, {where}; the denoiser samples {needed})"
                    )
            else:
                for start, stop, want, role in fields[k]:
                    sliced = start is not None or stop is not None
                    expected = f"({want},)" if not sliced else f"a last axis whose [{start}:{stop}] has width {want}"
                    if len(shape) != rank - 1:
                        cloud = "batched (B, To, N, C)" if batched else "unbatched (To, N, C)"
                        raise UserInputError(
                            f"predict_action: {k!r} has shape {shape}, expected {lead}, {want if not sliced else 'D'}) "
                            f"since the point cloud {key!r} is {cloud} with shape {tuple(obs[key].shape)} "
                            f"({role}, {where})"
                        )
                    if len(range(step[0])[slice(start, stop)]) != want:
                        raise UserInputError(
                            f"predict_action: {k!r} has per-step shape {step}, expected {expected} ({role}, {where})"
                        )
            if batched:
                batches[k] = shape[0]
            steps[k] = shape[1] if batched else shape[0]
        if batched and (len(set(batches.values())) != 1 or min(batches.values()) < 1):
            raise UserInputError(
                f"predict_action: batch sizes differ or are empty across keys: {batches}; every key needs the same B >= 1"
            )
        if len(set(steps.values())) != 1:
            raise UserInputError(
                f"predict_action: the number of observation steps differs across keys: {steps}; every key needs the "
                f"same history length To >= {self.n_obs_steps}"
            )
        if steps[key] < self.n_obs_steps:
            raise UserInputError(
                f"predict_action: the keys have {steps[key]} observation steps, the policy needs {self.n_obs_steps}"
            )
        return batched

    @torch.no_grad()
    def predict_action(self, obs: Observation, generator: torch.Generator | None = None) -> torch.Tensor | np.ndarray:
        """World-frame observation history → world-frame absolute actions for the executed steps.

        Args:
            obs: raw arrays under the schema's keys, each ``(To, ...)`` (single) or ``(B, To, ...)``
                (batched), torch or numpy, all with the same ``B`` and ``To``; a longer history is
                cut to the last ``n_obs_steps``. Shapes are checked by :meth:`_check_observation`.
            generator: source of the sampling noise (a fixed seed gives identical actions).

        Returns:
            ``(n_action_steps, D)`` or ``(B, n_action_steps, D)``, per arm ``[position, rot6d, gripper]``;
            numpy if the point cloud was numpy.
        """
        batched = self._check_observation(obs)
        as_numpy = isinstance(obs[self.schema.point_cloud.key], np.ndarray)
        param = next(self.parameters())
        tensors: dict[str, torch.Tensor] = {}
        for k in self.schema.observation_keys():
            v = obs[k]
            v = torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
            v = v.to(device=param.device, dtype=param.dtype)
            if not batched:
                v = v.unsqueeze(0)
            v = v[:, v.shape[1] - self.n_obs_steps :]
            if not torch.isfinite(v).all():
                raise UserInputError(f"predict_action: observation {k!r} contains NaN or inf")
            tensors[k] = v
        try:
            roles = self.schema.observation_roles(tensors)
        except ValueError as err:  # e.g. a zero (padding) quaternion
            raise UserInputError(f"predict_action: {err}") from err
        actions = self.executed(self.predict_chunk(roles, generator))
        if not torch.isfinite(actions).all():
            raise RuntimeError("predict_action: the policy produced non-finite actions (corrupted weights?)")
        if not batched:
            actions = actions[0]
        return actions.cpu().numpy() if as_numpy else actions

    @classmethod
    def load_checkpoint_safely(
        cls, path: str, map_location: str | torch.device = "cpu", allowed_modules: list[str] | None = None
    ) -> EquiFormPolicy:
        """``load_from_checkpoint`` after the checks of :func:`equiform.weights.read_checkpoint`:
        a torch file loadable weights-only, a Lightning checkpoint of an equiform config, only
        allow-listed modules imported, finite tensors; else a ``CheckpointError`` naming the file."""
        from equiform.weights import load_checkpoint

        return load_checkpoint(path, map_location=map_location, allowed_modules=allowed_modules)

    # ------------------------------------------------------------------ Lightning hooks
    def setup(self, stage: str) -> None:
        if stage != "fit":
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        # Before fitting anything (also when the normalizer came from a checkpoint): a cloud too
        # small for the denoiser would otherwise fail only at the first training step.
        self.check_cloud_size(datamodule)
        if bool(self.normalizer.fitted):
            return
        if datamodule is None or not hasattr(datamodule, "normalizer_samples"):
            raise RuntimeError("EquiFormPolicy needs a datamodule with normalizer_samples() to fit its normalizer")
        self.fit_normalizer(datamodule.normalizer_samples(self.normalizer_point_frames))

    def required_points(self) -> int | None:
        """Points per observed cloud the stages need: the denoiser's declared ``num_points``
        (``FarthestPointSampler`` and ``GeometricDenoiser`` sample that many and refuse smaller
        clouds); ``None`` without a denoiser or for one that declares none. Every stage clamps its
        neighbourhood size ``k`` to the cloud, so ``k > N`` is not an error."""
        needed = getattr(self.stages.denoiser, "num_points", None)
        return None if needed is None else int(needed)

    def check_cloud_size(self, datamodule: Any) -> None:
        """Raise UserInputError when the datamodule's store has fewer points per cloud than
        :meth:`required_points`. Skipped for a datamodule without an episode ``store``."""
        needed = self.required_points()
        try:
            store = datamodule.store
        except (AttributeError, RuntimeError):  # not an EpisodeDataModule, or not set up
            return
        key = self.schema.point_cloud.key
        per_step = tuple(store.shape(key)[1:])
        if needed is None or per_step[0] >= needed:
            return
        name = type(self.stages.denoiser).__name__
        raise UserInputError(
            f"the point clouds of {str(store.path)!r} ('data/{key}', per-step shape {per_step}) have "
            f"{per_step[0]} points, but the denoiser {name} samples {needed} "
            f"(--model.denoiser.init_args.num_points={needed}): set --model.denoiser.init_args.num_points "
            f"to at most {per_step[0]}, or train on a store with at least {needed} points per cloud"
        )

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

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Store the global RNG states (torch/CUDA, numpy, python) for exact resume.

        Tensors and plain numbers only, so the checkpoint stays ``torch.load(weights_only=True)``-loadable.
        """
        from equiform.checkpointing import capture_rng_state

        checkpoint[RNG_STATE_KEY] = capture_rng_state()
        # A step checkpoint is written by a callback's on_train_batch_end, which Lightning calls
        # before this module's: apply this step's EMA update now (the hook runs once per step), or
        # the resumed run would skip it. The state_dict was taken already: refresh its EMA entries.
        trainer = self._trainer
        if self.ema_stages is not None and trainer is not None and trainer.training and int(self.ema_step) != self.global_step:
            self.on_train_batch_end(None, None, 0)
            saved = checkpoint.get("state_dict", {})
            for name, value in self.state_dict().items():
                if name in saved and (name == "ema_step" or name.startswith("ema_stages.")):
                    saved[name] = value

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Restore the RNG states when a ``Trainer`` resumes a fit from this checkpoint.

        Done here (before the first resumed step): after it, creating the train/val iterators draws
        nothing from the global RNGs (their loaders own generators), so the first resumed step draws
        the same diffusion noise and augmentations as the uninterrupted run. ``load_from_checkpoint``
        (inference) leaves the caller's RNGs alone.
        """
        trainer = self._trainer
        state = checkpoint.get(RNG_STATE_KEY)
        if state is None or trainer is None or trainer.state.fn != "fit":
            return
        from equiform.checkpointing import restore_rng_state

        restore_rng_state(state)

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
