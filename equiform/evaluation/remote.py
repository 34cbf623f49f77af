"""A rollout policy held by ``equiform serve`` (``equiform eval --server HOST:PORT``): the same
rollouts as in-process, through :class:`~equiform.serve.client.PolicyClient`. The server seeds its
sampler from ``(seed, episode)`` on every reset, as :class:`~equiform.evaluation.evaluate.CheckpointPolicy`
does, so a served rollout matches the in-process one at the same thread count."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from equiform.errors import UserInputError
from equiform.model.processor import action_from_raw
from equiform.model.schema import get_schema

TOKEN_ENV = "EQUIFORM_SERVE_TOKEN"


class RemotePolicy:
    """``reset(episode)`` / ``act(history)`` over the network.

    Args:
        address: ``HOST:PORT`` of the server.
        seed: the run's seed (the sampler of episode ``i`` is seeded from ``(seed, i)``).
        token: the server's shared token (default ``$EQUIFORM_SERVE_TOKEN``).
    """

    def __init__(self, address: str, seed: int = 0, token: str | None = None) -> None:
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise UserInputError(f"--server {address!r}: expected HOST:PORT (e.g. 127.0.0.1:8765)")
        # deferred: websockets is an optional dependency (the serve extra), needed only with --server
        from equiform.serve.client import PolicyClient

        self.address, self.seed = address, int(seed)
        self.client = PolicyClient(f"ws://{address}", token=token if token is not None else os.environ.get(TOKEN_ENV))
        info = self.client.info()
        self.name = str(info.get("name"))
        self.schema = get_schema(info["schema"])
        self.n_obs_steps = int(info["n_obs_steps"])

    def reset(self, episode: int = 0) -> None:
        self.client.reset(self.seed, episode)

    def act(self, history: dict[str, np.ndarray]) -> np.ndarray:
        """``history``: per key ``(To, ...)`` → ``(n_action_steps, D)`` float64 actions the simulator executes."""
        obs = {k: np.asarray(history[k], dtype=np.float32) for k in self.schema.observation_keys()}
        raw = self.client.act(obs)  # in the training store's convention, as predict_action returns it
        return action_from_raw(self.schema, raw, dtype=torch.float64).numpy()

    def __getstate__(self) -> dict[str, Any]:  # worker processes open their own connection
        raise TypeError("RemotePolicy is made in each worker (load_policy), not sent to it")
