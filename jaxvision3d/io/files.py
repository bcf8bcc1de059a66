"""Atomic file writes: a temporary file beside the target, then ``os.replace``."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from jaxvision3d.errors import FileFormatError, Jaxvision3dError

#: The manifest a `staged_directory` leaves in a complete folder.
MANIFEST = "manifest.json"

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


def read_manifest(folder: PathLike) -> dict | None:
    """The manifest of a folder written by `staged_directory`, or None (absent or unreadable)."""
    path = pathlib.Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return manifest if isinstance(manifest, dict) and manifest.get("complete") is True else None


def _normalised(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=str))


@contextlib.contextmanager
def staged_directory(
    out: PathLike, *, manifest: dict[str, Any], overwrite: bool = False
) -> Iterator[tuple[pathlib.Path, dict]]:
    """Builds a folder under a temporary name and publishes it as ``out`` only when complete.

    Yields ``(work, record)``: ``work`` is an empty folder beside ``out`` to write into, and
    ``record`` a dict whose entries are added to the manifest (a summary, say). When the block
    ends without an exception, ``<work>/manifest.json`` is written (``manifest`` + ``record`` +
    ``"complete": true``) and ``work`` replaces ``out`` by renames; on any exception (SIGINT's
    ``KeyboardInterrupt`` too) ``work`` is deleted and ``out`` stays as it was. A reader of the
    folder therefore sees an old complete dataset, a new complete one, or none.

    Args:
      out: the folder to publish.
      manifest: what the contents depend on, under ``"params"`` (compared with an existing
        dataset's), plus anything else worth recording (``"layout"``, a version).
      overwrite: replace an existing folder that holds other parameters, or is not a complete
        dataset (no manifest: foreign files, or an interrupted run of an older version).

    Raises:
      FileFormatError: ``out`` is an existing file.
      Jaxvision3dError: ``out`` is a non-empty folder that is not a complete dataset of the same
        parameters, and ``overwrite`` is off.
    """
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise FileFormatError("the output names a file, not a folder", path=str(out))
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        existing = read_manifest(out)
        if existing is None:
            raise Jaxvision3dError(
                f"{out}: not empty and not a complete dataset (no {MANIFEST}): an interrupted "
                "run or other files; choose another folder or pass overwrite (--overwrite)"
            )
        old, new = existing.get("params"), _normalised(manifest.get("params"))
        if old != new:
            keys = sorted(
                k
                for k in set(old or {}) | set(new or {})
                if (old or {}).get(k) != (new or {}).get(k)
            )
            raise Jaxvision3dError(
                f"{out}: holds a dataset of other parameters (differing: {', '.join(keys)}); "
                "choose another folder or pass overwrite (--overwrite)"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    work = pathlib.Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    record: dict[str, Any] = {}
    try:
        yield work, record
        full = {**_normalised(manifest), **_normalised(record), "complete": True}
        atomic_write_text(work / MANIFEST, json.dumps(full, indent=1, sort_keys=True) + "\n")
        if out.exists():
            old_dir = pathlib.Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            os.replace(out, old_dir / "data")
            os.replace(work, out)
            shutil.rmtree(old_dir, ignore_errors=True)
        else:
            os.replace(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
