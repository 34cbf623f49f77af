"""A policy client for a robot's control loop: blocking :meth:`PolicyClient.act`, and
:meth:`PolicyClient.act_async`, which asks for the next chunk while the current one executes.

Overlapping chunks: requests are answered in order, one at a time. A robot that calls
``act_async`` with its newest observation history while it executes the current chunk switches to
the new chunk at its first step as soon as it arrives and drops what was left of the old one
(the newest chunk wins); it never blends two chunks, so every executed step is one the policy
predicted for an observation it saw.

A server that goes away is :class:`ServerUnavailable` (one line naming the URL); the next request
reconnects, so a client recovers when the server is back.
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from typing import Any

import numpy as np

from equiform.errors import EquiFormError, MissingExtraError
from equiform.serve.protocol import MAX_MESSAGE_BYTES, pack, unpack

try:  # the optional `serve` extra
    from websockets.exceptions import ConnectionClosed, WebSocketException
    from websockets.sync.client import ClientConnection, connect
except ImportError as err:
    raise MissingExtraError("serve", err.name, "equiform.serve (the policy server and its client)") from err



class ServerUnavailable(EquiFormError, ConnectionError):
    """The policy server cannot be reached (or went away during a request)."""


class RequestRefused(EquiFormError):
    """The server answered a request with an error (its one-line reason)."""


class PolicyClient:
    """Talks to ``equiform serve`` at ``url`` (``ws://host:port``).

    Args:
        url: the server.
        token: the shared token, when the server requires one.
        timeout_s: connect and reply timeout.
    """

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 30.0, max_message_bytes: int = MAX_MESSAGE_BYTES) -> None:
        self.url, self.token, self.timeout_s, self.max_message_bytes = url, token, float(timeout_s), int(max_message_bytes)
        self._ws: ClientConnection | None = None
        self._stack = ExitStack()
        self._next_id = 0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="equiform-client")

    # -- requests ---------------------------------------------------------------------------------
    def request(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """Send one request and return its reply map (``RequestRefused`` for an error reply)."""
        self._next_id += 1
        payload = pack({**message, "id": self._next_id, **({"token": self.token} if self.token is not None else {})})
        try:
            ws = self._connection()
            ws.send(payload)
            reply = unpack(ws.recv(timeout=self.timeout_s), self.max_message_bytes)
        except (ConnectionClosed, WebSocketException, OSError, TimeoutError) as err:
            self.close()
            raise ServerUnavailable(f"policy server {self.url}: {type(err).__name__}: {err}".rstrip(": ")) from err
        if not reply.get("ok"):
            raise RequestRefused(f"policy server {self.url}: {reply.get('error', 'refused')}")
        return reply

    def reset(self, seed: int = 0, episode: int = 0) -> None:
        """Start an episode; the server's sampler is seeded from ``(seed, episode)``."""
        self.request({"type": "reset", "seed": int(seed), "episode": int(episode)})

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The executed steps of the next chunk for an observation history (per key ``(n_obs_steps, ...)``)."""
        return self.request({"type": "act", "obs": {k: np.asarray(v) for k, v in obs.items()}})["action"]

    def act_async(self, obs: Mapping[str, np.ndarray]) -> Future[np.ndarray]:
        """:meth:`act` in the client's request thread; the future holds the chunk (or the error)."""
        frozen = {k: np.array(v, copy=True) for k, v in obs.items()}  # the robot may overwrite its buffers
        return self._executor.submit(self.act, frozen)

    def info(self) -> dict[str, Any]:
        """The served policy: keys, window, action convention, config, card metrics."""
        reply = self.request({"type": "info"})
        return {k: v for k, v in reply.items() if k not in ("v", "id", "ok")}

    # -- connection -------------------------------------------------------------------------------
    def _connection(self) -> ClientConnection:
        if self._ws is None:
            # one connection for many requests: entered here and exited by close() (websockets' sync
            # client wants its connections used as context managers)
            self._stack = ExitStack()
            self._ws = self._stack.enter_context(connect(self.url, open_timeout=self.timeout_s,
                                                         max_size=self.max_message_bytes, compression=None))
        return self._ws

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._stack.close()
            except Exception:  # already gone
                pass
            self._ws = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
        self._executor.shutdown(wait=False)
