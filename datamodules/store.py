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
``episode_ends``. The only inconsistency an interrupted write can leave is ``data/*`` longer than
``episode_ends[-1]`` (plus a trailing ``0`` entry in ``episode_ends`` when it was killed between
growing ``episode_ends`` and writing the new end). Readers are strict: any ``data/<key>`` whose
length differs from ``episode_ends[-1]`` is an error. ``EpisodeStoreWriter(path, resume=True)``
validates the whole store before it writes anything: it drops exactly that partial tail, and only
on a store this project wrote (the ``writer``/``generator`` attribute), saying what it drops;
anything else (ends beyond the data, non-monotonic ends, a foreign store) is refused and the store
is left untouched. A repair that deletes complete-looking data is opt-in
(``repair="truncate"``, ``equiform data repair PATH --truncate``) and also only for our stores.

Silent zeros. A missing chunk file reads as the fill value (0). :meth:`ZarrEpisodeStore.check_chunks`
finds missing chunk files from the directory listing (no decoding); the writer writes every chunk,
also all-zero ones (``write_empty_chunks``), so on its stores a missing file is always damage.
"""

from __future__ import annotations

import itertools
import logging
import os
import zipfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from equiform.errors import (
    DatasetError,
    DatasetKeyError,
    DatasetNotFoundError,
)

EPISODE_ENDS_KEY = "meta/episode_ends"
CREATE_HINT = (
    "point --data.path at a DP/DP3-layout zarr store (data/<key>, meta/episode_ends; e.g. a MimicGen "
    "dataset exported by DP3), create one in simulation with `equiform data generate TASK --episodes N "
    "--out PATH.zarr` (or give the config a `data.recipe`, e.g. `{class_path: equiform.sim.SimulatedDemos, init_args: {task: TASK}}`), convert a MimicGen HDF5 file "
    "with `equiform data convert SRC.hdf5 OUT.zarr`, or write your own demonstrations with "
    "datamodules.EpisodeStoreWriter"
)
# Readers point here. Resuming is not destructive (it refuses anything but the partial tail of an
# interrupted write of ours); the destructive repair needs an explicit --truncate.
REPAIR_HINT = (
    "inspect the store with `equiform data info PATH`; if equiform wrote it and a write was interrupted, "
    "resuming (`equiform data generate ... --resume`, or EpisodeStoreWriter(path, resume=True)) drops only the "
    "partial episode, and `equiform data repair PATH` shows what a repair would remove before you add --truncate"
)
# Marks a store as written by EpisodeStoreWriter: only such stores may ever be repaired (truncated).
WRITER_ATTR = "writer"
WRITER_NAME = "equiform EpisodeStoreWriter"
_log = logging.getLogger("equiform.store")
# Read this many bytes (rounded to whole chunks) per block when streaming over a whole array.
_STREAM_BLOCK_BYTES = 16 * 2**20
BLOSC_CNAMES = ("zstd", "lz4", "lz4hc", "zlib", "blosclz")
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


def _storage_chunks(arr: zarr.Array) -> tuple[int, ...]:
    """The shape of one chunk *file*: the shard shape for a sharded (format 3) array, else the chunk shape."""
    shards = getattr(arr, "shards", None)
    return tuple(shards) if shards else tuple(arr.chunks)


def _chunk_files(array_dir: Path) -> set[str] | None:
    """Relative paths (``/``-separated) of every file under an array's directory; ``None`` when the
    array is not a directory on the local filesystem (then chunks cannot be listed)."""
    if not array_dir.is_dir():
        return None
    files: set[str] = set()
    for root, _, names in os.walk(array_dir):
        rel = Path(root).relative_to(array_dir)
        files.update((rel / name).as_posix() for name in names)
    return files


@dataclass(frozen=True)
class MissingChunks:
    """Chunk files of one array that do not exist, and the global rows that therefore read as the
    fill value. ``files`` are relative to the array directory (``1.0.0`` for format 2, ``c/1/0/0``
    for format 3); ``rows`` are merged ``[start, stop)`` ranges."""

    key: str
    files: tuple[str, ...]
    rows: tuple[tuple[int, int], ...]

    @property
    def num_rows(self) -> int:
        return sum(hi - lo for lo, hi in self.rows)


def _missing_chunks(key: str, arr: zarr.Array, array_dir: Path, ranges: Sequence[tuple[int, int]]) -> MissingChunks | None:
    """Which chunk files covering rows ``ranges`` (along axis 0) are missing, from a directory listing.

    Only rows below ``shape[0]`` are considered: an array grown by ``resize`` never had chunks
    beyond its shape, and every row below it was written by the writer.
    """
    shape = tuple(arr.shape)
    if not shape or any(d == 0 for d in shape):
        return None
    present = _chunk_files(array_dir)
    if present is None:
        return None
    chunks = _storage_chunks(arr)
    rows_per_chunk = chunks[0]
    # every row spans all chunks along the other axes
    other = [range(-(-shape[d] // chunks[d])) for d in range(1, len(shape))]
    files: dict[str, None] = {}
    rows: list[tuple[int, int]] = []
    for lo, hi in merge_ranges([(max(0, lo), min(hi, shape[0])) for lo, hi in ranges]):
        for c in range(lo // rows_per_chunk, (hi - 1) // rows_per_chunk + 1):
            for rest in itertools.product(*other):
                name = arr.metadata.encode_chunk_key((c, *rest))
                if name not in present:
                    files[name] = None
                    rows.append((max(lo, c * rows_per_chunk), min(hi, (c + 1) * rows_per_chunk)))
    if not files:
        return None
    return MissingChunks(key, tuple(files), tuple(merge_ranges(rows)))


def _rows_text(rows: Sequence[tuple[int, int]], limit: int = 4) -> str:
    text = ", ".join(f"[{lo}, {hi})" for lo, hi in rows[:limit])
    return text + (f" and {len(rows) - limit} more ranges" if len(rows) > limit else "")


def _episodes_text(ends: np.ndarray, rows: Sequence[tuple[int, int]]) -> str:
    """The episodes (by index) that rows ``[lo, hi)`` fall in, as ``3`` / ``3-5`` / ``1, 4-6``."""
    eps = sorted({int(e) for lo, hi in rows for e in range(
        int(np.searchsorted(ends, lo, side="right")), int(np.searchsorted(ends, hi - 1, side="right")) + 1)})
    spans: list[str] = []
    for _, group in itertools.groupby(enumerate(eps), key=lambda t: t[1] - t[0]):
        run = [e for _, e in group]
        spans.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
    return ", ".join(spans[:6]) + (" ..." if len(spans) > 6 else "")


# What zarr/numcodecs raise for a chunk file it cannot decode (Blosc: RuntimeError "error during
# blosc decompression"; a raw chunk of the wrong size: ValueError) or cannot read (OSError).
_DECODE_ERRORS = (RuntimeError, ValueError, TypeError, OSError)


def _decode_error(
    path: Path, name: str, arr: zarr.Array, row_chunks: Iterable[int], ends: np.ndarray | None, err: Exception
) -> DatasetError:
    """The error for a failed read of ``name`` (``data/<key>``): re-reads the candidate chunks one
    file at a time to name the first one that does not decode, its rows and episodes."""
    shape = tuple(arr.shape)
    chunks = _storage_chunks(arr)
    other = [range(-(-shape[d] // chunks[d])) for d in range(1, len(shape))]
    for c in sorted(set(int(c) for c in row_chunks)):
        for rest in itertools.product(*other):
            coords = (c, *rest)
            sel = tuple(slice(i * n, min((i + 1) * n, dim)) for i, n, dim in zip(coords, chunks, shape))
            try:
                arr[sel]
            except _DECODE_ERRORS as chunk_err:
                rows = [(sel[0].start, sel[0].stop)]
                where = f"global rows {_rows_text(rows)}"
                if ends is not None and ends.size and rows[0][0] < int(ends[-1]):
                    where += f", episode(s) {_episodes_text(ends, rows)}"
                return DatasetError(
                    f"{str(path)!r}: cannot decode chunk file '{name}/{arr.metadata.encode_chunk_key(coords)}' "
                    f"({where}): {type(chunk_err).__name__}: {chunk_err}; the file is corrupt (truncated or "
                    "overwritten): restore it from a backup or regenerate the store"
                )
    return DatasetError(f"{str(path)!r}: reading '{name}' failed: {type(err).__name__}: {err}")


def _read_guarded(
    path: Path, name: str, arr: zarr.Array, read: Any, row_chunks: Iterable[int], ends: np.ndarray | None
) -> np.ndarray:
    """``read()`` (a zarr selection), with a decode failure turned into a :class:`DatasetError`
    that names the chunk file and rows (see :func:`_decode_error`)."""
    try:
        return np.asarray(read())
    except _DECODE_ERRORS as err:
        if isinstance(err, DatasetError):
            raise
        raise _decode_error(path, name, arr, row_chunks, ends, err) from err


def read_episode_ends(root: zarr.Group, path: Path) -> tuple[np.ndarray, np.dtype, MissingChunks | None]:
    """``meta/episode_ends`` as stored ``(E,)``, its dtype, and its missing chunk files.

    A missing chunk that holds only the last entry is what an append interrupted between growing
    ``episode_ends`` and writing the new end leaves (that entry reads 0): not reported as missing.
    """
    arr = root[EPISODE_ENDS_KEY]
    n = int(arr.shape[0]) if arr.ndim else 0
    rows_per_chunk = _storage_chunks(arr)[0] if arr.ndim else 1
    values = _read_guarded(path, EPISODE_ENDS_KEY, arr, lambda: arr[...], range(-(-n // rows_per_chunk)), None)
    missing = _missing_chunks(EPISODE_ENDS_KEY, arr, path / EPISODE_ENDS_KEY, [(0, n)]) if arr.ndim == 1 else None
    if missing is not None and missing.rows == ((n - 1, n),):
        missing = None
    return values, np.dtype(arr.dtype), missing


def missing_ends_error(path: Path, missing: MissingChunks) -> DatasetError:
    return DatasetError(
        f"{str(path)!r}: the chunk file(s) {[f'{EPISODE_ENDS_KEY}/{f}' for f in missing.files]} of {EPISODE_ENDS_KEY} "
        f"are missing, so its entries {_rows_text(missing.rows)} read as the fill value 0 instead of episode ends; "
        "restore the file(s) from a backup (without them the rows cannot be split into episodes)"
    )


def open_group(path: Path, mode: str) -> zarr.Group:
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
        raise DatasetError(f"{str(path)!r} exists but is not a zarr group ({err}); {CREATE_HINT}") from err


def _validate_episode_ends(ends: np.ndarray, dtype: np.dtype, path: Path) -> np.ndarray:
    where = f"{str(path)!r}: {EPISODE_ENDS_KEY}"
    if ends.ndim != 1:
        raise DatasetError(f"{where} must be 1-D (one cumulative end per episode); got shape {ends.shape}")
    if not np.issubdtype(dtype, np.integer):
        raise DatasetError(f"{where} must hold integers; got dtype {dtype}")
    if ends.size == 0:
        raise DatasetError(f"{where} is empty: the store holds no complete episode")
    if ends[0] <= 0:
        raise DatasetError(f"{where}[0] must be > 0 (the end of the first episode); got {int(ends[0])}")
    steps = np.diff(ends)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise DatasetError(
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
        ends, ends_dtype, missing_ends = read_episode_ends(root, self._path)
        if missing_ends is not None:
            raise missing_ends_error(self._path, missing_ends)
        self._episode_ends = _validate_episode_ends(ends, ends_dtype, self._path)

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
                raise DatasetError(
                    f"{str(self._path)!r}: 'data/{key}' has {length} steps but {EPISODE_ENDS_KEY}[-1] = "
                    f"{num_steps}; every data array must hold exactly episode_ends[-1] steps ({REPAIR_HINT})"
                )
            self._meta[key] = (tuple(arr.shape), np.dtype(arr.dtype), tuple(arr.chunks))

    # -- per-process handles ------------------------------------------------------------------
    def _root(self) -> zarr.Group:
        pid = os.getpid()
        if self._group is None or self._pid != pid:
            # A handle opened in another process (before fork / in the parent) is not reused.
            self._group = open_group(self._path, mode="r")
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

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of ``data/<key>``: ``(stop - start, ...)`` (one contiguous read)."""
        self._check_key(key)
        if not 0 <= start <= stop <= self.num_steps:
            raise IndexError(
                f"{str(self._path)!r}: rows [{start}, {stop}) of 'data/{key}' out of range [0, {self.num_steps}]"
            )
        arr = self._array(key)
        rows_per_chunk = _storage_chunks(arr)[0]
        chunk_ids = range(start // rows_per_chunk, -(-stop // rows_per_chunk))
        return _read_guarded(self._path, f"data/{key}", arr, lambda: arr[start:stop], chunk_ids, self._episode_ends)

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
        arr = self._array(key)
        chunk_ids = np.unique(rows // _storage_chunks(arr)[0])
        return _read_guarded(self._path, f"data/{key}", arr, lambda: arr.oindex[rows], chunk_ids, self._episode_ends)

    def missing_chunks(
        self, keys: Sequence[str] | None = None, episodes: Sequence[int] | None = None
    ) -> dict[str, MissingChunks]:
        """Per key, the chunk files that do not exist among those holding the given episodes' rows.

        Cheap: one directory listing per key, nothing is decoded. Rows of a missing chunk read as
        the fill value (zeros), which is never what was written by :class:`EpisodeStoreWriter`
        (it writes all-zero chunks too).

        Args:
            keys: keys to check (default: all keys this store was opened with).
            episodes: episode indices whose rows to check (default: all).
        """
        if episodes is None:
            ranges = [(0, self.num_steps)]
        else:
            ranges = merge_ranges([self.episode_range(int(e)) for e in episodes])
        found: dict[str, MissingChunks] = {}
        for key in self._keys if keys is None else keys:
            self._check_key(key)
            missing = _missing_chunks(key, self._array(key), self._path / "data" / key, ranges)
            if missing is not None:
                found[key] = missing
        return found

    def missing_chunks_text(self, missing: MissingChunks) -> str:
        """One line: the key, how many files (a few named), the rows and the episodes."""
        names = ", ".join(repr(f"data/{missing.key}/{f}") for f in missing.files[:3])
        more = f" and {len(missing.files) - 3} more" if len(missing.files) > 3 else ""
        return (
            f"'data/{missing.key}' is missing {len(missing.files)} chunk file(s) ({names}{more}): global rows "
            f"{_rows_text(missing.rows)} ({missing.num_rows} rows, episode(s) {_episodes_text(self._episode_ends, missing.rows)}) "
            "read as the fill value 0 instead of data"
        )

    def check_chunks(self, keys: Sequence[str] | None = None, episodes: Sequence[int] | None = None) -> None:
        """Raise :class:`DatasetError` if chunk files of ``keys`` holding ``episodes``' rows are
        missing (see :meth:`missing_chunks`), naming every such key, its rows and episodes."""
        missing = self.missing_chunks(keys, episodes)
        if missing:
            lines = "; ".join(self.missing_chunks_text(m) for m in missing.values())
            raise DatasetError(
                f"{str(self._path)!r}: {lines}. Restore the files from a backup or regenerate the store "
                "(or drop the affected episodes, e.g. with a smaller n_demo if they are the last ones)"
            )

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
    store: Any, keys: Sequence[str], episodes: Sequence[int] | None = None
) -> None:
    """See :meth:`ZarrEpisodeStore.check_finite` (shared by it and :class:`~datamodules.memory_store.InMemoryEpisodeStore`)."""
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
