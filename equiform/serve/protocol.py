"""The wire format of ``equiform serve``: msgpack maps over websockets, arrays as raw bytes.

Why msgpack over websockets (as openpi serves its policies) rather than gRPC (LeRobot's choice):
one small dependency pair, no generated code to keep in step with a ``.proto``, and a robot
program in any language can speak it. Nothing received is ever unpickled: msgpack decodes only
maps, lists, numbers, strings and bytes, and an array is ``{"__ndarray__": 1, "dtype", "shape",
"data"}`` whose bytes are checked against its dtype and shape before ``np.frombuffer`` reads them
(into a writable array of its own).

Every message is a map with ``"v"`` (:data:`PROTOCOL_VERSION`) and ``"type"``; requests may carry
``"token"`` and ``"id"`` (echoed in the reply). Requests:

- ``{"type": "reset", "seed": S, "episode": E}``: a new episode; the sampler's noise comes from
  ``(S, E)`` exactly as in-process evaluation seeds it;
- ``{"type": "act", "obs": {key: array (n_obs_steps, ...)}}`` → ``{"ok": true, "action": array,
  "latency_ms": ...}``: the executed steps of the next chunk, in the training store's convention;
- ``{"type": "info"}`` → the policy's config, schema, window and, for a zoo entry, its card metrics.

Replies carry ``"ok"``; a refused request gets ``{"ok": false, "error": "<one line>"}``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from equiform.errors import MissingExtraError, UserInputError

try:  # the optional `serve` extra
    import msgpack
except ImportError as err:
    raise MissingExtraError("serve", err.name, "equiform.serve (the policy server and its client)") from err


PROTOCOL_VERSION = 1
#: The largest message either side accepts (a 2-step, 4-camera raw cloud of 1,024 points is ~50 kB).
MAX_MESSAGE_BYTES = 16 * 2**20
#: dtypes an array on the wire may have.
WIRE_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "bool")
_ARRAY = "__ndarray__"


class ProtocolError(UserInputError):
    """A message that is not a request of this protocol (the reply names what was wrong)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in WIRE_DTYPES:
            raise ProtocolError(f"arrays on the wire must have one of the dtypes {', '.join(WIRE_DTYPES)}, got {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {_ARRAY: 1, "dtype": arr.dtype.name, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _decode(obj: dict[str, Any]) -> Any:
    if obj.get(_ARRAY) != 1:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in WIRE_DTYPES:
        raise ProtocolError(f"array dtype must be one of {', '.join(WIRE_DTYPES)}, got {dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise ProtocolError(f"array shape must be a list of non-negative integers, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError("array data must be bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise ProtocolError(f"array of dtype {dtype} and shape {tuple(shape)} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # writable, owning its memory


def pack(message: Mapping[str, Any]) -> bytes:
    """A message map → bytes (arrays as raw bytes with dtype and shape)."""
    return msgpack.packb({"v": PROTOCOL_VERSION, **message}, default=_encode, use_bin_type=True)


def unpack(data: bytes | str, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Bytes → a message map of this protocol version.

    Raises:
        ProtocolError: text instead of bytes, an oversized or truncated message, not a map, an
            array whose bytes do not fit its dtype and shape, another protocol version.
    """
    if not isinstance(data, bytes):
        raise ProtocolError("messages are binary msgpack, got a text frame")
    if len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        message = msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True, ext_hook=_refuse_ext)
    except ProtocolError:
        raise
    except Exception as err:  # msgpack's ExtraData, FormatError, StackError, ValueError ... (truncated, not msgpack)
        raise ProtocolError(f"not a msgpack message ({type(err).__name__})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"a message must be a map, got {type(message).__name__}")
    if message.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {message.get('v')!r} is not supported (this server speaks {PROTOCOL_VERSION})")
    return message


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"msgpack extension types are not part of the protocol (got type {code})")
