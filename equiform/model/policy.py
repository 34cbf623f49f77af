"""``EquiFormPolicy``: the four stages in one LightningModule, with normalizer and EMA weights.

Data flow: world-frame observation → denoiser → encoder frame ``(R, c)`` →
everything expressed in that frame (metres) → normalized → encoder features → action head →
normalized canonical actions → unnormalized → mapped back to the world with ``(R, c)``.
Over 600 lines as one class on purpose: the Lightning hooks, ``predict_action`` and the safe
checkpoint loading all work on the same stages, normalizer and EMA copy.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

import lightning as L
import numpy as np
import torch
from jsonargparse import ArgumentParser
from torch import nn

from equiform.errors import CheckpointError, UserInputError
from equiform.io.entries import resolve
from equiform.io.weights import inference_shapes, load_inference_tensors, read_checkpoint, read_weights, tensor_mismatch
from equiform.model.lr_schedule import lr_factor
from equiform.model.normalizer import Normalizer
from equiform.model.processor import (
    AUGMENTED_KEY,
    DENOISED_KEY,
    ObservationKeyError,  # noqa: F401  (re-exported: predict_action's missing-key error)
    Processor,
    Window,
    action_from_raw,
    action_to_raw,
    actions_to_poses,
    raw_to_roles,
    split_action,
    validate_observation,
)
from equiform.model.schema import Schema, get_schema
from equiform.rng import capture_rng_state, restore_rng_state
from equiform.stages.augmentation import pick_variants
from equiform.stages.encoders import EquivariantEncoder, Frame, PointEncoder
from equiform.stages.heads.base import ActionHead

Observation = Mapping[str, torch.Tensor | np.ndarray]
RNG_STATE_KEY = "equiform_rng_state"  # checkpoint entry written by EquiFormPolicy.on_save_checkpoint
STAGE_ROLES = ("encoder", "head", "denoiser", "contrastive", "augmentation")  # the init args that are stage modules


def _full_precision(obs: Mapping[str, torch.Tensor]) -> Any:
    """Autocast off for the device of ``obs``'s tensors (inference runs in the weights' dtype)."""
    device = next((v.device.type for v in obs.values() if isinstance(v, torch.Tensor)), "cpu")
    return torch.autocast(device_type=device, enabled=False)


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
        augmentation: training-only corruption of the raw observed clouds before the denoiser
            (:class:`~equiform.stages.augmentation.CloudAugmentation`: crop, dropout, outliers,
            jitter), or ``None``. With a denoiser cache the datamodule serves cached augmented
            variants and each step picks one per sample; without, it is drawn afresh every step.
            Never applied in validation or at inference.
        schema: dataset schema (preset name or ``Schema``); the CLI links it from ``data.schema``.
        window: the sequence window (:class:`~equiform.model.processor.Window`); the CLI links it from the
            datamodule, so the dataset decides it.
        reference_step: which observation step defines the canonical frame (``"oldest"`` is the
            authors' choice).
        lr, betas, weight_decay: AdamW.
        warmup_steps, lr_schedule: linear warm-up, then cosine decay to 0 over the run (or constant).
        lr_schedule_steps: the step at which the cosine reaches 0; ``None`` (default): the run's
            ``trainer.max_steps``. A larger value trains the first part of a longer schedule, as a
            recipe study compares early checkpoints of long runs (``equiform experiment recipe``).
        ema, ema_power, ema_max_decay: EMA of the weights, decay ``1 - (1 + step) ** -power``
            capped at ``ema_max_decay``; the EMA weights are used for validation, prediction and
            inference from checkpoints.
        normalizer_windows: training windows sampled (evenly) to fit the per-role position scales
            (gripper ranges use every training frame).
        init_from: fine-tune from a zoo entry or exported folder (``zoo:stack_d1/full``, a path): at
            ``setup("fit")`` its (EMA) weights go into the trained and EMA stages and its normalizer
            replaces fitting one; ignored when resuming a checkpoint and at inference.
        observed_cloud: the raw cloud the policy was trained on, recorded from the training store at
            ``setup("fit")`` (the datamodule's ``observed_cloud()``; not set by hand):
            ``{"num_points": N, "crop": {"low": [x, y, z], "high": [x, y, z]} or None}``. A
            checkpoint carries it, so a robot program builds its camera clouds the same way
            (:meth:`equiform.serve.camera.CloudSpec.of_policy`).
    """

    #: ``__init__`` arguments the policy records from the training data at ``setup("fit")``: the run's
    #: ``config.yaml`` holds ``null`` for them and the exported weights' config the recorded value.
    RECORDED_AT_FIT: ClassVar[tuple[str, ...]] = ("observed_cloud",)

    def __init__(
        self,
        encoder: PointEncoder,
        head: ActionHead,
        denoiser: nn.Module | None = None,
        contrastive: nn.Module | None = None,
        augmentation: nn.Module | None = None,
        schema: str | Schema = "mimicgen",
        window: Window | Mapping[str, int] | None = None,
        reference_step: Literal["oldest", "newest"] = "oldest",
        lr: float = 8e-5,
        betas: tuple[float, float] = (0.95, 0.999),
        weight_decay: float = 1e-6,
        warmup_steps: int = 500,
        lr_schedule: Literal["cosine", "constant"] = "cosine",
        lr_schedule_steps: int | None = None,
        ema: bool = True,
        ema_power: float = 0.75,
        ema_max_decay: float = 0.9999,
        normalizer_windows: int = 512,
        init_from: str | None = None,
        observed_cloud: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        # the stages are recorded as their class_path config (record_config: from_config and the
        # CLI do it), never as module objects: a checkpoint stays torch.load(weights_only=True)-loadable
        self.save_hyperparameters(ignore=list(STAGE_ROLES))
        self.schema = get_schema(schema)
        self.window = window if isinstance(window, Window) else Window(**(window or {}))
        # plain data in the hparams, so a checkpoint loads with weights_only=True
        self.hparams["schema"] = dataclasses.asdict(self.schema) if isinstance(schema, Schema) else schema
        self.hparams["window"] = dataclasses.asdict(self.window)
        self.observed_cloud = dict(observed_cloud) if observed_cloud is not None else None
        self.reference_index = 0 if reference_step == "oldest" else self.window.n_obs_steps - 1

        self.lr, self.betas, self.weight_decay = lr, tuple(betas), weight_decay
        self.warmup_steps, self.lr_schedule = warmup_steps, lr_schedule
        if lr_schedule_steps is not None and lr_schedule_steps < 1:
            raise UserInputError(f"--model.lr_schedule_steps must be a positive step count or null, got {lr_schedule_steps}")
        self.lr_schedule_steps = lr_schedule_steps
        self.ema_power, self.ema_max_decay = ema_power, ema_max_decay
        self.normalizer_windows = normalizer_windows
        self.processor = Processor(self.schema, self.window, encoder.position_mode)

        # the stage layers whose widths follow from the schema are built here
        encoder.build(self.processor.state_dim)
        head.build(self.schema.action_dim, self.window.n_obs_steps * encoder.feature_dim, self.window.horizon)

        if self.schema.planar and isinstance(encoder, EquivariantEncoder) and encoder.group != "SO2":
            raise UserInputError(
                f"a planar schema (positions on z = 0, e.g. pusht) needs frames that keep the plane: set "
                f"--model.encoder.init_args.group=SO2 (got {type(encoder).__name__} with group={encoder.group!r})"
            )
        if contrastive is not None and not isinstance(encoder, EquivariantEncoder):
            raise ValueError(
                f"contrastive stage {type(contrastive).__name__} needs an equivariant encoder "
                f"(VNCanonicalEncoder); got {type(encoder).__name__}"
            )
        self.stages = Stages(denoiser, encoder, head, contrastive)
        self.augmentation = augmentation  # no weights; identity outside training (CloudAugmentation.forward)
        self.ema_stages: Stages | None = None
        if ema:
            self.ema_stages = copy.deepcopy(self.stages).requires_grad_(False)
            self.register_buffer("ema_step", torch.zeros((), dtype=torch.long))
        self.init_from = init_from

    @property
    def normalizer(self) -> Normalizer:
        return self.processor.normalizer

    @property
    def n_obs_steps(self) -> int:
        return self.window.n_obs_steps

    @property
    def n_action_steps(self) -> int:
        return self.window.n_action_steps

    @property
    def horizon(self) -> int:
        return self.window.horizon

    # ------------------------------------------------------------------ inference modules
    @property
    def inference_stages(self) -> Stages:
        """EMA weights when enabled, else the trained weights."""
        return self.ema_stages if self.ema_stages is not None else self.stages

    # ------------------------------------------------------------------ core computation
    def _condition(self, stages: Stages, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, Frame, torch.Tensor]:
        """Role tensors ``(B, To, ...)`` → condition ``(B, C)``, canonical frame, denoised cloud ``(B, To, M, 3)``."""
        points = self.denoised_points(stages, obs)
        frame = stages.encoder.frame(points, self.reference_index)
        canon_points, state = self.processor.model_inputs(frame.rotation, frame.translation, points, obs)
        return stages.encoder.features(canon_points, state), frame, points

    @staticmethod
    def denoised_points(stages: Stages, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The stage-1 cloud ``(B, To, M, 3)``: ``obs[DENOISED_KEY]`` when the datamodule serves it
        from its denoiser cache (computed by this policy's denoiser settings, see :meth:`setup`),
        else the denoiser on ``obs["point_cloud"]`` (or the cloud as it is without a denoiser)."""
        cached = obs.get(DENOISED_KEY)
        if cached is not None:
            return cached
        points = obs["point_cloud"]
        return stages.denoiser(points) if stages.denoiser is not None else points

    def _losses(
        self, stages: Stages, batch: Mapping[str, Any], conditioned: tuple[torch.Tensor, Frame, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """Training losses; ``conditioned`` reuses a ``_condition`` result computed by the caller."""
        cond, frame, points = conditioned if conditioned is not None else self._condition(stages, batch["obs"])
        target = self.processor.action_to_model(frame.rotation, frame.translation, batch["action"])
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
        """Role tensors ``(B, To, ...)`` → the full predicted world-frame chunk ``(B, H, D)``.

        Always in the parameters' precision, outside any autocast (Lightning's ``bf16-mixed``
        included): ten bf16 sampling steps turn bf16 rounding of the invariant features into
        centimetres of equivariance error, and bf16 is no faster at batch 1 on CPU."""
        stages = self.inference_stages
        with _full_precision(obs):
            cond, frame, _ = self._condition(stages, obs)
            sample = stages.head.sample(cond, generator)
            return self.processor.action_to_world(frame.rotation, frame.translation, sample)

    def executed(self, chunk: torch.Tensor) -> torch.Tensor:
        """The executed steps of a chunk ``(B, H, D)``: ``[n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)``."""
        return self.window.executed(chunk)

    def _check_observation(self, obs: Observation) -> bool:
        """:func:`equiform.model.processor.validate_observation` for this policy; returns whether ``obs`` is batched."""
        given = self.hparams.get("schema", "mimicgen")
        return validate_observation(self.schema, obs, self.n_obs_steps, self.required_points() or 1,
                                    schema_name=given if isinstance(given, str) else "custom")

    def observation_roles(self, obs: Observation) -> tuple[dict[str, torch.Tensor], bool]:
        """Raw observation (``(To, ...)`` or ``(B, To, ...)`` per key, numpy or torch) → validated role
        tensors ``(B, n_obs_steps, ...)`` in the parameters' dtype and device, and whether it was batched.

        Shapes are checked by :meth:`_check_observation`; the conversion is
        :func:`equiform.model.processor.raw_to_roles`, the one the training data goes through (orientations
        in float64), so the same raw arrays give bit-identical roles here and in training.
        """
        batched = self._check_observation(obs)
        param = next(self.parameters())
        tensors: dict[str, torch.Tensor] = {}
        for k in self.schema.observation_keys():
            v = obs[k]
            v = torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
            if not batched:
                v = v.unsqueeze(0)
            v = v[:, v.shape[1] - self.n_obs_steps :]
            if not torch.isfinite(v).all():
                raise UserInputError(f"predict_action: observation {k!r} contains NaN or inf")
            tensors[k] = v
        roles = raw_to_roles(self.schema, tensors, dtype=param.dtype, source="predict_action")
        return {k: v.to(param.device) for k, v in roles.items()}, batched

    @torch.no_grad()
    def predict_action(self, obs: Observation, generator: torch.Generator | None = None) -> torch.Tensor | np.ndarray:
        """World-frame observation history → world-frame absolute actions for the executed steps.

        Args:
            obs: raw arrays under the schema's keys, each ``(To, ...)`` (single) or ``(B, To, ...)``
                (batched), torch or numpy, all with the same ``B`` and ``To``; a longer history is
                cut to the last ``n_obs_steps``. Shapes are checked by :meth:`_check_observation`.
            generator: source of the sampling noise (a fixed seed gives identical actions).

        Returns:
            ``(n_action_steps, D)`` or ``(B, n_action_steps, D)`` in the layout and rotation convention
            of the store the policy was trained on (``schema.action_rot_encoding``; per arm
            ``[position, rotation, gripper]``); numpy if the point cloud was numpy.
            :meth:`actions_to_poses` turns them into positions and rotation matrices.
        """
        roles, batched = self.observation_roles(obs)
        as_numpy = isinstance(obs[self.schema.point_cloud.key], np.ndarray)
        actions = action_to_raw(self.schema, self.executed(self.predict_chunk(roles, generator)))
        if not torch.isfinite(actions).all():
            raise RuntimeError("predict_action: the policy produced non-finite actions (corrupted weights?)")
        if not batched:
            actions = actions[0]
        return actions.cpu().numpy() if as_numpy else actions

    @classmethod
    def load_checkpoint_safely(
        cls, path: str, map_location: str | torch.device = "cpu", allowed_modules: list[str] | None = None
    ) -> EquiFormPolicy:
        """``load_from_checkpoint`` after the checks of :func:`equiform.io.weights.read_checkpoint`:
        a torch file loadable weights-only, a Lightning checkpoint of an equiform config, only
        allow-listed modules imported, finite tensors; else a ``CheckpointError`` naming the file.
        The policy is rebuilt from the checked dict (:meth:`from_checkpoint`; the file is read once)."""
        ckpt = read_checkpoint(path, allowed_modules)
        source = f"checkpoint {str(path)!r}"
        try:
            policy = cls.from_checkpoint(ckpt).to(map_location)
        except CheckpointError:  # raised by the policy's own checkpoint hooks: already names the problem
            raise
        except Exception as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            if isinstance(err, RuntimeError) and "state_dict" in first:
                raise CheckpointError(f"{source}: its weights do not fit the policy its hyper_parameters describe ({first} ...)") from err
            # jsonargparse / constructor / hook errors: a config this version cannot build or restore
            raise CheckpointError(f"{source}: its hyper_parameters do not build an EquiFormPolicy, or Lightning could "
                                  f"not restore it ({type(err).__name__}: {first})") from err
        return policy.eval()  # from_config recorded the stage config: it can be exported (save_weights)

    def load_entry_weights(self, spec: str | Path) -> None:
        """``--model.init_from``: the weights of an entry (``zoo:<task>/<variant>``, a folder, a
        ``*.safetensors`` file; hash verified) into the trained and the EMA stages and the
        normalizer. Refuses (``CheckpointError``) weights that do not fit this policy's config."""
        path = resolve(spec)
        tensors, _ = read_weights(path)
        detail = tensor_mismatch(inference_shapes(self), {k: tuple(v.shape) for k, v in tensors.items()})
        if detail:
            raise CheckpointError(f"--model.init_from {str(spec)!r} ({str(path)!r}): its weights do not fit this policy's "
                                  f"config: {detail}; fine-tune with the entry's own stage config (its config.yaml)")
        load_inference_tensors(self, tensors, f"--model.init_from {str(spec)!r}")

    # ------------------------------------------------------------------ Lightning hooks
    def setup(self, stage: str) -> None:
        if stage != "fit":
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        # Before fitting anything (also when the normalizer came from a checkpoint): a cloud too
        # small for the denoiser would otherwise fail only at the first training step.
        self.check_cloud_size(datamodule)
        if datamodule is None or not hasattr(datamodule, "normalizer_samples"):
            raise RuntimeError("EquiFormPolicy needs a datamodule with normalizer_samples() to fit its normalizer")
        resolved = getattr(datamodule, "schema", None)
        if isinstance(resolved, Schema) and resolved != self.schema:
            self._adopt_schema(resolved)
        if callable(getattr(datamodule, "observed_cloud", None)):
            self.observed_cloud = dict(datamodule.observed_cloud())
            self.hparams["observed_cloud"] = self.observed_cloud  # saved with the checkpoint and exported weights
        if self.stages.denoiser is not None and hasattr(datamodule, "attach_denoiser"):
            # the denoiser has no weights: the datamodule computes it once per stored frame
            # (a cache keyed by its settings) and serves obs[DENOISED_KEY] instead of paying it per step
            if self.augmentation is not None:
                datamodule.attach_denoiser(self.stages.denoiser, augmentation=self.augmentation)
            else:
                datamodule.attach_denoiser(self.stages.denoiser)
        if self.init_from and getattr(self.trainer, "ckpt_path", None) is None:  # a resumed run restores its own
            self.load_entry_weights(self.init_from)
        if not bool(self.normalizer.fitted):
            self.fit_normalizer(datamodule.normalizer_samples(self.normalizer_windows))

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

    def _adopt_schema(self, schema: Schema) -> None:
        """Take the datamodule's resolved schema (rotation encodings recorded in the store's
        attributes win over the declared ones); it is saved in the checkpoint's hparams, so
        ``predict_action`` answers in the convention the policy was trained on."""
        if (schema.action_layout, schema.state_layout, schema.observation_keys()) != (
            self.schema.action_layout, self.schema.state_layout, self.schema.observation_keys()
        ):
            raise ValueError("EquiFormPolicy: the datamodule's schema has a different layout than the policy's "
                             "(link data.schema to model.schema)")
        self.schema = schema
        self.processor.schema = schema
        self.hparams["schema"] = dataclasses.asdict(schema)

    @torch.no_grad()
    def fit_normalizer(self, samples: Mapping[str, Any]) -> None:
        """Fit the normalizer on training samples (world frame, the datamodule's ``normalizer_samples``):

        - ``windows``: a collated batch of ``F`` training windows (``obs`` roles ``(F, To, ...)``,
          ``action (F, H, D)``); the denoiser runs on their clouds and the encoder gives each
          window's frame origin, exactly as in training;
        - ``gripper (T, A, G)``, ``action (T, D)``, ``eef_pos (T, A, 3)``: every training frame
          (gripper ranges; all must be finite).
        """
        windows = samples["windows"]
        obs, action = windows["obs"], windows["action"]
        stages, param = self.stages, next(self.parameters())
        points, origins = [], []
        for lo in range(0, action.shape[0], 64):  # bounded memory for the paper denoiser
            chunk = {k: obs[k][lo : lo + 64].to(param) for k in ("point_cloud", DENOISED_KEY) if k in obs}
            p = self.denoised_points(stages, chunk)
            points.append(p.cpu())
            origins.append(stages.encoder.frame(p, self.reference_index).translation.cpu())
        layout = self.schema.action_layout
        self.normalizer.fit(
            points=torch.cat(points).flatten(1, 2),
            eef_pos=obs["eef_pos"].flatten(1, 2),
            action_pos=split_action(action, layout)[0].flatten(1, 2),
            origins=torch.cat(origins),
            state_gripper=samples["gripper"],
            action_gripper=split_action(samples["action"], layout)[2],
            mode=self.stages.encoder.position_mode,
            every_frame={k: samples[k] for k in ("eef_pos", "action") if k in samples},
        )

    def actions_to_poses(self, actions: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``predict_action``'s output ``(..., D)`` (in the convention of the training store) →
        per arm position ``(..., A, 3)`` metres, rotation matrix ``(..., A, 3, 3)``, gripper ``(..., A, Ga)``,
        world frame — so a robot integrator never has to guess the rotation convention."""
        return actions_to_poses(self.schema, action_from_raw(self.schema, actions, dtype=torch.float64))

    def _training_obs(self, obs: Mapping[str, torch.Tensor]) -> Mapping[str, torch.Tensor]:
        """The observation a training step sees: one cached augmented variant per sample and step
        (``obs[AUGMENTED_KEY]``; with ``per_history`` one per sample), else the augmentation drawn
        now on the raw clouds (before the denoiser), else ``obs`` itself."""
        variants = obs.get(AUGMENTED_KEY)
        if variants is not None:
            chosen = pick_variants(variants, bool(getattr(self.augmentation, "per_history", False)))
            return {**{k: v for k, v in obs.items() if k != AUGMENTED_KEY}, DENOISED_KEY: chosen}
        if self.augmentation is not None and DENOISED_KEY not in obs:
            return {**obs, "point_cloud": self.augmentation(obs["point_cloud"])}
        return obs

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        batch = {**batch, "obs": self._training_obs(batch["obs"])}
        losses = self._losses(self.stages, batch)
        bs = batch["action"].shape[0]
        for name, value in losses.items():
            self.log(f"train/{name}", value, prog_bar=name == "loss", batch_size=bs)
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], batch_size=bs)
        return losses["loss"]

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        """The optimizer step, then the EMA update: once per optimizer step (gradient accumulation
        included), before any callback's ``on_train_batch_end`` saves a step checkpoint."""
        super().optimizer_step(*args, **kwargs)
        if self.ema_stages is not None:
            self.update_ema(self.global_step + 1)  # Lightning counts this step as completed only after the hook returns

    @torch.no_grad()
    def update_ema(self, step: int) -> None:
        """Move the EMA weights towards the trained ones after optimizer step ``step`` (1-based):
        ``e ← e + (1 - decay(step)) (p - e)``; buffers copied. Memory-bound: ~25 ms for the 68 M
        parameters of the paper config on a 2-core CPU (``benchmarks/train_step.py``)."""
        if self.ema_stages is None:
            return
        self.ema_step.fill_(step)
        weight = 1.0 - self.ema_decay(step)
        ema, trained = list(self.ema_stages.parameters()), [p.detach() for p in self.stages.parameters()]
        if ema:
            torch._foreach_lerp_(ema, trained, weight)  # one multi-tensor kernel (elementwise the same as lerp_)
        for e, b in zip(self.ema_stages.buffers(), self.stages.buffers()):
            e.copy_(b)

    def ema_decay(self, step: int) -> float:
        """EMA decay after ``step`` optimizer steps (0 on the first, so EMA starts at the weights)."""
        k = max(0, step - 1)
        if k == 0:
            return 0.0
        return min(1.0 - (1.0 + k) ** -self.ema_power, self.ema_max_decay)

    def _eval_step(self, batch: Mapping[str, Any], batch_idx: int, prefix: str) -> None:
        with _full_precision(batch["obs"]):  # validation measures the policy as it is deployed
            self._eval_losses(batch, batch_idx, prefix)

    def _eval_losses(self, batch: Mapping[str, Any], batch_idx: int, prefix: str) -> None:
        stages = self.inference_stages
        bs = batch["action"].shape[0]
        conditioned = self._condition(stages, batch["obs"])  # denoiser + frame once for loss and sample
        losses = self._losses(stages, batch, conditioned)
        self.log(f"{prefix}/loss", losses["action_loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        gen = torch.Generator(device=self.device).manual_seed(batch_idx)
        cond, frame, _ = conditioned
        chunk = self.processor.action_to_world(frame.rotation, frame.translation, stages.head.sample(cond, gen))
        pos_err = self.processor.action_position_error(self.executed(chunk), self.executed(batch["action"]))
        self.log(f"{prefix}/action_position_error_m", pos_err.mean(), batch_size=bs, sync_dist=True)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "val")

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "test")

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        gen = torch.Generator(device=self.device).manual_seed(batch_idx)
        return self.executed(self.predict_chunk(batch["obs"], gen))

    # -- construction from a config ------------------------------------------------------------
    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> EquiFormPolicy:
        """Build a policy from its ``model:`` config (init args, stages as ``class_path``/``init_args``).

        The config, with every default filled in, is kept in ``hparams`` (:meth:`record_config`), so
        a checkpoint or an exported weight file rebuilds the same policy from the file alone.
        """

        cfg = dict(config.get("init_args", config))
        cfg = {k: v for k, v in cfg.items() if not str(k).startswith("_")}  # e.g. Lightning's own markers
        parser = ArgumentParser(exit_on_error=False)
        parser.add_class_arguments(cls, "model", fail_untyped=False)
        parsed = parser.parse_object({"model": cfg})
        policy = parser.instantiate_classes(parsed).model
        policy.record_config(parsed.model.as_dict())
        return policy

    def record_config(self, config: Mapping[str, Any]) -> None:
        """Keep the stages' ``class_path`` config in ``hparams`` (what checkpoints rebuild from)."""
        for role in STAGE_ROLES:
            value = config.get(role)
            if value is not None:
                self.hparams[role] = value.as_dict() if hasattr(value, "as_dict") else copy.deepcopy(dict(value))

    @classmethod
    def load_from_checkpoint(  # type: ignore[override]
        cls,
        checkpoint_path: str | Any,
        map_location: Any = None,
        hparams_file: Any = None,
        strict: bool | None = None,
        weights_only: bool | None = None,
        **kwargs: Any,
    ) -> EquiFormPolicy:
        """Lightning's ``load_from_checkpoint``, rebuilding the stages with :meth:`from_config`.

        Always reads the file with ``torch.load(weights_only=True)``: no pickled code runs, and
        ``weights_only=False`` is refused. ``kwargs`` override recorded init args. ``hparams_file`` is
        not supported (the checkpoint records the config). No further checks:
        :meth:`load_checkpoint_safely` also refuses non-finite tensors and foreign import paths.
        """
        if hparams_file is not None:
            raise UserInputError("EquiFormPolicy.load_from_checkpoint: hparams_file is not supported; the checkpoint "
                                 "records the policy config")
        if weights_only is False:
            raise UserInputError("EquiFormPolicy.load_from_checkpoint: weights_only=False is refused; checkpoints are "
                                 "read with torch.load(weights_only=True) and never run pickled code")
        checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
        policy = cls.from_checkpoint(checkpoint, strict=True if strict is None else strict, **kwargs)
        return policy.to(map_location) if map_location is not None else policy

    @classmethod
    def from_checkpoint(cls, checkpoint: Mapping[str, Any], strict: bool = True, **overrides: Any) -> EquiFormPolicy:
        """A policy from a checkpoint dict already read (weights-only): :meth:`from_config` on its
        ``hyper_parameters`` (``overrides`` win), the module's checkpoint hook, then its ``state_dict``."""
        policy = cls.from_config({**dict(checkpoint.get("hyper_parameters") or {}), **overrides})
        policy.on_load_checkpoint(dict(checkpoint))
        policy.load_state_dict(checkpoint["state_dict"], strict=strict)
        return policy

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Store the global RNG states (torch/CUDA, numpy, python) for exact resume.

        Tensors and plain numbers only, so the checkpoint stays ``torch.load(weights_only=True)``-loadable.
        """
        checkpoint[RNG_STATE_KEY] = capture_rng_state()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Restore the RNG states when a ``Trainer`` resumes a fit from this checkpoint.

        Done here (before the first resumed step): after it, creating the train/val iterators draws
        nothing from the global RNGs (their loaders own generators), so the first resumed step draws
        the same diffusion noise and augmentations as the uninterrupted run. ``load_from_checkpoint``
        (inference) leaves the caller's RNGs alone.
        """
        try:
            trainer = self.trainer
        except RuntimeError:  # not attached to a Trainer: load_from_checkpoint
            return
        state = checkpoint.get(RNG_STATE_KEY)
        if state is None or trainer is None or trainer.state.fn != "fit":
            return
        restore_rng_state(state)

    def configure_optimizers(self) -> dict[str, Any]:
        params = list(self.stages.parameters())
        # the fused kernel (one pass per tensor for all of AdamW's updates) where torch has one for
        # these tensors: CPU and CUDA floating point; the multi-tensor default elsewhere
        fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params) or None
        opt = torch.optim.AdamW(params, lr=self.lr, betas=self.betas, weight_decay=self.weight_decay, fused=fused)
        total = self.lr_schedule_steps or int(self.trainer.estimated_stepping_batches)
        factor = lr_factor(self.warmup_steps, max(1, total), self.lr_schedule == "cosine")
        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
