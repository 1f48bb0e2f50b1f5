"""Reading a ``.rrd`` file's chunks with ``rerun.chunk.RrdReader``: the one chunk loop of
:mod:`jaxfusion.viz.record`, and the summary of ``jaxfusion inspect``.

This module imports only rerun, pyarrow and the standard library (not jaxfusion, not JAX), so
that :func:`jaxfusion.viz.record.inspect_recording` can run it in a child process loaded from
its file: the child starts in a fraction of the time a jaxfusion import takes.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Iterator

import pyarrow as pa
from rerun.chunk import RrdReader


class RecordingError(ValueError):
    """A ``.rrd`` file that is missing or does not load as a rerun recording; the message
    names the file."""


def _not_loading(path: pathlib.Path, e: Exception) -> RecordingError:
    return RecordingError(f"{path}: does not load as a rerun recording ({type(e).__name__}: {e})")


def _chunks(path) -> Iterator[tuple[str, pa.RecordBatch]]:
    """``(entity path as stored, with its leading "/"; record batch)`` of every chunk of a
    ``.rrd`` file, in file order: the one loop over ``rerun.chunk.RrdReader``.

    Raises:
        RecordingError: when the file is missing or the reader fails on it.
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such recording")
    try:
        for chunk in RrdReader(os.fspath(p)).stream():
            yield str(chunk.entity_path), chunk.to_record_batch()
    except Exception as e:  # the reader raises its own error types
        raise _not_loading(p, e) from None


def _inspect(path) -> dict:
    """:func:`jaxfusion.viz.record.inspect_recording` in this process (the native reader may abort it on damage)."""
    p = pathlib.Path(path)
    entities: dict[str, set] = {}
    values: dict[str, set] = {}
    kinds: dict[str, str] = {}
    try:
        for ent, rb in _chunks(p):
            comps = entities.setdefault(ent, set())
            for f in rb.schema:
                kind = (f.metadata or {}).get(b"rerun:kind")
                if kind == b"index":
                    col = rb.column(f.name)
                    typ = str(col.type)
                    if typ.startswith("duration"):
                        kinds[f.name] = "duration"
                    elif typ.startswith("timestamp"):
                        kinds[f.name] = "timestamp"
                    else:
                        kinds[f.name] = "sequence"
                    vals = col.cast("int64").to_pylist() if kinds[f.name] != "sequence" else col.to_pylist()
                    values.setdefault(f.name, set()).update(v for v in vals if v is not None)
                elif ":" in f.name and kind != b"control":
                    comps.add(f.name.split(":")[0])
    except RecordingError:
        raise
    except Exception as e:  # a chunk the reader returned but that does not read as a recording
        raise _not_loading(p, e) from None
    timelines = {}
    for name, vals in sorted(values.items()):
        scale = 1e-9 if kinds[name] != "sequence" else 1
        lo, hi = min(vals), max(vals)
        timelines[name] = {"kind": kinds[name], "frames": len(vals),
                           "range": [lo * scale, hi * scale] if scale != 1 else [lo, hi]}
    step = timelines.get("step")
    time_ = timelines.get("time")
    return {"file": str(p), "entities": {k: sorted(v) for k, v in sorted(entities.items())},
            "frames": step["frames"] if step else 0,
            "time_range_s": tuple(time_["range"]) if time_ and time_["kind"] == "duration" else None,
            "timelines": timelines}
