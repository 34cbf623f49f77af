"""Fixed-length windows over episodes, with diffusion_policy's padding semantics.

A window has ``horizon`` frames and starts at episode-relative step ``s`` with
``-pad_before <= s <= L - horizon + pad_after`` where ``pad_before = n_obs_steps - 1`` and
``pad_after = n_action_steps - 1``. So an episode of length ``L`` gives
``max(0, L + pad_before + pad_after - horizon + 1)`` windows (``L - 7`` for the defaults 16/2/8);
episodes too short for one window give none, as in diffusion_policy. Frames before the episode
repeat its first frame, frames after it repeat its last frame.

Observation keys return only the window's first ``n_obs_steps`` frames (the policy never looks at
later observations), action keys all ``horizon`` frames; each is one contiguous read.
"""

from __future__ import annotations

import random
import signal
from collections.abc import Callable, Iterator, Sequence, Sized
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from equiform.model.processor import Window


class EpisodeReader(Protocol):
    """What a sampler needs from a store (``ZarrEpisodeStore`` or ``InMemoryEpisodeStore``)."""

    @property
    def episode_ends(self) -> np.ndarray: ...

    def read(self, key: str, start: int, stop: int) -> np.ndarray: ...


@dataclass(frozen=True)
class WindowRows:
    """One window's rows. ``start``/``stop`` are global store rows actually read (clipped to the
    episode); ``pad_front``/``pad_back`` frames are filled by repeating the first/last row read."""

    episode: int
    offset: int  # episode-relative step of the window's first frame (may be negative)
    start: int
    stop: int
    pad_front: int
    pad_back: int


class SequenceSampler:
    """Windows of ``horizon`` frames over the episodes selected by ``episode_mask``.

    Args:
        episode_ends: ``(E,)`` cumulative exclusive episode ends.
        window: horizon ``H`` (frames per window, the action sequence), ``n_obs_steps`` (``To``,
            the first ``To`` frames are observations) and ``n_action_steps`` (sets the end padding).
        episode_mask: ``(E,)`` bool, which episodes give windows (default: all).
    """

    def __init__(
        self,
        episode_ends: np.ndarray | Sequence[int],
        window: Window = Window(),
        episode_mask: np.ndarray | Sequence[bool] | None = None,
    ) -> None:
        ends = np.asarray(episode_ends, dtype=np.int64)
        if ends.ndim != 1 or ends.size == 0:
            raise ValueError(f"episode_ends must be a non-empty 1-D array; got shape {ends.shape}")
        horizon, n_obs_steps, n_action_steps = window.horizon, window.n_obs_steps, window.n_action_steps
        if episode_mask is None:
            mask = np.ones(ends.shape, dtype=bool)
        else:
            mask = np.asarray(episode_mask, dtype=bool)
            if mask.shape != ends.shape:
                raise ValueError(f"episode_mask has shape {mask.shape}; expected one flag per episode {ends.shape}")
        self.horizon = horizon
        self.n_obs_steps = n_obs_steps
        self.n_action_steps = n_action_steps
        self.pad_before = n_obs_steps - 1
        self.pad_after = n_action_steps - 1
        self.episode_ends = ends
        self.episode_starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        self.episode_mask = mask

        lengths = ends - self.episode_starts
        per_episode = np.maximum(0, lengths + self.pad_before + self.pad_after - horizon + 1)
        per_episode = np.where(mask, per_episode, 0)
        # (num_windows, 2): [episode, episode-relative start step]
        episodes = np.repeat(np.arange(ends.size, dtype=np.int64), per_episode)
        first = np.repeat(np.cumsum(per_episode) - per_episode, per_episode)
        offsets = np.arange(episodes.size, dtype=np.int64) - first - self.pad_before
        self._index = np.stack([episodes, offsets], axis=1)
        self.windows_per_episode = per_episode

    def __len__(self) -> int:
        return int(self._index.shape[0])

    def _rows(self, i: int, length: int) -> WindowRows:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        episode, offset = (int(v) for v in self._index[i])
        ep_start = int(self.episode_starts[episode])
        ep_len = int(self.episode_ends[episode]) - ep_start
        lo = max(offset, 0)
        hi = min(offset + length, ep_len)
        return WindowRows(
            episode=episode,
            offset=offset,
            start=ep_start + lo,
            stop=ep_start + hi,
            pad_front=lo - offset,
            pad_back=offset + length - hi,
        )

    def window(self, i: int) -> WindowRows:
        """The full ``horizon``-frame window ``i``."""
        return self._rows(i, self.horizon)

    def obs_window(self, i: int) -> WindowRows:
        """The first ``n_obs_steps`` frames of window ``i``."""
        return self._rows(i, self.n_obs_steps)

    def episode(self, i: int) -> int:
        return int(self._index[i, 0])

    def sample(
        self, store: EpisodeReader, i: int, obs_keys: Sequence[str], action_keys: Sequence[str]
    ) -> dict[str, np.ndarray]:
        """Read window ``i``: obs keys ``(n_obs_steps, ...)``, action keys ``(horizon, ...)``."""
        overlap = set(obs_keys) & set(action_keys)
        if overlap:
            raise ValueError(f"keys {sorted(overlap)} are both observation and action keys; a window holds each once")
        out: dict[str, np.ndarray] = {}
        obs = self.obs_window(i)
        for key in obs_keys:
            out[key] = _padded(store.read(key, obs.start, obs.stop), obs)
        full = self.window(i)
        for key in action_keys:
            out[key] = _padded(store.read(key, full.start, full.stop), full)
        return out


