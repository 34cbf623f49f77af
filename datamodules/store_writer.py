"""``EpisodeStoreWriter``: one episode at a time into a DP/DP3-layout zarr store (``meta/episode_ends``
rewritten last, so the complete episodes are always described); ``resume=True`` first drops the
partial tail of an interrupted write (:mod:`datamodules.store_repair`)."""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numcodecs
import numpy as np
import zarr
from zarr.codecs import BloscCodec

from datamodules.store import (
    BLOSC_CNAMES,
    EPISODE_ENDS_KEY,
    WRITER_ATTR,
    WRITER_NAME,
    open_group,
)
from datamodules.store_repair import RepairPlan, apply_plan, plan_repair
from equiform.errors import (
    DatasetError,
    UserInputError,
)

_log = logging.getLogger("equiform.store")


def _make_compressor(compressor: str | None, clevel: int, zarr_format: int) -> Any:
    if compressor is None or compressor == "none":
        return None
    if compressor not in BLOSC_CNAMES:
        raise ValueError(f"unknown compressor {compressor!r}; choose a Blosc codec {list(BLOSC_CNAMES)} or None")
    if zarr_format == 2:
        return numcodecs.Blosc(cname=compressor, clevel=clevel, shuffle=numcodecs.Blosc.SHUFFLE)
    return BloscCodec(cname=compressor, clevel=clevel, shuffle="shuffle")


