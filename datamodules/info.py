"""What is in an episode store (backs ``equiform data info PATH``)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from datamodules.store import ZarrEpisodeStore


def _codec_text(desc: dict[str, Any]) -> str:
    """``blosc/zstd/3/shuffle`` for Blosc, else ``id(key=value, ...)``."""
    if desc.get("id") == "blosc":
        return f"blosc/{desc.get('cname')}/{desc.get('clevel')}/{desc.get('shuffle')}"
    config = ", ".join(f"{k}={v}" for k, v in desc.items() if k not in ("id", "typesize", "blocksize"))
    return f"{desc['id']}({config})"


def _key_stats(store: ZarrEpisodeStore, key: str) -> dict[str, Any]:
    """Min/max over the finite values and the count of NaN/inf, streamed chunk by chunk."""
    dtype = store.dtype(key)
    if not (np.issubdtype(dtype, np.number) or np.issubdtype(dtype, np.bool_)):
        return {"min": None, "max": None, "nonfinite": 0}
    lo, hi, nonfinite = None, None, 0
    for _, block in store.iter_blocks(key):
        if np.issubdtype(dtype, np.inexact):
            finite = np.isfinite(block)
            if not finite.all():
                nonfinite += int(block.size - np.count_nonzero(finite))
                block = block[finite]
        if block.size == 0:
            continue
        b_lo, b_hi = block.min().item(), block.max().item()
        lo = b_lo if lo is None else min(lo, b_lo)
        hi = b_hi if hi is None else max(hi, b_hi)
    return {"min": lo, "max": hi, "nonfinite": nonfinite}


def store_info(path: str | os.PathLike[str], stats: bool = True) -> dict[str, Any]:
    """Describe a store.

    Returns:
        ``{"path", "zarr_format", "episodes", "steps", "episode_length": {"min", "mean", "max"},
        "keys": {key: {"shape", "dtype", "chunks", "compressor", "compressors", "nbytes",
        "stored_bytes", "min", "max", "nonfinite"}}}``. ``min``/``max`` are over finite values and
        ``nonfinite`` counts NaN/inf entries; they need a full (streamed) read, skipped with
        ``stats=False`` (then ``None``).
    """
    store = ZarrEpisodeStore(path)
    lengths = store.episode_lengths
    keys: dict[str, Any] = {}
    for key in store.keys:
        codecs = store.compressors(key)
        entry: dict[str, Any] = {
            "shape": store.shape(key),
            "dtype": str(store.dtype(key)),
            "chunks": store.chunks(key),
            "compressor": ", ".join(_codec_text(c) for c in codecs) or "none",
            "compressors": codecs,
            "nbytes": int(np.prod(store.shape(key), dtype=np.int64)) * store.dtype(key).itemsize,
            "stored_bytes": store.stored_bytes(key),
        }
        entry.update(_key_stats(store, key) if stats else {"min": None, "max": None, "nonfinite": None})
        keys[key] = entry
    return {
        "path": str(store.path),
        "zarr_format": store.zarr_format,
        "episodes": store.num_episodes,
        "steps": store.num_steps,
        "episode_length": {"min": int(lengths.min()), "mean": float(lengths.mean()), "max": int(lengths.max())},
        "keys": keys,
    }


def _num(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def _dims(shape: Any) -> str:
    return "x".join(str(d) for d in shape)


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def print_store_info(path: str | os.PathLike[str], console: Console | None = None, stats: bool = True) -> dict[str, Any]:
    """Print :func:`store_info` as rich tables; returns the info dict."""
    console = console or Console()
    info = store_info(path, stats=stats)
    ep = info["episode_length"]
    summary = Table(title=f"episode store {info['path']}", show_header=False)
    summary.add_column("field", style="bold")
    summary.add_column("value")
    summary.add_row("zarr format", str(info["zarr_format"]))
    summary.add_row("episodes", str(info["episodes"]))
    summary.add_row("steps", str(info["steps"]))
    summary.add_row("episode length", f"min {ep['min']}  mean {ep['mean']:.1f}  max {ep['max']}")

    entries = info["keys"]
    # Stores are usually compressed uniformly: then say it once instead of in a column.
    compressors = {k["compressor"] for k in entries.values()}
    shared = len(compressors) == 1
    if shared:
        summary.add_row("compressor", compressors.pop())
    # Likewise for DP3-style chunking (n steps x one whole step): one summary row.
    whole_step = {k["chunks"][0] for k in entries.values() if tuple(k["chunks"][1:]) == tuple(k["shape"][1:])}
    uniform_chunks = len(whole_step) == 1 and all(
        tuple(k["chunks"][1:]) == tuple(k["shape"][1:]) for k in entries.values()
    )
    if uniform_chunks:
        summary.add_row("chunks", f"{whole_step.pop()} steps x whole step")
    show_nonfinite = any(k["nonfinite"] for k in entries.values())
    keys = Table(title="data/")
    columns = ["key", "shape", "dtype", *([] if uniform_chunks else ["chunks"])]
    columns += [*([] if shared else ["compressor"]), "stored", "min", "max"]
    columns += ["NaN/inf"] if show_nonfinite else []
    for col in columns:
        keys.add_column(col, justify="right" if col in ("stored", "min", "max", "NaN/inf") else "left", no_wrap=True)
    for key, k in entries.items():
        row = [key, _dims(k["shape"]), k["dtype"], *([] if uniform_chunks else [_dims(k["chunks"])])]
        row += [] if shared else [k["compressor"]]
        row += [_size(k["stored_bytes"]), _num(k["min"]), _num(k["max"])]
        row += [f"[red]{k['nonfinite']}[/red]" if k["nonfinite"] else "0"] if show_nonfinite else []
        keys.add_row(*row)
    console.print(summary)
    console.print(keys)
    return info
