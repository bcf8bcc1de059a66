"""Atomic file writes: a temporary file beside the target, then ``os.replace``."""

from __future__ import annotations

import os
import pathlib
import tempfile
from collections.abc import Callable

import numpy as np

PathLike = str | os.PathLike


def atomic_write(path: PathLike, write: Callable[[pathlib.Path], object]) -> pathlib.Path:
    """Calls ``write(tmp)`` on a temporary path in ``path``'s folder, then renames it to ``path``.

    The temporary name keeps ``path``'s suffix (so writers that choose the format by suffix, such
    as OpenCV's, still work) and starts with a dot. The rename is atomic on POSIX file systems: a
    reader sees the old file or the new one, never a partial one; on any exception (a
    ``KeyboardInterrupt`` too) the temporary file is removed and the target left as it was.
    Parent folders are created.

    Returns:
      ``path`` as a `pathlib.Path`.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    tmp = pathlib.Path(tmp)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: PathLike, data: bytes) -> pathlib.Path:
    """Writes ``data`` to ``path`` atomically (see `atomic_write`)."""
    return atomic_write(path, lambda p: p.write_bytes(data))


def atomic_write_text(path: PathLike, text: str) -> pathlib.Path:
    """Writes ``text`` (UTF-8) to ``path`` atomically (see `atomic_write`)."""
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def atomic_savez(path: PathLike, **arrays) -> pathlib.Path:
    """``np.savez(path, **arrays)`` atomically; ``path`` must end in ``.npz``."""
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: atomic_savez writes .npz files")

    def write(tmp: pathlib.Path) -> None:
        with open(tmp, "wb") as f:  # a file object: NumPy appends no second suffix
            np.savez(f, **arrays)

    return atomic_write(path, write)
