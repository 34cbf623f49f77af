"""Process-level settings that decide CPU speed: the allocator's handling of large tensors and the
thread count for batch-1 inference.

Neither is changed by ``import equiform``: the CLI applies :func:`configure_allocator` before it
trains (``equiform fit``), and :meth:`EquiFormPolicy.predict_action` uses :func:`inference_threads`.
A user's own training script calls :func:`configure_allocator` once at start-up.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import importlib.util
import logging
import os
import sys
from collections.abc import Iterator

import torch

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
_M_MMAP_MAX = -4
_ALLOCATOR_ENV = "EQUIFORM_ALLOCATOR"  # "default" leaves glibc's settings alone
_configured: bool | None = None


def configure_allocator() -> bool:
    """Keep freed large blocks in the heap instead of returning them to the kernel (glibc only).

    glibc serves every allocation above its mmap threshold (at most 32 MiB) with a fresh ``mmap``
    and ``munmap``s it on free, so each of a training step's large temporaries (the pair features of
    the aggregation encoder are ~80–300 MB at batch 32) is faulted in and zeroed page by page on
    every step: ~700,000 minor page faults per aggregation-encoder step at batch 32, ~20 % of its
    time on this 2-core CPU (``benchmarks/train_step.py``). With mmap disabled and the trim
    threshold at its maximum the heap keeps those pages, so later steps reuse them: peak RSS is
    the same, and RSS stays at that peak between steps.

    Set ``EQUIFORM_ALLOCATOR=default`` to leave the allocator alone. Returns whether the setting
    was applied (``False`` off Linux/glibc). Idempotent.
    """
    global _configured
    if _configured is not None:
        return _configured
    _configured = False
    if os.environ.get(_ALLOCATOR_ENV, "").lower() == "default" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    _configured = ok
    if ok:
        log.debug("glibc allocator: mmap disabled, trim threshold 2 GiB (%s=default to undo)", _ALLOCATOR_ENV)
    return ok


@functools.cache
def _cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 natively (AVX512-BF16 or AMX; Linux /proc/cpuinfo flags)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "").split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def fast_bf16(device: torch.device | str) -> bool:
    """Whether bf16 matmuls are faster than float32 ones on ``device``: a CUDA GPU with bf16
    support, or a CPU with AVX512-BF16/AMX (elsewhere bf16 is emulated and slower)."""
    kind = torch.device(device).type
    if kind == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return kind == "cpu" and _cpu_has_native_bf16()


@contextlib.contextmanager
def inference_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(threads)`` (``None``: unchanged), then restore."""
    if threads is None or threads == torch.get_num_threads():
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@functools.cache
def numba_installed() -> bool:
    """Whether numba can be imported: the one check behind every numba kernel (kNN, FPS, the stages').

    numba is a dependency, but each kernel's caller falls back to its pure-torch path without it.
    """
    return importlib.util.find_spec("numba") is not None


@contextlib.contextmanager
def numba_threads_like_torch() -> Iterator[None]:
    """Run a numba kernel on as many threads as torch uses, and keep torch's count afterwards.

    numba keeps its own thread pool, so it follows torch's setting (``set_num_threads(1)`` in
    batch-1 inference and evaluation workers). Its OpenMP threading layer shares libgomp with
    torch and starts its pool with ``NUMBA_NUM_THREADS`` (all cores), which also resets torch's
    thread count: a process that asked for one thread would then run every op on all cores (on a
    shared 2-core machine, ~7 ms per elementwise op instead of 0.03 ms), so it is restored.
    """
    import numba  # a dependency; imported here so that `import equiform` does not load it

    torch_threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(torch_threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo`` on Linux), else ``platform.processor()``."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()
