"""What an interrupted write left in a store, and the repair that drops it (``equiform data repair``).

Only stores this project wrote (the ``writer`` attribute) are ever repaired; the destructive
repair (``--truncate``) is opt-in. Planning reads metadata and ``meta/episode_ends`` only."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from datamodules.store import (
    EPISODE_ENDS_KEY,
    WRITER_ATTR,
    WRITER_NAME,
    StoreKeyError,
    missing_ends_error,
    open_group,
    read_episode_ends,
)
from equiform.errors import (
    DatasetError,
)


@dataclass
class RepairPlan:
    """How an existing store departs from a consistent one and what a repair would remove.

    Built by :func:`plan_repair` from metadata and ``meta/episode_ends`` only (nothing is written).
    ``keep`` entries of ``episode_ends`` and ``total`` rows of every ``data/<key>`` stay.
    """

    path: Path
    attrs: dict[str, Any]
    ours: bool  # written by EpisodeStoreWriter / `equiform data generate` (its attributes say so)
    episode_ends: np.ndarray  # (E,) as stored
    lengths: dict[str, int]  # rows of every data/<key>
    keep: int
    total: int
    partial_tail: bool  # the only inconsistency is the one an interrupted append of ours leaves
    problems: list[str] = field(default_factory=list)  # inconsistencies our writer never leaves
    unrepairable: str | None = None  # why no repair can be offered at all

    @property
    def consistent(self) -> bool:
        return self.unrepairable is None and self.keep == self.episode_ends.size and all(
            n == self.total for n in self.lengths.values())

    def removals(self) -> list[str]:
        """One line per thing a repair removes (empty for a consistent or unrepairable store)."""
        lines: list[str] = []
        if self.unrepairable is not None:
            return lines
        dropped = self.episode_ends[self.keep:]
        last = f"episode_ends[-1]={self.total}" if self.partial_tail else f"episode_ends[{self.keep - 1}]={self.total}"
        if dropped.size and self.partial_tail:
            lines.append(f"dropping a half-written trailing {EPISODE_ENDS_KEY} entry ({int(dropped[0])})")
        elif dropped.size:
            which = (f"entry {self.keep}" if dropped.size == 1
                     else f"entries {self.keep}..{self.episode_ends.size - 1}")
            lines.append(
                f"dropping {EPISODE_ENDS_KEY} {which} (values {dropped[:8].tolist()}"
                f"{' ...' if dropped.size > 8 else ''}): {dropped.size} episode(s)")
        for key, n in self.lengths.items():
            if n > self.total:
                what = "of a partial episode " if self.partial_tail else ""
                lines.append(f"dropping {n - self.total} rows {what}beyond {last} from 'data/{key}' "
                             f"(rows [{self.total}, {n}))")
        return lines

    def refusal(self, truncate: bool = False) -> str | None:
        """Why resuming (``truncate=False``) or ``repair="truncate"`` must not touch this store; ``None`` = allowed."""
        where = f"{str(self.path)!r}"
        if self.unrepairable is not None:
            return f"{where}: {self.unrepairable}; nothing was changed"
        if self.consistent:
            return None
        state = "; ".join(self.problems) if self.problems else "; ".join(self.removals())
        if not self.ours:
            return (
                f"{where}: not written by equiform (no {WRITER_ATTR}={WRITER_NAME!r} or generator attribute; attributes "
                f"{sorted(self.attrs)}) and inconsistent ({state}); equiform changes nothing in a store it did not "
                "write: inspect it with `equiform data info PATH` and fix it with the tool that wrote it"
            )
        if self.partial_tail or truncate:
            return None
        return (
            f"{where}: {state}; an interrupted write of equiform never leaves this, so resuming refuses to remove "
            "anything and nothing was changed. Inspect it with `equiform data info PATH`; `equiform data repair PATH` "
            "prints what `--truncate` would remove"
        )


def plan_repair(path: str | os.PathLike[str]) -> RepairPlan:
    """Inspect a store read-only and plan its repair (see :class:`RepairPlan`).

    A store is a *partial tail* when ``episode_ends`` is a valid strictly increasing prefix
    (optionally followed by one ``0`` entry) and every ``data/<key>`` holds at least
    ``episode_ends[-1]`` rows: what an interrupted append leaves. Anything else gets ``problems``;
    the truncating repair then keeps the longest valid prefix of ``episode_ends`` that every data
    array covers.
    """
    path = Path(path)
    root = open_group(path, mode="r")
    attrs = dict(root.attrs)
    ours = attrs.get(WRITER_ATTR) == WRITER_NAME or str(attrs.get("generator", "")).startswith("equiform")
    if EPISODE_ENDS_KEY not in root:
        raise StoreKeyError(f"{str(path)!r}: missing {EPISODE_ENDS_KEY!r}; top-level members: {sorted(root.keys())}")
    ends, dtype, missing_ends = read_episode_ends(root, path)
    unrepairable = None
    if missing_ends is not None:
        unrepairable = str(missing_ends_error(path, missing_ends)).split(": ", 1)[1]
    elif ends.ndim != 1 or not np.issubdtype(dtype, np.integer):
        unrepairable = f"{EPISODE_ENDS_KEY} must be 1-D integers; got shape {ends.shape}, dtype {dtype}"
    ends = ends.astype(np.int64).reshape(-1) if unrepairable is None else np.zeros(0, np.int64)
    data = root["data"] if "data" in root else None
    lengths: dict[str, int] = {}
    for key in sorted(data.array_keys()) if data is not None else []:
        arr = data[key]
        if arr.ndim == 0:
            unrepairable = unrepairable or f"'data/{key}' is a scalar, not (T, ...)"
            continue
        lengths[key] = int(arr.shape[0])

    k = 0  # the longest strictly increasing, positive prefix of episode_ends
    while k < ends.size and ends[k] > (ends[k - 1] if k else 0):
        k += 1
    prefix_total = int(ends[k - 1]) if k else 0
    covered = min(lengths.values()) if lengths else 0
    tail = ends[k:]
    problems: list[str] = []
    if tail.size and not (tail.size == 1 and tail[0] == 0):
        previous = int(ends[k - 1]) if k else 0
        problems.append(f"{EPISODE_ENDS_KEY} entry {k} is {int(ends[k])} after {previous} (not strictly increasing)")
    if prefix_total > covered:
        short = {key: n for key, n in lengths.items() if n < prefix_total} or {"(no data arrays)": 0}
        problems.append(f"{EPISODE_ENDS_KEY}[{k - 1}] = {prefix_total} but {', '.join(f'data/{key} has {n} rows' for key, n in short.items())}")
    keep = k
    while keep and ends[keep - 1] > covered:
        keep -= 1
    total = int(ends[keep - 1]) if keep else 0
    return RepairPlan(path, attrs, ours, ends, lengths, keep, total, partial_tail=not problems,
                      problems=problems, unrepairable=unrepairable)


def apply_plan(group: zarr.Group, plan: RepairPlan) -> None:
    """Carry out ``plan`` on the open (``r+``) ``group``: episode_ends first, then data/*, so an
    interruption in between leaves a partial tail (which a later resume drops)."""
    ends = group[EPISODE_ENDS_KEY]
    if plan.keep < ends.shape[0]:
        # Zero the dropped entries before shrinking: their chunk keeps bytes beyond the shape, and
        # a later append interrupted after growing the array must read 0 there (a partial tail),
        # never a stale end that looks valid.
        ends[plan.keep:] = 0
        ends.resize((plan.keep,))
    if "data" in group:
        data = group["data"]
        for key in sorted(data.array_keys()):
            arr = data[key]
            if arr.shape[0] != plan.total:
                arr.resize((plan.total, *arr.shape[1:]))


def repair_store(path: str | os.PathLike[str], truncate: bool = False, out: Any = print) -> int:
    """``equiform data repair PATH [--truncate]``: print what is wrong and what a repair removes;
    remove it only with ``truncate`` and only on a store equiform wrote.

    Returns:
        0 if the store is consistent (or was repaired), 1 if a repair is needed (dry run).
    Raises:
        DatasetError: the store was not written by equiform, or cannot be repaired (nothing is changed).
    """
    plan = plan_repair(path)
    if plan.consistent:
        out(f"{plan.path}: consistent ({plan.keep} episodes, {plan.total} rows in every data array); nothing to repair")
        return 0
    refusal = plan.refusal(truncate=True)
    if refusal is not None:
        raise DatasetError(refusal)
    for problem in plan.problems:
        out(f"{plan.path}: {problem}")
    if not truncate:
        for line in plan.removals():
            out(f"{plan.path}: would remove: {line}")
        out(f"{plan.path}: nothing was changed; rerun with --truncate to remove the above"
            + (" (resuming drops the same partial episode)" if plan.partial_tail else ""))
        return 1
    for line in plan.removals():
        out(f"{plan.path}: {line}")
    with zarr.config.set({"array.write_empty_chunks": True}):
        apply_plan(open_group(plan.path, mode="r+"), plan)
    out(f"{plan.path}: repaired: {plan.keep} episodes, {plan.total} rows")
    return 0
