"""What is in an episode store (backs ``equiform data info PATH``)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from datamodules.store import ZarrEpisodeStore
from datamodules.store_repair import plan_repair
from equiform.errors import DatasetError, DatasetKeyError
from equiform.model.schema import ROTATION_ENCODINGS_ATTR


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
        "stored_bytes", "min", "max", "nonfinite", "missing_chunks"}}, "missing_chunks": {key: line},
        "rotation_encodings": the store's recorded encodings or ``None``}``.
        ``min``/``max`` are over finite values and ``nonfinite`` counts NaN/inf entries; they need a
        full (streamed) read, skipped with ``stats=False`` (then ``None``). ``missing_chunks`` (from
        the directory listing, always computed) is ``None`` or ``{"files": [...], "rows": [[lo, hi], ...]}``
        per key: rows that read as zeros because their chunk file is gone.
    """
    store = ZarrEpisodeStore(path)
    missing = store.missing_chunks()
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
            "missing_chunks": None if key not in missing else {
                "files": list(missing[key].files), "rows": [list(r) for r in missing[key].rows]},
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
        "missing_chunks": {key: store.missing_chunks_text(m) for key, m in missing.items()},
        "rotation_encodings": store.attrs.get(ROTATION_ENCODINGS_ATTR),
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
    try:
        info = store_info(path, stats=stats)
    except DatasetError as err:
        if not isinstance(err, DatasetKeyError):
            print_inconsistency(path, console)  # what is wrong, before the error itself
        raise
    ep = info["episode_length"]
    summary = Table(title=f"episode store {info['path']}", show_header=False)
    summary.add_column("field", style="bold")
    summary.add_column("value")
    summary.add_row("zarr format", str(info["zarr_format"]))
    summary.add_row("episodes", str(info["episodes"]))
    summary.add_row("steps", str(info["steps"]))
    summary.add_row("episode length", f"min {ep['min']}  mean {ep['mean']:.1f}  max {ep['max']}")
    encodings = info["rotation_encodings"]
    summary.add_row("rotation encodings", ", ".join(f"{k}: {v}" for k, v in encodings.items()) if isinstance(encodings, dict)
                    else "not recorded (the schema's declared encodings apply)")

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
    for line in info["missing_chunks"].values():
        console.print(f"[bold red]MISSING CHUNKS[/bold red] {line}", soft_wrap=True)
    return info


def print_inconsistency(path: str | os.PathLike[str], console: Console) -> None:
    """For a store the readers refuse: episode_ends against the array lengths, who wrote it, and
    what resuming / ``equiform data repair`` would do (read-only)."""
    try:
        plan = plan_repair(path)
    except DatasetError:
        return  # not even plannable (no episode_ends, not a group): the error says why
    table = Table(title=f"INCONSISTENT episode store {plan.path}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    ends = plan.episode_ends
    table.add_row("written by equiform", "yes" if plan.ours else "no (a foreign store: equiform will not change it)")
    table.add_row("meta/episode_ends", f"{ends.size} entries, last {ends[-3:].tolist()}" if ends.size else "empty")
    for key, n in plan.lengths.items():
        table.add_row(f"data/{key}", f"{n} rows")
    if plan.unrepairable:
        table.add_row("[red]problem[/red]", plan.unrepairable)
    for problem in plan.problems:
        table.add_row("[red]problem[/red]", problem)
    for line in plan.removals():
        table.add_row("a repair would", line)
    if plan.unrepairable:
        verdict = "cannot be repaired by equiform"
    elif not plan.ours:
        verdict = "refused (not written by equiform); fix it with the tool that wrote it"
    elif plan.partial_tail:
        verdict = "an interrupted write: resuming drops the partial episode above (or `equiform data repair PATH --truncate`)"
    else:
        verdict = "not an interrupted write: resume refuses; `equiform data repair PATH --truncate` removes the above"
    table.add_row("verdict", verdict)
    console.print(table)
