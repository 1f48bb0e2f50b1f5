"""Atomic file writes: write to a temporary file in the target's folder, then ``os.replace``.

A reader never sees a half-written file, and a write that fails leaves no partial file and
the old one (if any) in place.  This is the one copy of that logic in jaxfusion; every writer
uses one of its three forms:

* :func:`atomic_bytes` / :func:`atomic_write`: the whole file at once (bytes, or a callback
  that fills a temporary path);
* :func:`atomic_path`: a context manager yielding the temporary path, for writers that need a
  path of their own (``np.savez``, Parquet) inside a ``with`` block;
* :class:`PendingFile`: a temporary file that lives longer than one call (a rerun recording
  open for a whole run, the part files of a log session) and is moved into place by
  :meth:`PendingFile.commit` or removed by :meth:`PendingFile.discard`.

Temporary files are named ``.tmp-<target name>.<random><target suffix>`` beside the target
(same folder, so the rename never crosses file systems; the target's suffix kept for writers
that go by it).  Committed files get mode 0644.  :func:`remove_leftovers` removes the temporary
files of writes that were killed before they committed.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
from collections.abc import Callable, Iterator

#: how every temporary file of jaxfusion starts (``glob(TMP_PREFIX + "*")`` finds leftovers)
TMP_PREFIX = ".tmp-"


class PendingFile:
    """A temporary file beside ``path`` that becomes ``path`` on :meth:`commit`.

    The folder of ``path`` is created if needed and the (empty) temporary file is created at
    once, so :attr:`tmp` is a path a writer may open or replace.

    Args:
        path: the file to write in the end.
        fsync: flush the temporary file to disk before the rename (for files another file
            points at, such as a log's part files and manifest).

    Attributes:
        path: the target (:class:`pathlib.Path`).
        tmp: the temporary file (:class:`pathlib.Path`, in ``path``'s folder).
    """

    def __init__(self, path, *, fsync: bool = False):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fsync = bool(fsync)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f"{TMP_PREFIX}{self.path.name}.",
                                   suffix=self.path.suffix)
        os.close(fd)
        self.tmp = pathlib.Path(tmp)
        self.done = False

    def commit(self) -> pathlib.Path:
        """Move the temporary file onto :attr:`path` (mode 0644); returns :attr:`path`.

        Raises:
            ValueError: when the file was committed or discarded already.
        """
        if self.done:
            raise ValueError(f"{self.path}: this pending file was committed or discarded already")
        try:
            if self._fsync:
                with open(self.tmp, "rb+") as fh:
                    os.fsync(fh.fileno())
            os.chmod(self.tmp, 0o644)
            os.replace(self.tmp, self.path)
        except BaseException:
            self.discard()
            raise
        self.done = True
        return self.path

    def discard(self) -> None:
        """Remove the temporary file (no-op once committed or discarded); :attr:`path` is left
        as it was."""
        if not self.done:
            self.done = True
            self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> PendingFile:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


@contextlib.contextmanager
def atomic_path(path, *, fsync: bool = False) -> Iterator[pathlib.Path]:
    """``with atomic_path(path) as tmp:`` write ``tmp``; at the end of the block it is moved
    onto ``path``, or removed if the block raises (``path`` then stays as it was).

    The folder is created if needed; ``fsync`` as for :class:`PendingFile`.
    """
    pending = PendingFile(path, fsync=fsync)
    try:
        yield pending.tmp
    except BaseException:
        pending.discard()
        raise
    pending.commit()


def atomic_write(path, write: Callable[[str], object], *, fsync: bool = False) -> pathlib.Path:
    """Call ``write(tmp_path)`` to fill a temporary file, then move it onto ``path`` (mode 0644).

    The folder is created if needed.  If ``write`` raises, the temporary file is removed and
    the exception propagates.  ``fsync`` as for :class:`PendingFile`.
    """
    with atomic_path(path, fsync=fsync) as tmp:
        write(os.fspath(tmp))
    return pathlib.Path(path)


def atomic_bytes(path, data: bytes, *, fsync: bool = False) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: pathlib.Path(tmp).write_bytes(data), fsync=fsync)


def remove_leftovers(folder, *, depth: int = 3) -> list[pathlib.Path]:
    """Remove the temporary files (``.tmp-*``) that writes killed before their commit left in
    ``folder`` and its subfolders down to ``depth`` levels (``folder`` itself is level 1);
    returns them.  Only for a folder no other process is writing in (a run's own output)."""
    folder = pathlib.Path(folder)
    found = []
    for level in range(max(1, int(depth))):
        found += [p for p in folder.glob("/".join(["*"] * level + [TMP_PREFIX + "*"])) if p.is_file()]
    for p in found:
        p.unlink(missing_ok=True)
    return sorted(found)


def atomic_write_if_changed(path, data: bytes) -> pathlib.Path:
    """:func:`atomic_bytes`, except that a file that holds ``data`` already is left untouched
    (its bytes, inode and times), so that rewriting an unchanged result changes nothing."""
    p = pathlib.Path(path)
    try:
        if p.is_file() and p.read_bytes() == data:
            return p
    except OSError:
        pass
    return atomic_bytes(p, data)


__all__ = ["TMP_PREFIX", "PendingFile", "atomic_path", "atomic_write", "atomic_bytes", "atomic_write_if_changed",
           "remove_leftovers"]
