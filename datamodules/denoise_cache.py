"""A sidecar cache of denoised point clouds: the denoiser is paid once per stored frame, not per step.

The geometric denoiser has no weights, so its output on a stored frame never changes. The cache
holds ``(T, num_points, 3)`` float32 frames, the denoiser's output on ``obs["point_cloud"]`` of
every stored frame (the same float32 xyz the dataset gives the policy), in a zarr group **next
to** the store, never inside it (a zip store is read-only; a user's store stays untouched)::

    <store>.cache/denoised-<hash>.zarr/
        denoised    (T, num_points, 3) float32, chunks of ``chunk_frames`` frames
        chunk_crc   (n_chunks,) int64: CRC-32 of each chunk's float32 bytes once it is written; -1 = not yet
        attrs["key"]  what the frames were computed from (below)

Key. ``<hash>`` is a digest of: the denoiser's class path, its constructor settings (every plain
attribute: ``k``, ``num_points``, ``variant`` ...) and ``cache_version`` (bumped when the
algorithm's output changes), the torch version, and the source array's identity: resolved store
path, key, shape, dtype, and a cheap content fingerprint (``meta/episode_ends``, 16 evenly spaced
rows of the cloud, and the sizes of the array's chunk files; for a zip store the members' CRC-32s,
which cover every byte). A cache whose stored key differs from the expected one is ignored and
rebuilt; any change of settings or store gives a different file name anyway.

Integrity. A chunk's CRC is written only after its frames are, so a killed fill leaves unmarked
chunks that the next fill computes (resumable), and a chunk whose bytes no longer match its CRC
(corrupted, truncated, deleted file) is detected when the cache is loaded and recomputed; an
unreadable cache group is rebuilt. Loading verifies every chunk it returns, so damaged frames are
never served.

Augmented variants. With a training augmentation (:class:`equiform.stages.augmentation.CloudAugmentation`)
the cache holds ``(T, V, num_points, 3)``: ``V = cache_variants`` corruptions of every stored raw
cloud, each drawn from ``(seed, frame, variant)`` (``(seed, episode, variant)`` with
``per_history``), then denoised; the augmentation's settings are part of the key. A variant
depends on its key only, so chunks, batches and resumed fills give the same frames.

Identity with the inline path. The frames are computed by the very denoiser module the policy
holds, in float32 on the CPU, on the same float32 conversion of the stored rows; the denoiser's
result for one cloud does not depend on the other clouds in its batch, so the cached frames equal
``denoiser(obs["point_cloud"])`` bit for bit on the CPU (a CUDA inline run differs by float error).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
import shutil
import time
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
import zarr
from torch import nn

from datamodules.store import ZarrEpisodeStore, is_zip_store, missing_store_error
from equiform.errors import UserInputError
from equiform.model.processor import _take
from equiform.model.schema import Schema, get_schema

_log = logging.getLogger("equiform.denoise_cache")
CACHE_FORMAT = 1
DENOISED_ARRAY = "denoised"
CRC_ARRAY = "chunk_crc"
_FINGERPRINT_ROWS = 16
Progress = Callable[[int, int], None]  # (frames done, frames total), called after each chunk is marked


def denoiser_settings(denoiser: nn.Module) -> dict[str, Any]:
    """The denoiser's identity: class path, plain constructor settings and ``cache_version``."""
    cls = type(denoiser)
    settings = {
        name: value
        for name, value in sorted(vars(denoiser).items())
        if not name.startswith("_") and name != "training" and isinstance(value, (bool, int, float, str, type(None)))
    }
    return {"class_path": f"{cls.__module__}.{cls.__qualname__}", "settings": settings,
            "cache_version": getattr(cls, "cache_version", None)}


