"""Atomic file writes: write to a temporary file in the target's folder, then ``os.replace``.

A reader never sees a half-written file, and a write that fails leaves no partial file and
the old one (if any) in place.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
from typing import Callable


def atomic_write(path, write: Callable[[str], object]) -> pathlib.Path:
    """Call ``write(tmp_path)`` to fill a temporary file, then move it onto ``path`` (mode 0644).

    The folder is created if needed.  If ``write`` raises, the temporary file is removed and
    the exception propagates.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_bytes(path, data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: pathlib.Path(tmp).write_bytes(data))


__all__ = ["atomic_write", "atomic_bytes"]