def _padded(rows: np.ndarray, w: WindowRows) -> np.ndarray:
    """Repeat the first/last row to fill the frames outside the episode."""
    if w.pad_front == 0 and w.pad_back == 0:
        return rows
    parts = [np.repeat(rows[:1], w.pad_front, axis=0), rows, np.repeat(rows[-1:], w.pad_back, axis=0)]
    return np.concatenate(parts, axis=0)


# ------------------------------------------------------------------ resumable shuffling
class ResumableShuffleSampler(DistributedSampler):
    """Shuffled window indices whose order is a pure function of ``(seed, epoch)`` and that can
    start mid-epoch, so a resumed run sees exactly the batches an uninterrupted run would.

    A ``DistributedSampler`` (one replica unless ``torch.distributed`` is initialized), so Lightning
    keeps it under DDP instead of wrapping it; each rank gets its strided share of one permutation.
    ``skip(epoch, n)`` makes the next iteration over ``epoch`` leave out its first ``n`` indices
    (those of the batches already trained on); ``len()`` stays the full epoch so Lightning's batch
    counting within the epoch is unchanged.
    """

    def __init__(self, dataset: Sized, seed: int, shuffle: bool = True) -> None:
        dist = torch.distributed.is_available() and torch.distributed.is_initialized()
        replicas = torch.distributed.get_world_size() if dist else 1
        rank = torch.distributed.get_rank() if dist else 0
        super().__init__(dataset, num_replicas=replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self._skip_epoch = -1
        self._skip = 0

    def skip(self, epoch: int, n: int) -> None:
        self.set_epoch(epoch)
        self._skip_epoch, self._skip = epoch, n

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())  # permutation of (seed + epoch), this rank's share
        skip = self._skip if self._skip_epoch == self.epoch else 0
        self._skip_epoch, self._skip = -1, 0  # only the first iteration after a resume is partial
        return iter(indices[skip:])


class ResumableDataLoader(DataLoader):
    """``DataLoader`` over a :class:`ResumableShuffleSampler` with Lightning's ``state_dict`` /
    ``load_state_dict`` protocol (Lightning stores it in the checkpoint and loads it before the
    first ``iter()`` of a resumed fit).

    ``progress()`` returns the batches of the current epoch whose training step has finished
    (``trainer.fit_loop.epoch_loop.batch_progress.current.processed``). That, not the batches this
    loader handed out, is the resume point: Lightning prefetches one batch ahead.

    Its ``generator`` is re-seeded from ``(seed, epoch, rank)`` at every ``iter()``, so worker seeds
    are deterministic and creating an iterator never draws from the global torch RNG (which the
    checkpoint restores and the training noise uses).
    """

    def __init__(self, dataset: Dataset, sampler: ResumableShuffleSampler, progress: Callable[[], int] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(dataset, sampler=sampler, generator=torch.Generator(), worker_init_fn=seed_worker, **kwargs)
        self.progress = progress

    def __iter__(self):  # type: ignore[override]
        s = self.sampler
        assert isinstance(s, ResumableShuffleSampler) and self.generator is not None
        self.generator.manual_seed(((s.seed * 1_000_003 + s.epoch) * 1009 + s.rank) % 2**63)
        return super().__iter__()

    def state_dict(self) -> dict[str, int]:
        s = self.sampler
        assert isinstance(s, ResumableShuffleSampler)
        done = self.progress() if self.progress is not None else 0
        return {"seed": int(s.seed), "epoch": int(s.epoch), "batches_done": int(done), "batch_size": int(self.batch_size or 1)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        s = self.sampler
        assert isinstance(s, ResumableShuffleSampler)
        s.seed = int(state["seed"])  # the run's shuffle order, even if the seed flag changed
        epoch, done = int(state["epoch"]), int(state["batches_done"])
        if done >= len(self):  # saved at the end of an epoch: the next one starts from its beginning
            epoch, done = epoch + 1, 0
        s.skip(epoch, done * int(state["batch_size"]))


def seed_worker(worker_id: int) -> None:
    """A DataLoader worker's start: leave SIGTERM / SIGINT to the main process, and seed numpy and
    ``random`` from the worker's torch seed (``base_seed + id``).

    A scheduler's SIGTERM (SLURM's ``scancel``, Kubernetes) and a terminal's Ctrl+C go to every
    process of the job, workers included. A worker that died of it would crash the main process
    ("DataLoader worker ... is killed by signal") before it saves its preemption checkpoint; ignored
    here, the main process finishes its step, saves and exits, and the workers exit with it.
    """
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)