def cache_directory(store_path: str | os.PathLike[str], setting: str | os.PathLike[str] | None) -> Path | None:
    """Where the caches of a store live: ``"auto"`` = ``<store>.cache`` beside the store, a path =
    that folder, ``None``/``"off"`` = no cache (``None`` returned)."""
    if setting is None or str(setting).lower() in ("off", "none", "false", ""):
        return None
    store = Path(store_path)
    if str(setting) == "auto":
        return store.parent / (store.name + ".cache")
    return Path(setting)


def _file_fingerprint(store_path: Path, key: str) -> list[Any]:
    """Per chunk file of ``data/<key>``: (name, size) for a directory store, (name, CRC-32) for a zip."""
    prefix = f"data/{key}/"
    if is_zip_store(store_path):
        with zipfile.ZipFile(store_path) as zf:
            return sorted((i.filename, i.CRC) for i in zf.infolist() if i.filename.startswith(prefix))
    root = store_path / "data" / key
    found = []
    for folder, _, files in os.walk(root):
        for name in files:
            full = Path(folder) / name
            found.append((str(full.relative_to(root)), full.stat().st_size))
    return sorted(found)


def source_identity(store: ZarrEpisodeStore, key: str) -> dict[str, Any]:
    """Path, key, shape, dtype and a cheap content fingerprint of ``data/<key>`` (module docstring)."""
    shape = store.shape(key)
    rows = np.unique(np.linspace(0, shape[0] - 1, min(_FINGERPRINT_ROWS, shape[0])).round().astype(np.int64))
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(store.episode_ends).tobytes())
    digest.update(np.ascontiguousarray(store.read_rows(key, rows)).tobytes())
    digest.update(json.dumps(_file_fingerprint(store.path, key)).encode())
    return {"path": str(store.path.resolve()), "key": key, "shape": list(shape), "dtype": str(store.dtype(key)),
            "fingerprint": digest.hexdigest()}


def _crc(frames: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(frames, dtype=np.float32).tobytes())


