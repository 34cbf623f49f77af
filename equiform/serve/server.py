"""``equiform serve``: one process holds one policy and answers observation histories with action chunks.

Each connection is a session with its own sampler state: ``reset(seed, episode)`` seeds it as
in-process evaluation does (:class:`equiform.evaluation.evaluate.CheckpointPolicy`), so a served
rollout and an in-process one draw the same noise. Inference runs one request at a time on one
inference thread, with a stated torch thread count (matmul results depend on it in their last
bits); the connections' threads only read, validate and answer, so the memory the allocator holds
for inference does not grow with the number of clients. Every request is validated
(:mod:`equiform.serve.protocol`: version, size, arrays; here: token, keys, dtypes, shapes, finite
values); a refused request gets a one-line error reply and the server goes on serving.
"""

from __future__ import annotations

import dataclasses
import hmac
import json
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from equiform.errors import EquiFormError, MissingExtraError, one_line
from equiform.model.processor import example_observation
from equiform.rng import episode_generator_seed
from equiform.runtime import inference_threads
from equiform.serve.protocol import MAX_MESSAGE_BYTES, ProtocolError, pack, unpack

try:  # the optional `serve` extra
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.server import Server, ServerConnection, serve
except ImportError as err:
    raise MissingExtraError("serve", err.name, "equiform.serve (the policy server and its client)") from err


log = logging.getLogger("equiform.serve")
FLOAT_DTYPES = ("float16", "float32", "float64")


@dataclass
class Session:
    """One connection's episode: its sampler."""

    generator: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(episode_generator_seed(0, 0)))
    requests: int = 0


