"""LightningDataModule over an episode store (see :mod:`datamodules.store`).

Every item is a window of one episode, turned into the roles the policy understands by
:mod:`equiform.model.processor` (the same code path ``EquiFormPolicy.predict_action`` uses at deployment)::

    {
        "obs": {
            "point_cloud": (To, N, 3),      float32, xyz in metres
            "eef_pos":     (To, A, 3),      float32
            "eef_rot":     (To, A, 3, 3),   float32 rotation matrices
            "gripper":     (To, A, G),      float32
        },
        "action": (H, A * (3 + 6 + Ga)),    float32, per arm [pos, rot6d columns, gripper]
    }

with ``To = n_obs_steps``, ``H = horizon``; a DataLoader batch adds a leading ``B``.
Episodes are split into train/val as whole episodes (no window of a val episode is trained on).
"""

from __future__ import annotations

import copy
import logging
import os
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from datamodules.denoise_cache import DenoiseCache, DenoisedFrames, cache_directory
from datamodules.memory_store import InMemoryEpisodeStore
from datamodules.recipe import DatasetRecipe
from datamodules.sampler import (
    ResumableDataLoader,
    ResumableShuffleSampler,
    SequenceSampler,
    seed_worker,
)
from datamodules.store import (
    StoreKeyError,
    ZarrEpisodeStore,
    merge_ranges,
    missing_store_error,
)
from datamodules.validation import (
    check_finite_keys,
    validate_rotations,
    warn_if_not_metres,
)
from equiform.errors import DatasetError, UserInputError
from equiform.geometry.clouds import WorkspaceBox
from equiform.model.processor import (
    AUGMENTED_KEY,
    DENOISED_KEY,
    Window,
    WindowError,
    action_from_raw,
    check_action_rotation_convention,
    raw_to_roles,
)
from equiform.model.schema import (
    CLOUD_CROP_ATTR,
    ROTATION_ENCODINGS_ATTR,
    SCHEMA_PRESETS,
    Schema,
    get_schema,
)

EpisodeReader = ZarrEpisodeStore | InMemoryEpisodeStore  # what an EpisodeDataset reads from
_log = logging.getLogger("equiform.datamodule")


class EpisodeDataset(Dataset):
    """Windows of the episodes selected by ``sampler`` as policy-ready tensors (module docstring)."""

    def __init__(self, store: EpisodeReader, sampler: SequenceSampler, schema: Schema) -> None:
        self.store = store
        self.sampler = sampler
        self.schema = schema
        self.obs_keys = schema.observation_keys()
        self.action_key = schema.action.key
        # set by EpisodeDataModule.attach_denoiser: cached denoised frames, served as obs[DENOISED_KEY]
        # instead of decoding the raw cloud (obs["point_cloud"] is then an empty (To, 0, 3) placeholder)
        self.denoised: DenoisedFrames | None = None

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, i: int) -> dict[str, Any]:
        # Two reads so a key that is both an observation and the action is still handled.
        pc_key = self.schema.point_cloud.key
        denoised = self.denoised
        keys = [k for k in self.obs_keys if k != pc_key] if denoised is not None else self.obs_keys
        raw_obs = self.sampler.sample(self.store, i, keys, [])
        raw_action = self.sampler.sample(self.store, i, [], [self.action_key])[self.action_key]
        if denoised is not None:
            raw_obs[pc_key] = np.zeros((self.sampler.n_obs_steps, 0, 3), dtype=np.float32)
        obs = raw_to_roles(self.schema, raw_obs, source=str(self.store.path))
        if denoised is not None:
            # padded at episode edges like every raw key (the sampler repeats the edge frames)
            obs[denoised.key] = torch.from_numpy(np.ascontiguousarray(self.sampler.sample(denoised, i, [denoised.key], [])[denoised.key]))
        action = action_from_raw(self.schema, raw_action)
        for name, value in [*obs.items(), ("action", action)]:
            # Cheap guard (also catches e.g. a zero quaternion turning into NaN rotations).
            if not torch.isfinite(value).all():
                w = self.sampler.window(i)
                raise ValueError(
                    f"{str(self.store.path)!r}: non-finite {name!r} in episode {w.episode} "
                    f"(window {i}, episode steps {w.offset}..{w.offset + self.sampler.horizon - 1})"
                )
        return {"obs": obs, "action": action}


