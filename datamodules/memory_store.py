"""An episode store held in memory (``data.in_memory``): the arrays of a :class:`~datamodules.store.ZarrEpisodeStore` read once."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from datamodules.store import ZarrEpisodeStore, check_finite, chunk_blocks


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