class PolicyServer:
    """Answers protocol messages for ``policy`` (any :class:`~equiform.model.policy.EquiFormPolicy`).

    Args:
        policy: the policy, in eval mode.
        name: what it was loaded from (reported by ``info``).
        metrics: the zoo entry's ``metrics.json`` (reported by ``info``), if any.
        token: when set, every request must carry it (compared in constant time).
        threads: torch threads for inference.
        max_message_bytes: larger messages are refused.
    """

    def __init__(self, policy: Any, name: str = "policy", metrics: Mapping[str, Any] | None = None, token: str | None = None,
                 threads: int = 1, max_message_bytes: int = MAX_MESSAGE_BYTES) -> None:
        self.policy = policy.eval()
        self.name, self.metrics, self.token, self.threads = name, dict(metrics or {}), token, int(threads)
        self.max_message_bytes = int(max_message_bytes)
        self.keys = tuple(policy.schema.observation_keys())
        self._inference = ThreadPoolExecutor(max_workers=1, thread_name_prefix="equiform-inference")
        self._server: Server | None = None

    # -- one message ------------------------------------------------------------------------------
    def handle(self, session: Session, data: bytes | str) -> bytes:
        """A request → its reply (never raises for a bad request)."""
        request_id = None
        try:
            message = unpack(data, self.max_message_bytes)
            request_id = message.get("id")
            if self.token is not None and not hmac.compare_digest(str(message.get("token", "")), self.token):
                raise ProtocolError("missing or wrong token")
            kind = message.get("type")
            if kind == "reset":
                reply = self._reset(session, message)
            elif kind == "act":
                reply = self._act(session, message)
            elif kind == "info":
                reply = self.info()
            else:
                raise ProtocolError(f"unknown request type {kind!r} (expected reset, act or info)")
            return pack({"id": request_id, "ok": True, **reply})
        except EquiFormError as err:
            log.info("refused a request: %s", one_line(str(err)))
            return pack({"id": request_id, "ok": False, "error": one_line(str(err))})
        except Exception as err:  # a bug must not take the server down; the reply says it was ours
            log.exception("internal error")
            return pack({"id": request_id, "ok": False, "error": f"internal server error ({type(err).__name__}: {one_line(str(err))})"})

    def _reset(self, session: Session, message: Mapping[str, Any]) -> dict[str, Any]:
        seed, episode = message.get("seed", 0), message.get("episode", 0)
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (seed, episode)):
            raise ProtocolError(f"reset: seed and episode must be non-negative integers, got {seed!r}, {episode!r}")
        session.generator.manual_seed(episode_generator_seed(seed, episode))
        return {"seed": seed, "episode": episode}

    def _act(self, session: Session, message: Mapping[str, Any]) -> dict[str, Any]:
        obs = message.get("obs")
        if not isinstance(obs, dict):
            raise ProtocolError("act: 'obs' must be a map of observation key -> array")
        missing, extra = sorted(set(self.keys) - set(obs)), sorted(set(obs) - set(self.keys))
        if missing or extra:
            raise ProtocolError(f"act: the policy reads {list(self.keys)}; missing {missing}, unexpected {extra}")
        n = int(self.policy.n_obs_steps)
        for key in self.keys:
            v = obs[key]
            if not isinstance(v, np.ndarray):
                raise ProtocolError(f"act: obs[{key!r}] must be an array, got {type(v).__name__}")
            if v.dtype.name not in FLOAT_DTYPES:
                raise ProtocolError(f"act: obs[{key!r}] must be float16/32/64, got {v.dtype}")
            if v.ndim < 1 or v.shape[0] != n:
                raise ProtocolError(f"act: obs[{key!r}] must hold the last {n} observation steps on its first axis, got shape {v.shape}")
            if not np.isfinite(v).all():
                raise ProtocolError(f"act: obs[{key!r}] holds {int((~np.isfinite(v)).sum())} non-finite values")
        action, latency = self._predict({k: np.array(obs[k], dtype=np.float32) for k in self.keys}, session.generator)
        action = np.asarray(action, dtype=np.float64)
        if not np.isfinite(action).all():  # never a NaN action
            raise ProtocolError("act: the policy produced non-finite actions for this observation; refusing to send them")
        session.requests += 1
        log.info("act: %.1f ms (session request %d)", latency, session.requests)
        return {"action": action, "latency_ms": round(latency, 3)}

    def info(self) -> dict[str, Any]:
        """What the policy is: its name, keys, window, action convention, config and card metrics."""
        hp = {k: v for k, v in dict(self.policy.hparams).items() if not k.startswith("_")}
        return {
            "name": self.name,
            "observation_keys": list(self.keys),
            "n_obs_steps": int(self.policy.n_obs_steps),
            "n_action_steps": int(self.policy.n_action_steps),
            "action_rot_encoding": str(self.policy.schema.action_rot_encoding),
            "schema": json.loads(json.dumps(dataclasses.asdict(self.policy.schema), default=str)),
            "config": json.loads(json.dumps(hp, default=str)),
            "metrics": self.metrics,
            "observed_cloud": getattr(self.policy, "observed_cloud", None),
            "threads": self.threads,
        }

    def warm_up(self) -> float:
        """One inference on a synthetic observation of the policy's shapes
        (:func:`~equiform.model.processor.example_observation`; the recorded point count, else the
        simulator stores' 1,024 or the denoiser's if larger), so that the first robot request does
        not pay for loading compiled kernels and allocating buffers; returns its milliseconds.
        Sessions' samplers are untouched."""
        recorded = (getattr(self.policy, "observed_cloud", None) or {}).get("num_points")
        num_points = int(recorded or max(self.policy.required_points() or 1, 1024))
        obs = example_observation(self.policy.schema, int(self.policy.n_obs_steps), num_points)
        _, ms = self._predict(obs, torch.Generator().manual_seed(0))
        log.info("warm-up: %.0f ms (%d points)", ms, num_points)
        return ms

    def _predict(self, obs: dict[str, np.ndarray], generator: torch.Generator) -> tuple[np.ndarray, float]:
        """``predict_action`` on the inference thread; the chunk and its milliseconds."""

        def run() -> tuple[np.ndarray, float]:
            start = time.perf_counter()
            with inference_threads(self.threads):
                action = self.policy.predict_action(obs, generator=generator)
            return action, (time.perf_counter() - start) * 1e3

        return self._inference.submit(run).result()

    # -- the network ------------------------------------------------------------------------------
    def _connection(self, ws: ServerConnection) -> None:
        session = Session()
        try:
            for data in ws:
                ws.send(self.handle(session, data))
        except ConnectionClosed:
            pass  # a client that went away (killed mid-request, or an oversized message): the next one is served

    def listen(self, host: str = "127.0.0.1", port: int = 8765) -> Server:
        """Bind ``host:port`` (localhost unless told otherwise; ``port=0`` picks a free one); serve with
        the returned server's ``serve_forever()``."""
        self._server = serve(self._connection, host, port, max_size=self.max_message_bytes, compression=None)
        return self._server

    def start(self, host: str = "127.0.0.1", port: int = 8765) -> Server:
        """:meth:`listen`, then serve in a background thread."""
        server = self.listen(host, port)
        threading.Thread(target=server.serve_forever, name="equiform-serve", daemon=True).start()
        return server

    @property
    def port(self) -> int:
        assert self._server is not None, "listen() or start() first"
        return int(self._server.socket.getsockname()[1])

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server = None
