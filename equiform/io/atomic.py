"""The one atomic write of the package: checkpoints, weights, entry files, pictures, videos, sweep cells.

A file is written to ``<name>.tmp-<pid>`` next to its target (same filesystem, so the rename is
atomic; the temporary name never ends in the target's suffix, so nothing looks for it, a
``--ckpt_path last`` included), flushed and fsynced, given the permissions of a normally created
file, renamed over the target with ``os.replace`` and the directory fsynced. A kill at any moment
leaves either the old or the new file, never a partial one; a failed write (disk full, an
exception of the writer, Ctrl+C) removes the temporary file and leaves the old target untouched.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from equiform.errors import EquiFormError


class WriteError(EquiFormError, OSError):
    """A file could not be written; nothing was written and the previous file (if any) is unchanged."""


def temp_path_for(path: str | os.PathLike[str]) -> Path:
    """``<path>.tmp-<pid>``: the temporary file of an atomic write of ``path``."""
    path = Path(path)
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


def fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable; some filesystems cannot open or fsync a directory."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _normal_permissions(path: Path) -> None:
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path for a writer that needs a file name (safetensors, ffmpeg); when the block
    ends without an exception the file is fsynced and renamed over ``path``, else it is removed.

    Raises:
        WriteError: an ``OSError`` while writing or renaming (the message names ``path``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)
    tmp.unlink(missing_ok=True)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        _normal_permissions(tmp)
        os.replace(tmp, path)
    except BaseException as err:  # KeyboardInterrupt too: never leave a partial file behind
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            hint = " (disk full: free space)" if err.errno == errno.ENOSPC else ""
            raise WriteError(
                f"could not write {str(path)!r}: {err}{hint}; nothing was written and the previous file (if any) is unchanged"
            ) from err
        raise
    fsync_dir(path.parent)


def write_atomically(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Create or replace ``path`` with what ``write(file)`` writes to a binary file; returns ``path``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
    return Path(path)


def write_bytes_atomically(path: str | os.PathLike[str], data: bytes) -> Path:
    return write_atomically(path, lambda f: f.write(data))


def write_text_atomically(path: str | os.PathLike[str], text: str) -> Path:
    return write_bytes_atomically(path, text.encode("utf-8"))