class EpisodeStoreWriter:
    """Append episodes to a store in the DP3 layout.

    Args:
        path: the ``.zarr`` directory.
        zarr_format: 2 (what DP3 wrote, default) or 3. Ignored with ``resume=True`` (the existing
            store's format is kept).
        chunk_steps: chunk length along time; a chunk is ``(chunk_steps, *per_step_shape)``.
        compressor: a Blosc codec name (``"zstd"``, ``"lz4"`` ...) with byte shuffle, or ``None``.
        clevel: compression level.
        overwrite: delete an existing store at ``path`` first.
        resume: append to an existing store. The store is validated before anything is written:
            on a store this project wrote, the partial tail an interrupted write leaves (rows of
            ``data/*`` beyond ``episode_ends[-1]``, a trailing ``0`` end) is dropped and logged
            (also in :attr:`repairs`); any other inconsistency, or any inconsistency of a store
            not written here, raises :class:`DatasetError` and leaves the store unchanged.
        repair: ``"truncate"`` (with ``resume``): also repair an inconsistent store of ours by
            keeping the longest prefix of ``episode_ends`` that every data array covers and
            truncating ``data/*`` to it (destructive; logged line by line). Foreign stores are
            never repaired.

    The first appended episode fixes the keys and their per-step shapes and dtypes. Within an
    :meth:`append`, rows go to every ``data/<key>`` first and ``meta/episode_ends`` is rewritten
    last (see the module docstring for what an interruption leaves behind).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        zarr_format: int = 2,
        chunk_steps: int = 100,
        compressor: str | None = "zstd",
        clevel: int = 3,
        overwrite: bool = False,
        resume: bool = False,
        repair: Literal["truncate"] | None = None,
    ) -> None:
        self._path = Path(path)
        if overwrite and resume:
            raise ValueError(f"{str(self._path)!r}: pass overwrite=True or resume=True, not both")
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
        if repair not in (None, "truncate") or (repair is not None and not resume):
            raise UserInputError(f"repair must be None or 'truncate' (with resume=True); got repair={repair!r}, resume={resume}")
        self._chunk_steps = chunk_steps
        self.repairs: list[str] = []  # what resume/repair removed, one line each
        if resume:
            # Everything is checked read-only first: a refused store is left byte-identical.
            plan = plan_repair(self._path)
            refusal = plan.refusal(truncate=repair == "truncate")
            if refusal is not None:
                raise DatasetError(refusal)
            self._group = open_group(self._path, mode="r+")
            self._zarr_format = int(self._group.metadata.zarr_format)
            self._compressor = _make_compressor(compressor, clevel, self._zarr_format)
            self._resume(plan)
            return
        if zarr_format not in (2, 3):
            raise ValueError(f"zarr_format must be 2 or 3, got {zarr_format}")
        if self._path.exists():
            if not overwrite:
                raise FileExistsError(
                    f"{str(self._path)!r} already exists; pass overwrite=True to replace it or resume=True to append"
                )
            shutil.rmtree(self._path) if self._path.is_dir() else self._path.unlink()
        self._zarr_format = zarr_format
        self._compressor = _make_compressor(compressor, clevel, zarr_format)
        self._group = zarr.open_group(str(self._path), mode="w", zarr_format=zarr_format)
        self._group.attrs[WRITER_ATTR] = WRITER_NAME  # what later allows resume to drop a partial tail
        self._group.require_group("data")
        self._group.require_group("meta")
        self._ends = self._create(EPISODE_ENDS_KEY, (0,), np.dtype(np.int64), chunks=(max(1024, chunk_steps),))
        self._data: dict[str, zarr.Array] = {}

    def _create(self, name: str, shape: tuple[int, ...], dtype: np.dtype, chunks: tuple[int, ...]) -> zarr.Array:
        return self._group.create_array(
            name, shape=shape, dtype=dtype, chunks=chunks, compressors=self._compressor, fill_value=0,
            # all-zero chunks too: then a missing chunk file is always damage, never "all zeros"
            config={"write_empty_chunks": True},
        )

    def _resume(self, plan: RepairPlan) -> None:
        """Open the arrays of a validated store and carry out ``plan`` (a no-op when consistent)."""
        self.repairs = plan.removals()
        for line in self.repairs:
            _log.warning("%s: %s", self._path, line)
        # Arrays opened under this config write all-zero chunks too (see _create).
        with zarr.config.set({"array.write_empty_chunks": True}):
            apply_plan(self._group, plan)
            self._ends = self._group[EPISODE_ENDS_KEY]
            data = self._group["data"] if "data" in self._group else self._group.require_group("data")
            self._data = {key: data[key] for key in sorted(data.array_keys())}

    @property
    def path(self) -> Path:
        return self._path

    @property
    def num_episodes(self) -> int:
        return int(self._ends.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self._ends[-1]) if self.num_episodes else 0

    def append(self, episode: Mapping[str, np.ndarray]) -> None:
        """Append one episode: ``{key: (T, ...)}``, every array with the same ``T >= 1``."""
        if not episode:
            raise ValueError(f"{str(self._path)!r}: cannot append an empty episode (no keys)")
        arrays = {key: np.asarray(value) for key, value in episode.items()}
        lengths = {key: (a.shape[0] if a.ndim else None) for key, a in arrays.items()}
        first_key = next(iter(arrays))
        length = lengths[first_key]
        for key, n in lengths.items():
            if n is None:
                raise ValueError(f"{str(self._path)!r}: episode key {key!r} must be (T, ...); got a scalar")
            if n != length:
                raise ValueError(
                    f"{str(self._path)!r}: episode key {key!r} has {n} steps but {first_key!r} has {length}; "
                    "every key of an episode must have the same length"
                )
        if not length:
            raise ValueError(f"{str(self._path)!r}: episode has 0 steps; episodes must have at least one step")
        if self._data:
            missing = sorted(set(self._data) - set(arrays))
            extra = sorted(set(arrays) - set(self._data))
            if missing or extra:
                raise ValueError(
                    f"{str(self._path)!r}: episode keys differ from the store's {sorted(self._data)}: "
                    f"missing {missing}, unexpected {extra}"
                )
            for key, a in arrays.items():
                arr = self._data[key]
                if tuple(a.shape[1:]) != tuple(arr.shape[1:]) or a.dtype != arr.dtype:
                    raise ValueError(
                        f"{str(self._path)!r}: episode key {key!r} has per-step shape {tuple(a.shape[1:])} and dtype "
                        f"{a.dtype}; the store holds per-step shape {tuple(arr.shape[1:])}, dtype {arr.dtype}"
                    )
        else:
            for key, a in arrays.items():
                if a.dtype == object:
                    raise ValueError(f"{str(self._path)!r}: episode key {key!r} has dtype object; use numeric arrays")
                shape = (0, *a.shape[1:])
                self._data[key] = self._create(f"data/{key}", shape, a.dtype, chunks=(self._chunk_steps, *a.shape[1:]))

        start = self.num_steps
        stop = start + int(length)
        for key, a in arrays.items():
            arr = self._data[key]
            arr.resize((stop, *arr.shape[1:]))
            arr[start:stop] = a
        # Last: publish the episode. Until here a reader sees only the previous complete episodes
        # (plus data rows beyond episode_ends[-1], which it reports as an interrupted write).
        n = self.num_episodes
        self._ends.resize((n + 1,))
        self._ends[n] = stop

    def close(self) -> None:
        """Nothing is buffered (every append is on disk); kept for ``with`` use."""

    def __enter__(self) -> EpisodeStoreWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