class EpisodeDataModule(L.LightningDataModule):
    """Train/val windows of an episode store.

    Args:
        path: the ``.zarr`` episode store.
        schema: schema preset name (``"mimicgen"``, ``"robotwin"``) or a :class:`Schema`.
        horizon: frames per window (``H``, the predicted action sequence).
        n_obs_steps: observation frames per window (``To``).
        n_action_steps: actions executed per inference (sets the end padding).
        batch_size: windows per batch.
        num_workers: DataLoader worker processes.
        val_ratio: fraction of episodes held out for validation (whole episodes).
        seed: seed of the train/val episode permutation.
        n_demo: use only the first ``n_demo`` episodes (before splitting); ``None`` = all.
        in_memory: also load the point clouds of the used episodes into RAM at setup (the
            low-dim keys always are); otherwise point clouds stream from zarr chunk by chunk.
        validate_finite: at setup, scan every key the schema reads (point cloud, end-effector
            positions, orientations, grippers, action) of the used episodes for NaN/inf, and check
            that every orientation row is a rotation, naming key, episode and step
            (:mod:`datamodules.validation`). A warning when positions do not look like metres is
            given either way.
        check_rotation_convention: at setup, check that the action orientations decode (with the
            declared or recorded convention) to the end-effector orientation a few steps later, and
            refuse a store whose rot6d convention is transposed or whose actions are not absolute poses.
        pin_memory: DataLoader ``pin_memory``.
        persistent_workers: keep workers alive between epochs (only applies when ``num_workers > 0``).
        recipe: creates the store when ``path`` does not exist (``prepare_data()``), e.g.
            ``{class_path: equiform.sim.SimulatedDemos, init_args: {task: lift, episodes: 200}}``
            (:mod:`datamodules.recipe`); ``None`` = raise the missing-store error instead.
        denoise_cache: where the policy's denoiser output is cached per stored frame (see
            :meth:`attach_denoiser`, :mod:`datamodules.denoise_cache`): ``"auto"`` = a
            ``<store>.cache`` folder beside the store, a folder path, or ``None``/``"off"`` = no
            cache (the policy denoises every batch inline).
    """

    def __init__(
        self,
        path: str,
        schema: str | Schema = "mimicgen",
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        batch_size: int = 128,
        num_workers: int = 0,
        val_ratio: float = 0.02,
        seed: int = 42,
        n_demo: int | None = None,
        in_memory: bool = False,
        validate_finite: bool = True,
        check_rotation_convention: bool = True,
        pin_memory: bool = False,
        persistent_workers: bool = True,
        recipe: DatasetRecipe | None = None,
        denoise_cache: str | None = "auto",
    ) -> None:
        super().__init__()
        # The datamodule is the `data` section of a LightningCLI config: messages name the config
        # key and its command-line flag, since that is where a user fixes them.
        try:
            self.window = Window(horizon, n_obs_steps, n_action_steps)  # validated once; linked to the model
        except WindowError as err:
            raise UserInputError(f"data.{err.field} (--data.{err.field}) {err}; change --data.horizon, "
                                 "--data.n_obs_steps or --data.n_action_steps") from None
        if batch_size < 1:
            raise UserInputError(f"data.batch_size (--data.batch_size) must be >= 1, got {batch_size}")
        if num_workers < 0:
            raise UserInputError(f"data.num_workers (--data.num_workers) must be >= 0 (0 = load in the main process), "
                                 f"got {num_workers}")
        if not 0.0 <= val_ratio < 1.0:
            raise UserInputError(f"data.val_ratio (--data.val_ratio) is out of range: val_ratio must be in [0, 1), got "
                                 f"{val_ratio}; pass the fraction of episodes held out, e.g. --data.val_ratio=0.02")
        if n_demo is not None and n_demo < 1:
            raise UserInputError(f"data.n_demo (--data.n_demo) must be >= 1, got {n_demo}; leave it unset "
                                 "(--data.n_demo=null) to use all episodes")
        if isinstance(schema, str) and schema not in SCHEMA_PRESETS:
            raise UserInputError(f"data.schema (--data.schema): unknown schema preset {schema!r}; known presets: "
                                 f"{sorted(SCHEMA_PRESETS)} (or give the schema itself as a mapping)")
        # A Schema object is left out: checkpoints must stay loadable with weights_only=True.
        self.save_hyperparameters(ignore=["recipe"] if isinstance(schema, str) else ["schema", "recipe"])
        self.path = Path(path)
        self._schema = get_schema(schema)  # fails fast on an unknown preset
        self.horizon = horizon
        self.n_obs_steps = n_obs_steps
        self.n_action_steps = n_action_steps
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.val_ratio = val_ratio
        self.seed = seed
        self.n_demo = n_demo
        self.in_memory = in_memory
        self.validate_finite = validate_finite
        self.check_rotation_convention = check_rotation_convention
        self.pin_memory = pin_memory
        self.persistent_workers = persistent_workers
        self.recipe = recipe
        self.denoise_cache = denoise_cache
        self.denoise_cache_path: Path | None = None  # the cache attach_denoiser serves from

        self._store: ZarrEpisodeStore | None = None
        self._reader: InMemoryEpisodeStore | None = None
        self.train_episodes: np.ndarray = np.zeros(0, dtype=np.int64)
        self.val_episodes: np.ndarray = np.zeros(0, dtype=np.int64)
        self.train_dataset: EpisodeDataset | None = None
        self.val_dataset: EpisodeDataset | None = None

    # -- properties ---------------------------------------------------------------------------
    @property
    def schema(self) -> Schema:
        return self._schema

    @property
    def store(self) -> ZarrEpisodeStore:
        if self._store is None:
            raise RuntimeError("EpisodeDataModule.store is available after setup(); call dm.setup() first")
        return self._store

    @property
    def num_episodes_used(self) -> int:
        """Episodes in use (``n_demo`` or all), train + val."""
        return int(self.train_episodes.size + self.val_episodes.size)

    # -- lightning hooks ----------------------------------------------------------------------
    def prepare_data(self) -> None:
        if self.path.exists():
            return
        if self.recipe is None:
            raise missing_store_error(self.path)
        # Lightning calls prepare_data once per node (rank 0) before setup(), so one process creates it.
        self.recipe.create(self.path)
        if not self.path.exists():
            raise DatasetError(f"data.recipe {self.recipe!r} returned without creating the store {str(self.path)!r}")

    def setup(self, stage: str | None = None) -> None:
        if self._store is not None:
            return  # idempotent: Lightning calls setup once per stage
        if not self.path.exists():
            raise missing_store_error(self.path)
        try:
            store = ZarrEpisodeStore(self.path, keys=self._schema.keys())
        except StoreKeyError:
            # a joint-space store (RoboTwin's DP3 export) gets the explanation and the converter to run
            refusal = self._schema.joint_space_refusal(ZarrEpisodeStore(self.path, keys=()).available_keys(), str(self.path))
            if refusal is not None:
                raise refusal from None
            raise
        # rotation encodings the store records (our writer does) take precedence over the declared ones
        recorded = store.attrs.get(ROTATION_ENCODINGS_ATTR)
        schema = self._schema.with_encodings(recorded, source=str(self.path)) if isinstance(recorded, dict) else self._schema
        schema.validate_shapes({key: store.shape(key)[1:] for key in schema.keys()}, source=str(self.path))

        num_episodes = store.num_episodes
        if self.n_demo is not None:
            if self.n_demo > num_episodes:
                raise UserInputError(
                    f"data.n_demo (--data.n_demo): n_demo={self.n_demo} but {str(self.path)!r} holds only {num_episodes} "
                    f"episodes; pass --data.n_demo={num_episodes} or fewer, or --data.n_demo=null for all of them"
                )
            num_episodes = self.n_demo
        used = np.arange(num_episodes)

        # Low-dim keys are tiny and a zarr read costs more in overhead than in data: always load
        # them. Point clouds stream unless in_memory.
        pc_key = schema.point_cloud.key
        loaded = [key for key in schema.keys() if self.in_memory or key != pc_key]
        store.check_chunks(schema.keys(), episodes=used)  # missing chunk files read as zeros: refuse, name key + rows
        reader = InMemoryEpisodeStore(store, loaded, num_episodes)
        if self.validate_finite:
            check_finite_keys(reader, schema, used)  # every key the schema reads, low-dim keys first
            # every orientation row (in RAM): a bad one mid-episode would fail at some later step
            validate_rotations(reader, schema, used)
        # always (a warning, cheap): positions in mm would train silently with a 1000x scale
        warn_if_not_metres(reader, schema, used)

        if self.check_rotation_convention:
            raw_rot = {k: reader.read(k, 0, reader.num_steps) for k in schema.observation_keys() if k != pc_key}
            check_action_rotation_convention(schema, raw_rot, reader.read(schema.action.key, 0, reader.num_steps),
                                             reader.episode_ends, source=str(self.path))
        self._schema = schema

        self.train_episodes, self.val_episodes = split_episodes(num_episodes, self.val_ratio, self.seed)
        ends = reader.episode_ends[:num_episodes]
        self.train_dataset = self._dataset(reader, ends, self.train_episodes)
        self.val_dataset = self._dataset(reader, ends, self.val_episodes)
        self._store = store
        self._reader = reader

    def _dataset(self, reader: EpisodeReader, ends: np.ndarray, episodes: np.ndarray) -> EpisodeDataset:
        mask = np.zeros(ends.shape, dtype=bool)
        mask[episodes] = True
        sampler = SequenceSampler(ends, self.window, episode_mask=mask)
        return EpisodeDataset(reader, sampler, self._schema)

    def _loader(self, dataset: EpisodeDataset, shuffle: bool) -> DataLoader:
        """The train loader (``shuffle=True``) is resumable: its order is a pure function of
        ``(shuffle seed, epoch)`` and a resumed fit skips the batches already trained on (see
        :class:`~datamodules.sampler.ResumableDataLoader`); eval loaders keep the store's order."""
        common: dict[str, Any] = dict(
            batch_size=self.batch_size,
            drop_last=False,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
        )
        if not shuffle:
            # its own generator: creating an eval iterator must not draw from the global torch RNG
            return DataLoader(dataset, shuffle=False, generator=torch.Generator().manual_seed(self.seed),
                              worker_init_fn=seed_worker, **common)
        loader = ResumableDataLoader(dataset, ResumableShuffleSampler(dataset, self.shuffle_seed()),
                                     progress=self._batches_trained_this_epoch, **common)
        if self._pending_train_state is not None:  # resuming: start where the checkpoint stopped
            loader.load_state_dict(self._pending_train_state)
            self._pending_train_state = None
        self._train_loader = loader
        return loader

    # Lightning creates the train loader before it restores its loops when configure_optimizers
    # asks for `estimated_stepping_batches`, so its own loader-state restore comes too late; the
    # datamodule's checkpoint hooks run before that.
    _train_loader: ResumableDataLoader | None = None
    _clean_denoised: DenoisedFrames | None = None  # attach_denoiser's clean frames (validation, normalizer)
    _pending_train_state: dict[str, int] | None = None

    def state_dict(self) -> dict[str, Any]:
        """The train loader's position (shuffle seed, epoch, batches trained) for exact resume."""
        return {} if self._train_loader is None else {"train_loader": self._train_loader.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending_train_state = state_dict.get("train_loader")

    def shuffle_seed(self) -> int:
        """``--seed_everything`` (Lightning's ``PL_GLOBAL_SEED``, the same on every DDP rank) if set,
        else ``seed``."""
        return int(os.environ.get("PL_GLOBAL_SEED", self.seed))

    def _batches_trained_this_epoch(self) -> int:
        trainer = self.trainer
        return 0 if trainer is None else int(trainer.fit_loop.epoch_loop.batch_progress.current.processed)

    def train_dataloader(self) -> DataLoader:
        self.setup()
        assert self.train_dataset is not None
        if len(self.train_dataset) == 0:
            lengths = np.diff(self.store.episode_ends, prepend=0)[self.train_episodes]
            raise ValueError(
                f"{str(self.path)!r}: no training windows: the {self.train_episodes.size} training episodes have "
                f"lengths {lengths.min()}..{lengths.max()}, each needs > {self.horizon - self.n_obs_steps - self.n_action_steps + 1} "
                f"steps for horizon={self.horizon}, n_obs_steps={self.n_obs_steps}, n_action_steps={self.n_action_steps}"
            )
        return self._loader(self.train_dataset, shuffle=True)

    def val_dataloader(self) -> DataLoader | list[DataLoader]:
        """The val windows; ``[]`` (Lightning skips validation) when there are none."""
        self.setup()
        if self.val_dataset is None or len(self.val_dataset) == 0:
            return []
        return self._loader(self.val_dataset, shuffle=False)

    def test_dataloader(self) -> DataLoader | list[DataLoader]:
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader | list[DataLoader]:
        return self.val_dataloader()

    # -- denoiser cache --------------------------------------------------------------
    def attach_denoiser(self, denoiser: torch.nn.Module | None, augmentation: torch.nn.Module | None = None) -> Path | None:
        """Serve ``obs[DENOISED_KEY]``, the output of ``denoiser`` on every window's clouds, from a cache.

        Called by ``EquiFormPolicy.setup("fit")`` with its denoiser. The denoiser has no weights, so
        it runs once per stored frame (batched, in this process, with a progress log) into the
        sidecar cache keyed by its settings and the store's identity
        (:class:`~datamodules.denoise_cache.DenoiseCache`: resumable, verified chunk by chunk);
        the datasets then read the cached ``(To, num_points, 3)`` frames instead of decoding the
        raw clouds, and the policy skips the denoiser. ``denoise_cache=None``/``"off"``, a
        ``None`` denoiser or an unwritable cache folder (a warning) leave inline denoising on.

        With a training ``augmentation`` (:class:`equiform.stages.augmentation.CloudAugmentation`)
        the training windows are served from a second cache instead: its ``cache_variants``
        augmented-then-denoised variants of every frame, ``(To, V, num_points, 3)`` under
        ``obs[AUGMENTED_KEY]``, from which the policy picks one per sample and step; validation
        keeps the clean frames.

        Returns:
            the (training) cache's path, or ``None`` when denoising stays inline.
        """
        self.setup()
        assert self._reader is not None and self.train_dataset is not None and self.val_dataset is not None
        directory = cache_directory(self.path, self.denoise_cache)
        served: DenoisedFrames | None = None
        served_train: DenoisedFrames | None = None
        self.denoise_cache_path = None
        if denoiser is not None and directory is not None:
            try:
                cache = DenoiseCache(self.store, self._schema, denoiser, directory)
                served = DenoisedFrames(cache.load(stop=self._reader.num_steps), DENOISED_KEY, self._reader.episode_ends)
                served_train = served
                self.denoise_cache_path = cache.path
                if augmentation is not None:
                    augmented = DenoiseCache(self.store, self._schema, denoiser, directory, augmentation=augmentation)
                    frames = augmented.load(stop=self._reader.num_steps)
                    served_train = DenoisedFrames(frames, AUGMENTED_KEY, self._reader.episode_ends)
                    self.denoise_cache_path = augmented.path
            except OSError as err:  # e.g. a read-only folder: correct results either way, only slower
                _log.warning("denoiser cache %s cannot be written (%s); the policy denoises every batch inline; "
                             "pass --data.denoise_cache=DIR (a writable folder) to cache", directory, err)
                served = served_train = None
                self.denoise_cache_path = None
        self.train_dataset.denoised = served_train
        self.val_dataset.denoised = served
        self._clean_denoised = served
        return self.denoise_cache_path

    def observed_cloud(self) -> dict[str, Any]:
        """What one stored cloud is, for the policy to record in its checkpoint: ``num_points`` per
        step and ``crop``, the workspace box it was cropped to (the store's ``cloud_crop``
        attribute, written by ``equiform data generate`` and the RoboTwin converter; ``None`` when
        the store does not record one)."""
        store = self.store
        crop = store.attrs.get(CLOUD_CROP_ATTR)
        if crop is not None:
            try:
                crop = WorkspaceBox.from_attribute(crop, f"{str(self.path)!r}: attribute {CLOUD_CROP_ATTR!r}").as_attribute()
            except ValueError as err:
                raise DatasetError(str(err)) from None
        return {"num_points": int(store.shape(self._schema.point_cloud.key)[1]), "crop": crop}

    # -- normalizer statistics ----------------------------------------------------------------
    def normalizer_samples(self, max_windows: int = 512) -> dict[str, Any]:
        """Training-split samples for the policy's normalizer (world frame, float32).

        Returns:
            ``windows``: ``F = min(max_windows, #windows)`` evenly spaced training windows, read
            through the training path and collated (``obs`` roles ``(F, To, ...)``, ``action (F, H, D)``);
            ``gripper (T, A, G)``, ``eef_pos (T, A, 3)`` and ``action (T, D)`` over every training frame ``T``.
        """
        if max_windows < 1:
            raise ValueError(f"max_windows must be >= 1, got {max_windows}")
        self.setup()
        assert self._reader is not None and self.train_dataset is not None
        reader, schema, dataset = self._reader, self._schema, self.train_dataset
        if dataset.denoised is not self._clean_denoised:  # augmented training frames: the normalizer sees clean ones
            dataset = copy.copy(dataset)
            dataset.denoised = self._clean_denoised
        if len(dataset) == 0:
            raise DatasetError(f"{str(self.path)!r}: no training windows to fit the normalizer on")
        picks = np.unique(np.linspace(0, len(dataset) - 1, min(max_windows, len(dataset))).round().astype(np.int64))
        windows = torch.utils.data.default_collate([dataset[int(i)] for i in picks])

        ranges = merge_ranges([reader.episode_range(int(e)) for e in self.train_episodes])
        pc_key = schema.point_cloud.key
        raw = {key: np.concatenate([reader.read(key, lo, hi) for lo, hi in ranges], axis=0)
               for key in schema.observation_keys() if key != pc_key}
        raw[pc_key] = np.zeros((next(iter(raw.values())).shape[0], 0, 3), dtype=np.float32)  # low-dim pass only
        roles = raw_to_roles(schema, raw, source=str(self.path))
        action = action_from_raw(schema, np.concatenate([reader.read(schema.action.key, lo, hi) for lo, hi in ranges]))
        return {"windows": windows, "gripper": roles["gripper"], "eef_pos": roles["eef_pos"], "action": action}


def split_episodes(num_episodes: int, val_ratio: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into sorted ``(train, val)``.

    ``n_val = max(1, round(val_ratio * E))`` when ``val_ratio > 0`` and ``E > 1`` (capped at
    ``E - 1`` so training keeps an episode); ``0`` when ``val_ratio == 0`` or ``E == 1``.
    """
    if val_ratio > 0 and num_episodes > 1:
        n_val = min(num_episodes - 1, max(1, round(val_ratio * num_episodes)))
    else:
        n_val = 0
    perm = np.random.default_rng(seed).permutation(num_episodes)
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)
