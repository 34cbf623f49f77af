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

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from equiform.processor import Window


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


def _padded(rows: np.ndarray, w: Window) -> np.ndarray:
    """Repeat the first/last row to fill the frames outside the episode."""
    if w.pad_front == 0 and w.pad_back == 0:
        return rows
    parts = [np.repeat(rows[:1], w.pad_front, axis=0), rows, np.repeat(rows[-1:], w.pad_back, axis=0)]
    return np.concatenate(parts, axis=0)
