"""Episode stores in the diffusion_policy / DP3 zarr layout.

Layout (zarr format 2, as DP3 wrote it, or format 3)::

    <store>.zarr/
        data/<key>          (T_total, ...)   every step of every episode, concatenated on axis 0
        meta/episode_ends   (E,) int64       cumulative exclusive ends: episode i is
                                             data[ends[i-1]:ends[i]] (ends[-1] == T_total)

:class:`ZarrEpisodeStore` reads such a store lazily (it never loads a whole array) and is safe to
hand to DataLoader workers. :class:`EpisodeStoreWriter` writes one episode at a time.

Interrupted writes. The writer appends an episode's rows to every ``data/<key>`` first and
rewrites ``meta/episode_ends`` last, so the complete episodes are always described by
``episode_ends``. A write interrupted in between leaves ``data/*`` longer than
``episode_ends[-1]``. Readers are strict: any ``data/<key>`` whose length differs from
``episode_ends[-1]`` is an error (a store that was not written by us and is inconsistent must not
be silently truncated). The error message points to the repair:
``EpisodeStoreWriter(path, resume=True)`` truncates ``data/*`` back to ``episode_ends[-1]`` (and
drops a half-written trailing ``episode_ends`` entry), after which the store is valid again and
appending continues.
"""

from __future__ import annotations

import os
import shutil
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr
from zarr.codecs import BloscCodec

from datamodules.errors import DatasetError, DatasetKeyError, DatasetNotFoundError

EPISODE_ENDS_KEY = "meta/episode_ends"
CREATE_HINT = (
    "point --data.path at a DP/DP3-layout zarr store (data/<key>, meta/episode_ends; e.g. a MimicGen "
    "dataset exported by DP3), create one in simulation with `equiform data generate TASK --episodes N "
    "--out PATH.zarr` (or set `data.generate_if_missing: N` in the config), convert a MimicGen HDF5 file "
    "with `equiform data convert SRC.hdf5 OUT.zarr`, or write your own demonstrations with "
    "datamodules.EpisodeStoreWriter"
)
REPAIR_HINT = (
    "if the store was written by EpisodeStoreWriter and the write was interrupted, reopen it with "
    "EpisodeStoreWriter(path, resume=True) to drop the partial episode"
)
# Read this many bytes (rounded to whole chunks) per block when streaming over a whole array.
_STREAM_BLOCK_BYTES = 16 * 2**20
_BLOSC_CNAMES = ("zstd", "lz4", "lz4hc", "zlib", "blosclz")
_SHUFFLE_NAMES = {0: "noshuffle", 1: "shuffle", 2: "bitshuffle", -1: "autoshuffle"}


StoreKeyError = DatasetKeyError  # a missing store key (a KeyError whose message prints as written)


def missing_store_error(path: str | os.PathLike[str]) -> DatasetNotFoundError:
    """The error for a store path that does not exist (a FileNotFoundError the CLI prints as a message)."""
    return DatasetNotFoundError(f"episode store {str(path)!r} does not exist; {CREATE_HINT}")


def codec_description(codec: Any) -> dict[str, Any]:
    """A codec (numcodecs for format 2, zarr.codecs for format 3) as ``{"id": name, **config}``.

    Blosc's ``shuffle`` is normalised to its name so both formats describe the same codec alike.
    """
    if hasattr(codec, "get_config"):  # numcodecs (format 2)
        desc = dict(codec.get_config())
    else:  # zarr.codecs (format 3)
        raw = codec.to_dict()
        desc = {"id": raw["name"], **dict(raw.get("configuration", {}))}
    shuffle = desc.get("shuffle")
    if isinstance(shuffle, int):
        desc["shuffle"] = _SHUFFLE_NAMES.get(shuffle, str(shuffle))
    elif shuffle is not None:
        desc["shuffle"] = str(getattr(shuffle, "value", shuffle))
    if "cname" in desc:
        desc["cname"] = str(getattr(desc["cname"], "value", desc["cname"]))
    return desc