class DenoiseCache:
    """The denoised frames of one store under one denoiser (module docstring).

    Args:
        store: the episode store (read only).
        schema: its schema (which key and channels are the point cloud).
        denoiser: the stage-1 module (``GeometricDenoiser``, ``FarthestPointSampler``); it must
            declare ``num_points``.
        directory: the cache folder (see :func:`cache_directory`).
        chunk_frames: frames per chunk (the unit of resume and verification).
        batch_size: clouds per denoiser call while filling.
        augmentation: a training augmentation whose ``cache_variants`` corruptions of every frame
            are cached (module docstring), or ``None`` for the denoised frames themselves.
    """

    def __init__(
        self,
        store: ZarrEpisodeStore,
        schema: Schema,
        denoiser: nn.Module,
        directory: str | os.PathLike[str],
        chunk_frames: int = 256,
        batch_size: int = 64,
        augmentation: nn.Module | None = None,
    ) -> None:
        num_points = getattr(denoiser, "num_points", None)
        if not isinstance(num_points, int):
            raise UserInputError(f"the denoiser cache needs a denoiser with an integer num_points; "
                                 f"{type(denoiser).__name__} has {num_points!r} (use --data.denoise_cache=off)")
        if chunk_frames < 1 or batch_size < 1:
            raise ValueError(f"chunk_frames and batch_size must be >= 1, got {chunk_frames} and {batch_size}")
        self.store = store
        self.field = schema.point_cloud
        self.denoiser = denoiser
        self.num_points = num_points
        self.chunk_frames = chunk_frames
        self.batch_size = batch_size
        self.augmentation = augmentation
        self.variants = None if augmentation is None else int(augmentation.cache_variants)
        self.frame_shape: tuple[int, ...] = (num_points, 3) if self.variants is None else (self.variants, num_points, 3)
        self.key = {"format": CACHE_FORMAT, "denoiser": denoiser_settings(denoiser),
                    "torch": torch.__version__.split("+")[0],
                    "field": [self.field.start, self.field.stop],
                    "source": source_identity(store, self.field.key)}
        if augmentation is not None:
            self.key["augmentation"] = denoiser_settings(augmentation)
        name = hashlib.sha256(json.dumps(self.key, sort_keys=True).encode()).hexdigest()[:16]
        self.path = Path(directory) / f"denoised-{name}.zarr"
        self.num_frames = store.num_steps
        self.num_chunks = -(-self.num_frames // chunk_frames)
        self.filled_chunks = 0  # chunks the last load() computed

    # -- the zarr group ---------------------------------------------------------------------
    def _matches(self, group: zarr.Group) -> bool:
        try:
            data, crc = group[DENOISED_ARRAY], group[CRC_ARRAY]
        except KeyError:
            return False
        return (group.attrs.get("key") == json.loads(json.dumps(self.key))
                and tuple(data.shape) == (self.num_frames, *self.frame_shape) and data.dtype == np.float32
                and tuple(data.chunks)[0] == self.chunk_frames and tuple(crc.shape) == (self.num_chunks,))

    def _create(self) -> zarr.Group:
        if self.path.exists():
            shutil.rmtree(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        group = zarr.open_group(str(self.path), mode="w", zarr_format=2)
        group.create_array(DENOISED_ARRAY, shape=(self.num_frames, *self.frame_shape), dtype=np.float32,
                           chunks=(self.chunk_frames, *self.frame_shape), fill_value=0.0,
                           config={"write_empty_chunks": True})
        crc = group.create_array(CRC_ARRAY, shape=(self.num_chunks,), dtype=np.int64,
                                 chunks=(max(1, self.num_chunks),), fill_value=-1)
        crc[:] = -1
        group.attrs["key"] = self.key  # last: a group without it is never taken for a valid cache
        return group

    def _open(self) -> zarr.Group:
        """The cache group, rebuilt (empty) when it is missing, unreadable or for another key."""
        if self.path.exists():
            try:
                group = zarr.open_group(str(self.path), mode="r+", use_consolidated=False)
                if self._matches(group):
                    group[CRC_ARRAY][:]  # the markers must decode
                    return group
                _log.warning("%s: denoiser cache of other settings or another store; rebuilding it", self.path)
            except Exception as err:  # any unreadable group is rebuilt, never used
                _log.warning("%s: unreadable denoiser cache (%s: %s); rebuilding it", self.path, type(err).__name__, err)
        return self._create()

    def _verified(self, group: zarr.Group, chunk: int, expected: int) -> np.ndarray | None:
        """The chunk's frames if they decode and match their CRC, else ``None``."""
        lo, hi = chunk * self.chunk_frames, min((chunk + 1) * self.chunk_frames, self.num_frames)
        if expected < 0:
            return None
        try:
            frames = np.asarray(group[DENOISED_ARRAY][lo:hi])
        except Exception as err:  # a truncated/garbled chunk file
            _log.warning("%s: chunk %d (frames %d-%d) does not decode (%s); recomputing it", self.path, chunk, lo, hi - 1, err)
            return None
        if _crc(frames) != expected:
            _log.warning("%s: chunk %d (frames %d-%d) does not match its checksum; recomputing it", self.path, chunk, lo, hi - 1)
            return None
        return frames

    # -- filling and loading ------------------------------------------------------------------
    def _compute(self, lo: int, hi: int) -> np.ndarray:
        """The denoiser on stored frames ``[lo, hi)``: ``(hi - lo, *frame_shape)`` float32."""
        raw = self.store.read(self.field.key, lo, hi)
        # the conversion raw_to_roles gives the dataset (field channels, xyz, float32, contiguous)
        cloud = _take({self.field.key: raw}, self.field, str(self.store.path))[..., :3].to(torch.float32).contiguous()
        if self.augmentation is not None:
            cloud = self._augmented(cloud, lo, hi)
        out = []
        with torch.no_grad():
            for start in range(0, cloud.shape[0], self.batch_size):
                out.append(self.denoiser(cloud[start : start + self.batch_size]).to(torch.float32))
        return torch.cat(out).numpy().reshape(hi - lo, *self.frame_shape)

    def _augmented(self, cloud: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
        """``(F, N, 3)`` raw frames ``[lo, hi)`` → their ``(F * V, N, 3)`` augmented variants, frame-major."""
        assert self.augmentation is not None and self.variants is not None
        frames = np.arange(lo, hi)
        owner = np.searchsorted(self.store.episode_ends, frames, side="right") if self.augmentation.per_history else frames
        keys = np.stack([np.repeat(owner, self.variants), np.tile(np.arange(self.variants), hi - lo)], axis=1)
        draw = self.augmentation.seeded_draw(keys, cloud.shape[1])
        return self.augmentation.apply(cloud.repeat_interleave(self.variants, dim=0), draw)

    def load(self, stop: int | None = None, progress: Progress | None = None) -> np.ndarray:
        """Frames ``[0, stop)`` (default: all), computing the chunks that are missing or damaged.

        Returns:
            ``(stop, *frame_shape)`` float32, every chunk verified against its CRC.
        """
        stop = self.num_frames if stop is None else stop
        if not 0 < stop <= self.num_frames:
            raise ValueError(f"{self.path}: stop={stop} outside [1, {self.num_frames}]")
        group = self._open()
        crc = group[CRC_ARRAY]
        marks = np.asarray(crc[:])
        needed = -(-stop // self.chunk_frames)
        frames = np.empty((min(needed * self.chunk_frames, self.num_frames), *self.frame_shape), dtype=np.float32)
        todo = []
        for c in range(needed):
            got = self._verified(group, c, int(marks[c]))
            if got is None:
                todo.append(c)
            else:
                frames[c * self.chunk_frames : c * self.chunk_frames + got.shape[0]] = got
        total = sum(min((c + 1) * self.chunk_frames, self.num_frames) - c * self.chunk_frames for c in todo)
        if todo:
            _log.info("%s: denoising %d frames of %s (%d of %d chunks to fill)", self.path, total,
                      self.store.path, len(todo), needed)
        started, done = time.perf_counter(), 0
        for c in todo:
            lo, hi = c * self.chunk_frames, min((c + 1) * self.chunk_frames, self.num_frames)
            result = self._compute(lo, hi)
            group[DENOISED_ARRAY][lo:hi] = result
            crc[c] = _crc(result)  # after the frames: an unmarked chunk is recomputed by the next fill
            frames[lo:hi] = result
            done += hi - lo
            rate = done / max(time.perf_counter() - started, 1e-9)
            _log.info("%s: %d/%d frames denoised (%.0f%%, %.1f frames/s)", self.path, done, total, 100 * done / total, rate)
            if progress is not None:
                progress(done, total)
        self.filled_chunks = len(todo)
        return frames[:stop]

    def status(self) -> tuple[int, int]:
        """(chunks marked complete, chunks in all) without verifying or computing anything."""
        if not self.path.exists():
            return 0, self.num_chunks
        try:
            group = zarr.open_group(str(self.path), mode="r", use_consolidated=False)
            if not self._matches(group):
                return 0, self.num_chunks
            return int((np.asarray(group[CRC_ARRAY][:]) >= 0).sum()), self.num_chunks
        except Exception:
            return 0, self.num_chunks


class DenoisedFrames:
    """Cached frames served under one key with the store reading interface the sampler uses
    (``read(key, start, stop)``, ``episode_ends``), so windows are padded exactly as raw keys are."""

    def __init__(self, frames: np.ndarray, key: str, episode_ends: np.ndarray) -> None:
        self.frames = frames
        self.key = key
        self.episode_ends = episode_ends

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        if key != self.key:
            raise KeyError(f"the denoiser cache holds {self.key!r}, not {key!r}")
        return self.frames[start:stop]


def stage_from_config(config: dict[str, Any], role: str, path: Path) -> nn.Module | None:
    """``model.<role>`` of a fit config built from its ``class_path`` + ``init_args``; ``None`` when absent."""

    spec = (config.get("model") or {}).get(role)
    if spec is None:
        return None
    if not isinstance(spec, dict) or "class_path" not in spec:
        raise UserInputError(f"--config {str(path)!r}: model.{role} is {spec!r}; expected a class_path (+ init_args)")
    class_path = str(spec["class_path"])
    if not class_path.startswith("equiform."):
        raise UserInputError(f"--config {str(path)!r}: model.{role}.class_path {class_path!r} is not an equiform "
                             "class; only equiform stages are built from a config here")
    module_name, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as err:
        raise UserInputError(f"--config {str(path)!r}: cannot import model.{role}.class_path {class_path!r} ({err})") from None
    try:
        return cls(**(spec.get("init_args") or {}))
    except (TypeError, ValueError) as err:
        raise UserInputError(f"--config {str(path)!r}: model.{role}.init_args: {err}") from None


def config_stage(config_path: str | os.PathLike[str], role: str, flag: str = "--config") -> nn.Module | None:
    """``model.<role>`` of the fit config file ``config_path``, built; ``None`` when the config has none.

    Raises:
        UserInputError: no such file, or a stage that cannot be built (named by its key).
    """
    path, config = _read_config(config_path, flag)
    return stage_from_config(config, role, path)


def _read_config(config_path: str | os.PathLike[str], flag: str = "--config") -> tuple[Path, dict[str, Any]]:
    """A fit config file's path and its YAML content (``{}`` when empty); ``flag`` names it in errors."""

    path = Path(config_path)
    if not path.is_file():
        raise UserInputError(f"{flag} {str(path)!r}: no such file; pass a fit config (e.g. zoo/stack_d1.yaml)")
    return path, yaml.safe_load(path.read_text()) or {}


def denoiser_from_config(config_path: str | os.PathLike[str]) -> tuple[nn.Module, nn.Module | None, dict[str, Any]]:
    """The ``model.denoiser`` of a fit config, its ``model.augmentation`` (or ``None``) and its ``data`` section.

    Raises:
        UserInputError: no such file, no denoiser, or a class outside ``equiform``.
    """
    path, config = _read_config(config_path)
    denoiser = stage_from_config(config, "denoiser", path)
    if denoiser is None:
        raise UserInputError(f"--config {str(path)!r}: model.denoiser is None; the denoiser cache needs a "
                             "model.denoiser with a class_path (a config without a denoiser has nothing to cache)")
    return denoiser, stage_from_config(config, "augmentation", path), dict(config.get("data") or {})


def fill_store_cache(
    store_path: str | os.PathLike[str],
    denoiser: nn.Module,
    schema: str | Schema = "mimicgen",
    cache: str | os.PathLike[str] | None = "auto",
    batch_size: int = 64,
    augmentation: nn.Module | None = None,
) -> tuple[Path, int, int]:
    """Fill the cache ``EpisodeDataModule.attach_denoiser`` reads (``equiform data denoise``): the
    denoised frames, and with a training ``augmentation`` also its augmented variants.

    Returns:
        the (augmented, when given) cache path, frames in the store, chunks computed now (0 = it was complete).
    """

    path = Path(store_path)
    if not path.exists():
        raise missing_store_error(path)
    directory = cache_directory(path, cache)
    if directory is None:
        raise UserInputError("--cache-dir off: nothing to fill; pass a folder or leave it out (beside the store)")
    resolved = get_schema(schema)
    store = ZarrEpisodeStore(path, keys=[resolved.point_cloud.key])
    cache_obj = DenoiseCache(store, resolved, denoiser, directory, batch_size=batch_size)
    cache_obj.load()
    filled = cache_obj.filled_chunks
    if augmentation is not None:
        cache_obj = DenoiseCache(store, resolved, denoiser, directory, batch_size=batch_size, augmentation=augmentation)
        cache_obj.load()
        filled += cache_obj.filled_chunks
    return cache_obj.path, cache_obj.num_frames, filled
