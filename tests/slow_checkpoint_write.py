"""``python tests/slow_checkpoint_write.py N:SECONDS ARGS...``: the `equiform` command whose N-th
checkpoint write (a ``torch.save`` into an open file) pauses SECONDS after writing half of its
bytes, so a test can kill the process in the middle of a write. Fault injection for
tests/test_checkpoint_resume.py; the library holds no test hook."""

from __future__ import annotations

import io
import os
import sys
import time

import torch

from equiform.cli import main

_save = torch.save
_writes = 0


def _slow_save(obj, f, *args, **kwargs):  # type: ignore[no-untyped-def]
    global _writes
    if isinstance(f, (str, os.PathLike)) or not hasattr(f, "fileno"):
        return _save(obj, f, *args, **kwargs)
    _writes += 1
    nth, seconds = sys.argv[1].split(":")
    if _writes != int(nth):
        return _save(obj, f, *args, **kwargs)
    buffer = io.BytesIO()
    _save(obj, buffer, *args, **kwargs)
    data = buffer.getvalue()
    f.write(data[: len(data) // 2])
    f.flush()
    os.fsync(f.fileno())
    print(f"EQUIFORM_TEST: paused writing {f.name}", file=sys.stderr, flush=True)
    time.sleep(float(seconds))
    f.write(data[len(data) // 2 :])
    return None


if __name__ == "__main__":
    torch.save = _slow_save
    main(sys.argv[2:])