def chunk_blocks(start: int, stop: int, chunk_rows: int, row_bytes: int) -> Iterator[tuple[int, int]]:
    """Split rows ``[start, stop)`` into blocks aligned to whole chunks of ``chunk_rows`` rows,
    each about ``_STREAM_BLOCK_BYTES`` (so every chunk is decoded once, memory stays bounded)."""
    per_block = max(1, _STREAM_BLOCK_BYTES // max(1, row_bytes * chunk_rows)) * chunk_rows
    lo = start
    while lo < stop:
        hi = min(stop, (lo // chunk_rows) * chunk_rows + per_block)
        yield lo, hi
        lo = hi


def merge_ranges(ranges: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """Sorted, merged, non-empty ``[start, stop)`` ranges."""
    out: list[tuple[int, int]] = []
    for lo, hi in sorted(r for r in ranges if r[1] > r[0]):
        if out and lo <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def is_zip_store(path: Path) -> bool:
    """A zip-packed store (Diffusion Policy's ``ReplayBuffer`` cache, ``*.zarr.zip``): read-only."""
    return path.suffix == ".zip" and path.is_file()


def _open_group(path: Path, mode: str) -> zarr.Group:
    if not path.exists():
        raise missing_store_error(path)
    if is_zip_store(path):
        if mode != "r":
            raise DatasetError(f"{str(path)!r} is a zip-packed store (read-only); unzip it to a .zarr directory to write to it")
        try:
            store = zarr.storage.ZipStore(str(path), mode="r")
            return zarr.open_group(store=store, mode="r", use_consolidated=False)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
            raise DatasetError(f"{str(path)!r} is not a readable zip-packed zarr store ({err}); {CREATE_HINT}") from err
    try:
        # Consolidated metadata (if any) is ignored: it goes stale when a store is appended to.
        return zarr.open_group(str(path), mode=mode, use_consolidated=False)
    except FileNotFoundError as err:
        raise ValueError(f"{str(path)!r} exists but is not a zarr group ({err}); {CREATE_HINT}") from err


def _validate_episode_ends(ends: np.ndarray, dtype: np.dtype, path: Path) -> np.ndarray:
    where = f"{str(path)!r}: {EPISODE_ENDS_KEY}"
    if ends.ndim != 1:
        raise ValueError(f"{where} must be 1-D (one cumulative end per episode); got shape {ends.shape}")
    if not np.issubdtype(dtype, np.integer):
        raise ValueError(f"{where} must hold integers; got dtype {dtype}")
    if ends.size == 0:
        raise ValueError(f"{where} is empty: the store holds no complete episode")
    if ends[0] <= 0:
        raise ValueError(f"{where}[0] must be > 0 (the end of the first episode); got {int(ends[0])}")
    steps = np.diff(ends)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise ValueError(
            f"{where} must be strictly increasing (cumulative episode ends); "
            f"entry {i} is {int(ends[i])} after {int(ends[i - 1])} ({REPAIR_HINT})"
        )
    return ends.astype(np.int64)


class ZarrEpisodeStore:
    """Read-only, streaming view of an episode store.

    Args:
        path: the ``.zarr`` directory.
        keys: the ``data/<key>`` arrays to use (validated); ``None`` = every array under ``data/``.

    Only metadata is read on construction. Rows are read on demand with :meth:`read`. The zarr
    handle is opened lazily per process (cached by pid), so the store can be pickled into
    DataLoader workers, forked or spawned.
    """

    def __init__(self, path: str | os.PathLike[str], keys: Sequence[str] | None = None) -> None:
        self._path = Path(path)
        self._pid: int | None = None
        self._group: zarr.Group | None = None
        self._arrays: dict[str, zarr.Array] = {}

        root = self._root()
        if EPISODE_ENDS_KEY not in root:
            raise StoreKeyError(
                f"{str(self._path)!r}: missing {EPISODE_ENDS_KEY!r} (the cumulative end of every episode); "
                f"is this a diffusion_policy/DP3-style store? top-level members: {sorted(root.keys())}"
            )
        ends_arr = root[EPISODE_ENDS_KEY]
        self._episode_ends = _validate_episode_ends(np.asarray(ends_arr[...]), ends_arr.dtype, self._path)

        available = self.available_keys()
        if keys is None:
            keys = available
        self._keys = tuple(dict.fromkeys(keys))
        num_steps = int(self._episode_ends[-1])
        self._meta: dict[str, tuple[tuple[int, ...], np.dtype, tuple[int, ...]]] = {}
        for key in self._keys:
            if key not in available:
                raise StoreKeyError(
                    f"{str(self._path)!r}: missing key 'data/{key}'; available keys: {available}"
                )
            arr = self._array(key)
            if arr.ndim < 1 or arr.shape[0] != num_steps:
                length = arr.shape[0] if arr.ndim else "a scalar"
                raise ValueError(
                    f"{str(self._path)!r}: 'data/{key}' has {length} steps but {EPISODE_ENDS_KEY}[-1] = "
                    f"{num_steps}; every data array must hold exactly episode_ends[-1] steps ({REPAIR_HINT})"
                )
            self._meta[key] = (tuple(arr.shape), np.dtype(arr.dtype), tuple(arr.chunks))

    # -- per-process handles ------------------------------------------------------------------
    def _root(self) -> zarr.Group:
        pid = os.getpid()
        if self._group is None or self._pid != pid:
            # A handle opened in another process (before fork / in the parent) is not reused.
            self._group = _open_group(self._path, mode="r")
            self._arrays = {}
            self._pid = pid
        return self._group

    def _array(self, key: str) -> zarr.Array:
        root = self._root()
        arr = self._arrays.get(key)
        if arr is None:
            # Opening an array reads its metadata; cache it (reads happen once per sample).
            arr = root[f"data/{key}"]
            self._arrays[key] = arr
        return arr

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_pid=None, _group=None, _arrays={})
        return state

    # -- metadata -----------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return self._path

    @property
    def episode_ends(self) -> np.ndarray:
        """``(E,)`` int64 cumulative exclusive episode ends."""
        return self._episode_ends

    @property
    def num_episodes(self) -> int:
        return int(self._episode_ends.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self._episode_ends[-1])

    @property
    def episode_lengths(self) -> np.ndarray:
        """``(E,)`` int64 steps per episode."""
        return np.diff(self._episode_ends, prepend=0)

    @property
    def keys(self) -> tuple[str, ...]:
        """The validated ``data/`` keys this store was opened with."""
        return self._keys

    @property
    def attrs(self) -> dict[str, Any]:
        """The store's root attributes (e.g. ``rotation_encodings``, ``task``), as a plain dict."""
        return dict(self._root().attrs)

    @property
    def zarr_format(self) -> int:
        return int(self._root().metadata.zarr_format)

    def available_keys(self) -> list[str]:
        """Every array under ``data/`` (sorted), whether or not this store was opened with it."""
        root = self._root()
        if "data" not in root:
            return []
        return sorted(root["data"].array_keys())

    def _check_key(self, key: str) -> None:
        if key not in self._meta:
            raise StoreKeyError(
                f"{str(self._path)!r}: key {key!r} is not among the keys this store was opened with {list(self._keys)}"
            )

    def shape(self, key: str) -> tuple[int, ...]:
        """Full array shape ``(T_total, ...)``."""
        self._check_key(key)
        return self._meta[key][0]

    def dtype(self, key: str) -> np.dtype:
        self._check_key(key)
        return self._meta[key][1]

    def chunks(self, key: str) -> tuple[int, ...]:
        self._check_key(key)
        return self._meta[key][2]

    def compressors(self, key: str) -> tuple[dict[str, Any], ...]:
        """The array's compressors as ``{"id": name, **config}`` dicts (same form for both formats)."""
        self._check_key(key)
        return tuple(codec_description(c) for c in self._array(key).compressors)

    def stored_bytes(self, key: str) -> int:
        """Bytes the array's chunks take on disk (compressed)."""
        self._check_key(key)
        return int(self._array(key).nbytes_stored())

    # -- data ---------------------------------------------------------------------------------
    def episode_range(self, episode: int) -> tuple[int, int]:
        """Global rows ``[start, stop)`` of an episode."""
        if not 0 <= episode < self.num_episodes:
            raise IndexError(f"{str(self._path)!r}: episode {episode} out of range (store has {self.num_episodes})")
        start = int(self._episode_ends[episode - 1]) if episode > 0 else 0
        return start, int(self._episode_ends[episode])

    def episode_of_step(self, step: int) -> int:
        """The episode that global row ``step`` belongs to."""
        return int(np.searchsorted(self._episode_ends, step, side="right"))

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of ``data/<key>``: ``(stop - start, ...)`` (one contiguous read)."""
        self._check_key(key)
        if not 0 <= start <= stop <= self.num_steps:
            raise IndexError(
                f"{str(self._path)!r}: rows [{start}, {stop}) of 'data/{key}' out of range [0, {self.num_steps}]"
            )
        return np.asarray(self._array(key)[start:stop])

    def iter_blocks(self, key: str, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Stream rows ``[start, stop)`` as ``(first_row, block)`` in whole-chunk blocks."""
        self._check_key(key)
        stop = self.num_steps if stop is None else stop
        shape, dtype, chunks = self._meta[key]
        row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        for lo, hi in chunk_blocks(start, stop, chunks[0], row_bytes):
            yield lo, self.read(key, lo, hi)

    def read_rows(self, key: str, rows: np.ndarray) -> np.ndarray:
        """Arbitrary sorted global rows ``(R,)`` of ``data/<key>``: ``(R, ...)``; each chunk is decoded once."""
        self._check_key(key)
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= self.num_steps):
            raise IndexError(f"{str(self._path)!r}: rows of 'data/{key}' out of range [0, {self.num_steps})")
        return np.asarray(self._array(key).oindex[rows])

    def check_finite(self, keys: Sequence[str] | None = None, episodes: Sequence[int] | None = None) -> None:
        """Raise ValueError at the first NaN/inf, naming the key, episode and step.

        Streams chunk by chunk (bounded memory). Integer/bool arrays are skipped (always finite).

        Args:
            keys: keys to check (default: all keys this store was opened with).
            episodes: episode indices to check (default: all).
        """
        check_finite(self, self._keys if keys is None else keys, episodes)

    def __repr__(self) -> str:
        return (
            f"ZarrEpisodeStore({str(self._path)!r}, episodes={self.num_episodes}, steps={self.num_steps}, "
            f"keys={list(self._keys)})"
        )


def check_finite(
    store: ZarrEpisodeStore | InMemoryEpisodeStore, keys: Sequence[str], episodes: Sequence[int] | None = None
) -> None:
    """See :meth:`ZarrEpisodeStore.check_finite` (shared by both store kinds)."""
    if episodes is None:
        ranges = [(0, store.num_steps)]
    else:
        ranges = merge_ranges([store.episode_range(int(e)) for e in episodes])
    for key in keys:
        if not np.issubdtype(store.dtype(key), np.inexact):
            continue
        for lo, hi in ranges:
            for first, block in store.iter_blocks(key, lo, hi):
                finite = np.isfinite(block).reshape(block.shape[0], -1).all(axis=1)
                if finite.all():
                    continue
                row = first + int(np.argmin(finite))
                episode = int(np.searchsorted(store.episode_ends, row, side="right"))
                ep_start, _ = store.episode_range(episode)
                kind = "NaN" if np.isnan(block[row - first]).any() else "inf"
                raise ValueError(
                    f"{str(store.path)!r}: 'data/{key}' holds {kind} in episode {episode} at step "
                    f"{row - ep_start} (global row {row}); fix or drop that episode"
                )


class InMemoryEpisodeStore:
    """The first ``num_episodes`` episodes of a store with some keys loaded into RAM.

    ``loaded`` keys are read from RAM; every other key of ``source`` is still read (streamed)
    from ``source``. The datamodule uses this to keep the small low-dim keys in RAM (each zarr
    read costs ~0.5 ms of overhead, more than the data) while point clouds stream. Same reading
    interface as :class:`ZarrEpisodeStore` (``read``, ``episode_range``, ``episode_ends`` ...).
    """

    def __init__(self, source: ZarrEpisodeStore, loaded: Sequence[str], num_episodes: int | None = None) -> None:
        n = source.num_episodes if num_episodes is None else num_episodes
        if not 1 <= n <= source.num_episodes:
            raise ValueError(f"{str(source.path)!r}: cannot load {n} episodes; the store has {source.num_episodes}")
        self._source = source
        self._episode_ends = source.episode_ends[:n].copy()
        stop = int(self._episode_ends[-1])
        self._data = {key: source.read(key, 0, stop) for key in dict.fromkeys(loaded)}

    @property
    def source(self) -> ZarrEpisodeStore:
        return self._source

    @property
    def path(self) -> Path:
        return self._source.path

    @property
    def episode_ends(self) -> np.ndarray:
        """``(E,)`` ends of the first ``num_episodes`` episodes."""
        return self._episode_ends

    @property
    def num_episodes(self) -> int:
        return int(self._episode_ends.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self._episode_ends[-1])

    @property
    def keys(self) -> tuple[str, ...]:
        return self._source.keys

    @property
    def loaded_keys(self) -> tuple[str, ...]:
        return tuple(self._data)

    @property
    def nbytes(self) -> int:
        """RAM held by the loaded keys."""
        return sum(a.nbytes for a in self._data.values())

    def episode_range(self, episode: int) -> tuple[int, int]:
        if not 0 <= episode < self.num_episodes:
            raise IndexError(f"{str(self.path)!r}: episode {episode} out of range (using {self.num_episodes})")
        start = int(self._episode_ends[episode - 1]) if episode > 0 else 0
        return start, int(self._episode_ends[episode])

    def dtype(self, key: str) -> np.dtype:
        return self._data[key].dtype if key in self._data else self._source.dtype(key)

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._data[key].shape) if key in self._data else (self.num_steps, *self._source.shape(key)[1:])

    def _check_rows(self, key: str, start: int, stop: int) -> None:
        if not 0 <= start <= stop <= self.num_steps:
            raise IndexError(f"{str(self.path)!r}: rows [{start}, {stop}) of 'data/{key}' out of range [0, {self.num_steps}]")

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        self._check_rows(key, start, stop)
        if key in self._data:
            # A copy: callers may modify what they read (e.g. in-place augmentation) without
            # corrupting the loaded data.
            return self._data[key][start:stop].copy()
        return self._source.read(key, start, stop)

    def read_rows(self, key: str, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size:
            self._check_rows(key, int(rows.min()), int(rows.max()) + 1)
        if key in self._data:
            return self._data[key][rows]
        return self._source.read_rows(key, rows)

    def iter_blocks(self, key: str, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        stop = self.num_steps if stop is None else stop
        self._check_rows(key, start, stop)
        if key not in self._data:
            yield from self._source.iter_blocks(key, start, stop)
            return
        data = self._data[key]
        for lo, hi in chunk_blocks(start, stop, 1, int(data[:1].nbytes)):
            yield lo, data[lo:hi]

    def check_finite(self, keys: Sequence[str] | None = None, episodes: Sequence[int] | None = None) -> None:
        check_finite(self, self.keys if keys is None else keys, episodes)


def _make_compressor(compressor: str | None, clevel: int, zarr_format: int) -> Any:
    if compressor is None or compressor == "none":
        return None
    if compressor not in _BLOSC_CNAMES:
        raise ValueError(f"unknown compressor {compressor!r}; choose a Blosc codec {list(_BLOSC_CNAMES)} or None")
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
        resume: append to an existing store; first repairs an interrupted write by truncating
            ``data/*`` back to ``episode_ends[-1]``.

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
    ) -> None:
        self._path = Path(path)
        if overwrite and resume:
            raise ValueError(f"{str(self._path)!r}: pass overwrite=True or resume=True, not both")
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
        self._chunk_steps = chunk_steps
        if resume:
            self._group = _open_group(self._path, mode="r+")
            self._zarr_format = int(self._group.metadata.zarr_format)
            self._compressor = _make_compressor(compressor, clevel, self._zarr_format)
            self._repair()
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
        self._group.require_group("data")
        self._group.require_group("meta")
        self._ends = self._create(EPISODE_ENDS_KEY, (0,), np.dtype(np.int64), chunks=(max(1024, chunk_steps),))
        self._data: dict[str, zarr.Array] = {}

    def _create(self, name: str, shape: tuple[int, ...], dtype: np.dtype, chunks: tuple[int, ...]) -> zarr.Array:
        return self._group.create_array(
            name, shape=shape, dtype=dtype, chunks=chunks, compressors=self._compressor, fill_value=0
        )

    def _repair(self) -> None:
        """Make an existing store consistent: keep the longest valid prefix of episode_ends that the
        data arrays fully cover, then truncate data/* to its last end."""
        if EPISODE_ENDS_KEY not in self._group:
            raise StoreKeyError(f"{str(self._path)!r}: cannot resume, missing {EPISODE_ENDS_KEY!r}")
        self._ends = self._group[EPISODE_ENDS_KEY]
        data = self._group["data"] if "data" in self._group else self._group.require_group("data")
        self._data = {key: data[key] for key in sorted(data.array_keys())}
        ends = np.asarray(self._ends[...], dtype=np.int64)
        covered = min((a.shape[0] for a in self._data.values()), default=0)
        keep = 0
        # An interrupted episode_ends update can leave a trailing fill value (0): drop it.
        while keep < ends.size and ends[keep] > (ends[keep - 1] if keep else 0) and ends[keep] <= covered:
            keep += 1
        if keep < ends.size:
            # Zero the dropped entries before shrinking: their chunk keeps bytes beyond the shape,
            # and a later append interrupted after growing the array must read 0 there (invalid,
            # so repaired again), never a stale end that looks valid.
            self._ends[keep:] = 0
            self._ends.resize((keep,))
        total = int(ends[keep - 1]) if keep else 0
        for arr in self._data.values():
            if arr.shape[0] != total:
                arr.resize((total, *arr.shape[1:]))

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
