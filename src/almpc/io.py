"""File-system and output helpers shared by everything that writes results, logs or models (atomic
writes, output paths checked before any work, strict JSON)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, mode: int = 0o644) -> Iterator[Path]:
    """Write a file atomically: yield a temporary path beside ``path``, then rename it onto ``path``.

    Readers never see a half-written file, and a failure inside the block leaves any previous
    ``path`` untouched and no temporary file behind. The file gets permissions ``mode`` (the
    temporary file would otherwise keep ``mkstemp``'s 0600), masked by the process umask.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(mode & ~umask)
        with open(tmp, "rb+") as f:  # flush the data to disk before the rename makes it visible
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class OutputPathError(ValueError):
    """An output path that cannot be written, found before any work is done."""


def check_output_file(path: str | os.PathLike, *, force: bool = False, arg: str = "--out") -> Path:
    """Check, before any work, that a result file can be written at ``path``.

    Refuses (``OutputPathError`` naming ``arg``): an existing directory; an existing file unless
    ``force``; a parent that exists but is not a directory or is not writable. A missing parent is
    fine (writers create it). Returns ``path`` as a :class:`Path`.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{arg}: expected a file path, got the directory {path}")
    if path.exists() and not force:
        raise OutputPathError(f"{arg}: {path} exists; pass --force to overwrite it")
    _check_parent_writable(path, arg)
    return path


def check_output_dir(path: str | os.PathLike, *, force: bool = False, arg: str = "--out",
                     outputs: tuple[str, ...] = ()) -> Path:
    """Check, before any work, that results can be written into the directory ``path``.

    Refuses (``OutputPathError`` naming ``arg``): an existing file at ``path``; a directory that
    already holds one of ``outputs`` (file names the command would write) unless ``force``; a
    location that cannot be created or written. Returns ``path`` as a :class:`Path`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{arg}: expected a directory, got the file {path}")
    if path.is_dir():
        existing = [name for name in outputs if (path / name).exists()]
        if existing and not force:
            raise OutputPathError(f"{arg}: {path} already holds {', '.join(existing)}; "
                                  "pass --force to overwrite")
        if not os.access(path, os.W_OK):
            raise OutputPathError(f"{arg}: directory {path} is not writable")
        return path
    _check_parent_writable(path, arg)
    return path


def _check_parent_writable(path: Path, arg: str) -> None:
    parent = path.parent
    while not parent.exists() and parent != parent.parent:  # the closest existing ancestor
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(f"{arg}: cannot create {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK):
        raise OutputPathError(f"{arg}: cannot create {path}: {parent} is not writable")


def json_safe(value):
    """``value`` with NaN/inf as None and numpy scalars/arrays as Python numbers/lists (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


def dumps_strict(value, **kw) -> str:
    """JSON text of ``value`` with no NaN or Infinity (``null`` instead)."""
    return json.dumps(json_safe(value), allow_nan=False, **kw)


def number_or_nan(value) -> float:
    """A number read back from strict JSON as a float: ``null`` (a NaN or inf written by
    :func:`dumps_strict`) is NaN."""
    return math.nan if value is None else float(value)
