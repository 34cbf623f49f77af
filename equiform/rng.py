"""The global RNG states (torch CPU and CUDA, numpy, python) as tensors and plain numbers, so a
checkpoint that stores them stays loadable with ``torch.load(weights_only=True)``; a resumed fit
restores them before its first step (:meth:`equiform.model.policy.EquiFormPolicy.on_load_checkpoint`)."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def capture_rng_state() -> dict[str, Any]:
    """torch (CPU, and CUDA when initialized), numpy and python global RNG states.

    Only tensors, ints, floats and ``None`` (``torch.load(weights_only=True)`` loads it).
    """
    np_kind, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else []
    return {
        "torch": torch.get_rng_state(),
        "cuda": list(cuda),
        "numpy": {
            "kind": str(np_kind),
            "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),  # uint32 values
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "cached_gaussian": float(np_gauss),
        },
        "python": {"version": int(py_version), "internal": torch.tensor(py_internal, dtype=torch.int64),
                   "gauss_next": py_gauss},
    }


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`; CUDA states are restored when the device count matches."""
    torch.set_rng_state(state["torch"].cpu())
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["kind"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["internal"].tolist()), p["gauss_next"]))


def episode_generator_seed(seed: int, episode: int) -> int:
    """The sampler seed of episode ``episode`` of a run seeded ``seed``: in-process evaluation and
    ``equiform serve`` draw an episode's sampling noise from ``(seed, episode)`` only."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])
