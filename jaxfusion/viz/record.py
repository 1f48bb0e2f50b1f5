"""Rerun recordings of a fusion run (host side), and reading them back.

:class:`MapRecorder` writes one ``.rrd`` file (opened with ``rerun file.rrd``) through an
explicit ``rr.RecordingStream`` saved to disk before anything is logged (headless; no viewer
is spawned).  The file is written under a temporary name and moved into place by
:meth:`MapRecorder.close` (a :class:`jaxfusion.io.atomic.PendingFile`), so a reader never sees
half a recording.

Reading back: :func:`read_recording` returns the logged images and scalars,
:func:`inspect_recording` a summary (entities and their components, frames, time range).  Both
read the file with ``rerun.chunk.RrdReader`` through one chunk loop and raise
:class:`RecordingError` (a ``ValueError`` naming the file) for a file that is missing or does
not load.

Timelines: ``step`` (sequence, the scan step) and ``time`` (duration, seconds of the log).

Entities (all 2D, in the pixel frame of the map images):

* ``map``: the annotation context of the layers: class 0 ``free``, 254 ``lethal``, 255
  ``unknown`` (costmap_2d values, so a costmap is logged as it is);
* ``map/fused``: the fused costmap (``rr.SegmentationImage``, uint8 0 / 254 / 255);
* ``map/camera``: the binary camera layer (``rr.SegmentationImage``, same values);
* ``map/ultrasound``: the ultrasound layer's occupancy probability (``rr.Image``, float32);
* ``map/truth``: the ground truth (static ``rr.SegmentationImage``, 1 = object, its own
  annotation context, 0 transparent);
* ``map/robot``: the robot's position (``rr.Points2D``) and ``map/robot/heading``
  (``rr.Arrows2D``); ``map/path``: the path so far (``rr.LineStrips2D``);
* ``map/cones``: the step's ultrasound cones (``rr.LineStrips2D``), coloured and labelled by
  gate case (:data:`GATE_COLOURS`);
* ``gate/<case>``: the number of beams of each gate case in the step (``rr.Scalars``);
* ``metrics/...``: whatever :meth:`MapRecorder.log_metrics` is given (``rr.Scalars``).

Map images are logged **north up**: image row 0 is the grid's last row (largest y), so the
viewer shows the map the right way round; pixel ``(u, v)`` of cell ``(ix, iy)`` is
``(ix, H - 1 - iy)`` and a map point ``(x, y)`` (m) is drawn at ``u = (x - x0) / res``,
``v = H - (y - y0) / res``.  :func:`read_recording` flips them back to ``[iy, ix]``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from jaxfusion.codes import GATE_NAMES
from jaxfusion.core.grid import Grid
from jaxfusion.io.atomic import TMP_PREFIX, PendingFile
from jaxfusion.viz._rrd import RecordingError, _chunks, _inspect, _not_loading  # noqa: F401 -- public here
from jaxfusion.viz.png import cone_polygon

#: colour of each gate case (none, A, B, C) for the cones
GATE_COLOURS = ((150, 150, 150), (40, 160, 40), (230, 120, 20), (220, 30, 30))
GATE_LABELS = GATE_NAMES

#: annotation classes of the costmap-valued layers
_LAYER_CLASSES = [rr.AnnotationInfo(id=0, label="free", color=(238, 238, 238, 255)),
                  rr.AnnotationInfo(id=254, label="lethal", color=(255, 212, 0, 255)),
                  rr.AnnotationInfo(id=255, label="unknown", color=(70, 72, 84, 255))]
_TRUTH_CLASSES = [rr.AnnotationInfo(id=0, label="", color=(0, 0, 0, 0)),
                  rr.AnnotationInfo(id=1, label="ground truth", color=(120, 120, 255, 255))]

# rerun's ChannelDatatype codes (ImageFormat.channel_datatype) -> NumPy dtypes
_CHANNEL_DTYPES = {6: np.uint8, 7: np.int8, 8: np.uint16, 9: np.int16, 10: np.uint32, 11: np.int32,
                   12: np.uint64, 13: np.int64, 33: np.float16, 34: np.float32, 35: np.float64}


def default_blueprint(metric_origin: str = "metrics") -> rrb.Blueprint:
    """The default layout: the fused map, the camera and ultrasound layers side by side
    (each with the robot and the cones), the metrics and the gate counts as time series."""
    overlay = ["map/robot/**", "map/path/**", "map/cones/**"]
    maps = rrb.Horizontal(
        rrb.Spatial2DView(name="fused map", origin="map", contents=["map/fused", "map/truth", *overlay]),
        rrb.Spatial2DView(name="camera layer", origin="map", contents=["map/camera", *overlay]),
        rrb.Spatial2DView(name="ultrasound layer", origin="map", contents=["map/ultrasound", *overlay]),
    )
    plots = rrb.Horizontal(rrb.TimeSeriesView(name="metrics", origin=metric_origin),
                           rrb.TimeSeriesView(name="gate cases per step", origin="gate"))
    return rrb.Blueprint(rrb.Vertical(maps, plots, row_shares=[3, 2]), collapse_panels=True)


class MapRecorder:
    """Writes a fusion run on ``grid`` to a ``.rrd`` file (see the module docs).

    Args:
        path: the ``.rrd`` file to write (its folder is created).
        grid: the fixed 2D :class:`~jaxfusion.Grid` of every logged map.
        truth: optional ``(H, W)`` bool ground-truth mask, logged once (static).
        blueprint: the layout sent with the recording (default :func:`default_blueprint`).
        application_id, recording_id: rerun identifiers.

    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path, grid: Grid, *, truth=None, blueprint: rrb.Blueprint | None = None,
                 application_id: str = "jaxfusion", recording_id: str | None = None):
        if not isinstance(grid, Grid) or grid.ndim != 2:
            raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
        self.path = os.fspath(path)
        self.grid = grid
        self.shape = tuple(grid.shape)
        self._origin = np.asarray(grid.origin, np.float64)
        self._res = float(grid.resolution)
        self._file = PendingFile(self.path)
        try:
            self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
            self.rec.save(os.fspath(self._file.tmp))
        except BaseException:
            self._file.discard()
            raise
        self._closed = False
        self._path_xy: list[tuple[float, float]] = []
        try:
            self._log_static(self.rec, truth, blueprint)
        except BaseException:
            self.rec.disconnect()
            self._file.discard()
            raise

    def _log_static(self, rec: rr.RecordingStream, truth, blueprint) -> None:
        """The annotation contexts, the ground truth (static) and the blueprint."""
        rec.log("map", rr.AnnotationContext(_LAYER_CLASSES), static=True)
        if truth is not None:
            t = self._flip(_check_map("truth", truth, self.shape, np.bool_)).astype(np.uint8)
            rec.log("map/truth", rr.AnnotationContext(_TRUTH_CLASSES), static=True)
            rec.log("map/truth", rr.SegmentationImage(t, opacity=0.6, draw_order=5.0), static=True)
        rec.send_blueprint(default_blueprint() if blueprint is None else blueprint)

    # -- coordinates -------------------------------------------------------------------------
    def _flip(self, a):
        return np.ascontiguousarray(np.asarray(a)[::-1])

    def to_pixels(self, xy) -> np.ndarray:
        """``(..., 2)`` map points (m) -> ``(..., 2)`` float32 image pixels (north up)."""
        xy = np.asarray(xy, np.float64)
        u = (xy[..., 0] - self._origin[0]) / self._res
        v = self.shape[0] - (xy[..., 1] - self._origin[1]) / self._res
        return np.stack([u, v], axis=-1).astype(np.float32)

    # -- logging -----------------------------------------------------------------------------
    def set_time(self, step: int, time_s: float) -> None:
        """Set the ``step`` sequence and the ``time`` duration (s) for what follows."""
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("time", duration=float(time_s))

    def log_pose(self, pose, *, path: bool = True) -> None:
        """The robot's ``(x, y, yaw)`` (m, m, rad): a point, a heading arrow, the path so far.

        With ``path=False`` the pose joins the path but the path is not logged (log it with
        :meth:`log_path`, e.g. once per chunk of a long run: each logged path holds every
        point so far)."""
        x, y, yaw = (float(v) for v in np.asarray(pose, np.float64).reshape(3))
        self._path_xy.append((x, y))
        p = self.to_pixels([x, y])
        arrow = np.array([math.cos(yaw), -math.sin(yaw)], np.float32) * (0.3 / self._res)
        self.rec.log("map/robot", rr.Points2D([p], radii=[3.0], colors=[(30, 90, 230)], draw_order=30.0))
        self.rec.log("map/robot/heading", rr.Arrows2D(origins=[p], vectors=[arrow], colors=[(30, 90, 230)],
                                                      draw_order=30.0))
        if path:
            self.log_path()

    def extend_path(self, xy) -> None:
        """Join ``(K, 2)`` map points (m) to the path without logging anything."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        self._path_xy.extend((float(x), float(y)) for x, y in xy)

    def log_path(self) -> None:
        """The path so far (``map/path``); nothing while it is empty."""
        if self._path_xy:
            self.rec.log("map/path", rr.LineStrips2D([self.to_pixels(self._path_xy)], colors=[(30, 90, 230)],
                                                     draw_order=25.0))

    def log_beams(self, x, y, yaw, fov, radius, gate) -> None:
        """The step's ultrasound cones and the count of each gate case.

        Args:
            x, y, yaw, fov: ``(B,)`` sensor poses and opening angles (m, m, rad, rad).
            radius: ``(B,)`` cone radius (m), e.g. the reading (max range for no echo);
                beams with a non-finite radius are not drawn.
            gate: ``(B,)`` int gate case (0 none, 1 A, 2 B, 3 C), as :class:`StepInfo.gate`.
        """
        x, y, yaw, fov, r = (np.asarray(v, np.float64).reshape(-1) for v in (x, y, yaw, fov, radius))
        g = np.asarray(gate).reshape(-1).astype(np.int64)
        for k, label in enumerate(GATE_LABELS):
            self.rec.log(f"gate/{label}", rr.Scalars(float(np.sum(g == k))))
        ok = np.isfinite(r)
        strips = [self.to_pixels(cone_polygon(*v)) for v in zip(x[ok], y[ok], yaw[ok], fov[ok], r[ok])]
        self.rec.log("map/cones", rr.LineStrips2D(strips, colors=[GATE_COLOURS[c] for c in g[ok]],
                                                  labels=[GATE_LABELS[c] for c in g[ok]], draw_order=20.0))

    def log_maps(self, costmap, camera_layer, us_prob) -> None:
        """The fused costmap and camera layer (``(H, W)`` uint8, 0 / 254 / 255) and the
        ultrasound probabilities (``(H, W)`` float32), all indexed ``[iy, ix]``."""
        self.rec.log("map/fused", rr.SegmentationImage(self._flip(_check_map("costmap", costmap, self.shape,
                                                                             np.uint8)), draw_order=0.0))
        self.rec.log("map/camera", rr.SegmentationImage(self._flip(_check_map("camera_layer", camera_layer,
                                                                              self.shape, np.uint8)), draw_order=0.0))
        self.rec.log("map/ultrasound", rr.Image(self._flip(_check_map("us_prob", us_prob, self.shape,
                                                                      np.float32)), draw_order=0.0))

    def log_metrics(self, metrics: dict, prefix: str = "metrics") -> None:
        """Every finite number of a nested dict as ``prefix/key/subkey`` scalars."""
        for key, value in metrics.items():
            name = f"{prefix}/{key}"
            if isinstance(value, dict):
                self.log_metrics(value, name)
            elif isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
                if math.isfinite(float(value)):
                    self.rec.log(name, rr.Scalars(float(value)))

    def close(self) -> str:
        """Flush, close the file and move it into place; returns the path."""
        if not self._closed:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()
            self._file.commit()
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._closed = True
            self.rec.disconnect()
            self._file.discard()
        return False


class SegmentedRecorder(MapRecorder):
    """A :class:`MapRecorder` that writes its recording one segment at a time, for a run in
    chunks that may be killed and resumed (:func:`jaxfusion.replay.replay_to_folder`).

    Each chunk's logging goes between :meth:`begin_segment` and :meth:`commit_segment`, into
    its own small ``.rrd`` file in the folder ``segments`` (``seg-000000.rrd``, ...), written
    under a temporary name and moved into place; beside it ``seg-000000.npz`` holds the path
    points the segment added and a JSON note from the caller, so that a resumed run can carry
    on the path (:meth:`restore`).  :meth:`assemble` writes the recording ``path`` atomically
    from the static data (annotation contexts, ground truth, blueprint) and every segment in
    order, so the recording of a run that was killed and resumed has every frame the
    recording of an uninterrupted run has.

    Args:
        path: the ``.rrd`` file :meth:`assemble` writes.
        grid, truth, blueprint, application_id: as :class:`MapRecorder`.
        segments: the folder of the segments (created).
        recording_id: rerun's recording id of the assembled file (default ``path``'s stem, so
            that a resumed run writes the same id).
    """

    def __init__(self, path, grid: Grid, segments, *, truth=None, blueprint: rrb.Blueprint | None = None,
                 application_id: str = "jaxfusion", recording_id: str | None = None):
        if not isinstance(grid, Grid) or grid.ndim != 2:
            raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
        self.path = os.fspath(path)
        self.grid = grid
        self.shape = tuple(grid.shape)
        self._origin = np.asarray(grid.origin, np.float64)
        self._res = float(grid.resolution)
        self.segments = pathlib.Path(segments)
        self.segments.mkdir(parents=True, exist_ok=True)
        if truth is not None:
            truth = _check_map("truth", truth, self.shape, np.bool_)
        self._truth, self._blueprint = truth, blueprint
        self._app, self._rid = application_id, recording_id or pathlib.Path(self.path).stem
        self.rec = None
        self._seg: tuple[int, PendingFile, int] | None = None  # (index, pending .rrd, path length at begin)
        self._closed = False
        self._path_xy = []

    def segment_path(self, i: int) -> pathlib.Path:
        """Segment ``i``'s ``.rrd`` file (its ``.npz`` note has the same stem)."""
        return self.segments / f"seg-{int(i):06d}.rrd"

    def begin_segment(self, i: int) -> None:
        """Start segment ``i``: what is logged from now on goes to it (an open, uncommitted
        segment is discarded)."""
        self.discard_segment()
        pending = PendingFile(self.segment_path(i))
        try:
            self.rec = rr.RecordingStream(self._app, recording_id=self._rid)
            self.rec.save(os.fspath(pending.tmp))
        except BaseException:
            pending.discard()
            raise
        self._seg = (int(i), pending, len(self._path_xy))

    def commit_segment(self, note: dict | None = None) -> pathlib.Path:
        """Close the open segment and move it into place, with its ``.npz`` (the path points it
        added and ``note``, a JSON-able dict given back by :meth:`restore`); returns its path."""
        if self._seg is None:
            raise ValueError(f"{self.path}: no segment is open")
        i, pending, n0 = self._seg
        self.rec.flush()
        self.rec.disconnect()
        self.rec, self._seg = None, None
        from jaxfusion.io.atomic import atomic_path

        with atomic_path(self.segment_path(i).with_suffix(".npz")) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, path=np.asarray(self._path_xy[n0:], np.float64).reshape(-1, 2),
                     note=np.asarray(json.dumps(note or {})))
        return pending.commit()

    def discard_segment(self) -> None:
        """Drop the open segment, if any (its temporary file is removed)."""
        if self._seg is not None:
            _, pending, n0 = self._seg
            self.rec.disconnect()
            pending.discard()
            del self._path_xy[n0:]
            self.rec, self._seg = None, None

    def restore(self, n: int) -> dict:
        """Carry on after segments ``0 .. n-1`` (a resumed run): the path becomes theirs;
        returns the note of segment ``n - 1`` (``{}`` for ``n == 0``).

        Raises:
            RecordingError: when one of them is missing or unreadable.
        """
        self.discard_segment()
        path, note = [], {}
        for i in range(int(n)):
            f = self.segment_path(i).with_suffix(".npz")
            try:
                with np.load(f, allow_pickle=False) as z:
                    path.extend(map(tuple, np.asarray(z["path"], np.float64).reshape(-1, 2).tolist()))
                    note = json.loads(str(z["note"]))
            except (OSError, ValueError, KeyError) as e:
                raise RecordingError(f"{f}: segment {i} of the recording cannot be read ({e}); remove "
                                     f"{self.segments.parent} to start the run again") from None
        self._path_xy = path
        return note

    def assemble(self, n: int) -> str:
        """Write :attr:`path` atomically from the static data and segments ``0 .. n-1``;
        returns the path.

        Raises:
            RecordingError: when a segment is missing.
        """
        self.discard_segment()
        missing = [self.segment_path(i) for i in range(int(n)) if not self.segment_path(i).is_file()]
        if missing:
            raise RecordingError(f"{missing[0]}: segment of the recording missing ({len(missing)} of {n}); remove "
                                 f"{self.segments.parent} to start the run again")
        with PendingFile(self.path) as out:
            rec = rr.RecordingStream(self._app, recording_id=self._rid)
            rec.save(os.fspath(out.tmp))
            try:
                self._log_static(rec, self._truth, self._blueprint)
                for i in range(int(n)):
                    reader = RrdReader(os.fspath(self.segment_path(i)))
                    if reader.recordings():  # a segment where nothing was logged holds no store
                        rec.send_chunks(reader.stream())
                rec.flush()
            finally:
                rec.disconnect()
        return self.path

    def close(self) -> str:
        """Drop an open segment (nothing is assembled); returns :attr:`path`."""
        self.discard_segment()
        self._closed = True
        return self.path

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return False


def cone_radius(range_, min_range, max_range) -> np.ndarray:
    """The radius (m) to draw a beam's cone at: the reading, ``max_range`` for no echo
    (``+inf``), ``min_range`` for too close (``-inf``), NaN (not drawn) for a NaN reading."""
    r = np.asarray(range_, np.float64)
    return np.where(np.isposinf(r), np.asarray(max_range, np.float64),
                    np.where(np.isneginf(r), np.asarray(min_range, np.float64), r))


def _check_map(name, value, shape, dtype):
    a = np.asarray(value)
    if a.dtype != dtype:
        raise TypeError(f"{name} must have dtype {np.dtype(dtype).name}, got {a.dtype}")
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    return a


@dataclasses.dataclass(frozen=True)
class Series:
    """What one entity logged: rows in ``step`` order.

    Attributes:
        steps: ``(N,)`` int64 ``step`` values (-1 for static rows).
        times: ``(N,)`` float64 ``time`` values (s; NaN where absent).
        values: N items: an ``(H, W)`` array for an image (flipped back to ``[iy, ix]``),
            a float for a scalar.
    """

    steps: np.ndarray
    times: np.ndarray
    values: tuple

    def at(self, step: int):
        """The value logged at ``step`` (the last one if several)."""
        idx = np.nonzero(self.steps == step)[0]
        if idx.size == 0:
            raise KeyError(f"nothing logged at step {step}")
        return self.values[int(idx[-1])]

    @property
    def last(self):
        return self.values[-1]


def _index(rb: pa.RecordBatch, name: str, n: int, cast) -> np.ndarray:
    if name not in rb.schema.names:
        return np.full(n, -1 if cast is np.int64 else np.nan)
    col = rb.column(name).cast(pa.int64()).to_numpy(zero_copy_only=False)
    return col.astype(np.int64) if cast is np.int64 else col.astype(np.float64) / 1e9


def read_recording(path) -> dict[str, Series]:
    """Read back the images and scalars of a ``.rrd`` file (the first recording store).

    Returns:
        ``{entity_path: Series}`` with entity paths as logged (no leading ``/``), for every
        entity that logged an ``Image`` or ``SegmentationImage`` (values: NumPy arrays of the
        logged dtype, flipped back to the grid's ``[iy, ix]`` order) or ``Scalars`` (values:
        floats).  Other archetypes are skipped.

    Raises:
        RecordingError: naming the file when it is missing or does not load.
    """
    rows: dict[str, list] = {}
    for stored, rb in _chunks(path):
        names = rb.schema.names
        entity = stored.lstrip("/")
        n = rb.num_rows
        steps = _index(rb, "step", n, np.int64)
        times = _index(rb, "time", n, np.float64)
        arch = next((c.split(":")[0] for c in names if c.endswith(":buffer")
                     and c.split(":")[0] in ("Image", "SegmentationImage")), None)
        if arch is not None:
            buf, fmt = rb.column(f"{arch}:buffer"), rb.column(f"{arch}:format")
            for i in range(n):
                if not buf[i].is_valid or len(buf[i]) == 0:
                    continue
                f = fmt[i].values[0].as_py()
                raw = np.asarray(buf[i].values[0].values.to_numpy(zero_copy_only=False), np.uint8)
                img = raw.view(_CHANNEL_DTYPES[int(f["channel_datatype"])]).reshape(f["height"], f["width"], -1)
                img = img[..., 0] if img.shape[-1] == 1 else img
                rows.setdefault(entity, []).append((steps[i], times[i], np.ascontiguousarray(img[::-1])))
        elif "Scalars:scalars" in names:
            col = rb.column("Scalars:scalars")
            for i in range(n):
                if col[i].is_valid and len(col[i]) > 0:
                    rows.setdefault(entity, []).append((steps[i], times[i], float(col[i].values[0].as_py())))
    out = {}
    for entity, r in rows.items():
        order = sorted(range(len(r)), key=lambda k: r[k][0])
        out[entity] = Series(steps=np.array([r[k][0] for k in order], np.int64),
                             times=np.array([r[k][1] for k in order], np.float64),
                             values=tuple(r[k][2] for k in order))
    return out


def inspect_recording(path, *, isolate: bool = True) -> dict:
    """What a ``.rrd`` file holds, read with ``rerun.chunk.RrdReader`` (``jaxfusion inspect``).

    Args:
        isolate: read the file in a child Python process, so that a damaged file which makes the
            native reader abort (a Rust panic raises SIGABRT, which no ``except`` catches) is a
            :class:`RecordingError`, not the end of the caller; about a second slower.

    Returns:
        ``{"file": str, "entities": {entity path (with its leading "/"): sorted component
        archetype names}, "timelines": {name: {"kind": "sequence" | "duration" | "timestamp",
        "frames": distinct values, "range": [first, last] (seconds for times)}}, "frames": the
        ``step`` timeline's frames (0 without one), "time_range_s": the ``time`` timeline's
        range in seconds, or None}``; entities and timelines sorted by name.  ``log_time``
        (the wall clock of logging, which rerun adds) is one of the timelines.  With ``isolate``,
        ``"footer"``: False when the file has no footer (cut short after its last whole chunk,
        or written by an older rerun).

    Raises:
        RecordingError: naming the file when it is missing or does not load.
    """
    p = pathlib.Path(path)
    if p.name.startswith(TMP_PREFIX):
        target = p.name[len(TMP_PREFIX):].rsplit(".", 2)[0] if p.name.count(".") >= 3 else None
        raise RecordingError(f"{p}: is the temporary file of a write that did not finish (an interrupted run); "
                             f"it is not a recording" + (f": the finished file is {p.with_name(target)}" if target
                                                         else "") + "; the next run or --resume removes it")
    if not isolate:
        return _inspect(p)
    if not p.exists():
        raise RecordingError(f"{p}: no such recording")
    import subprocess
    import sys

    # the child loads jaxfusion/viz/_rrd.py from its file: rerun and pyarrow, no jaxfusion or JAX
    code = ("import importlib.util, json, sys\n"
            "spec = importlib.util.spec_from_file_location('_jaxfusion_rrd', sys.argv[2])\n"
            "m = importlib.util.module_from_spec(spec)\nspec.loader.exec_module(m)\n"
            "try:\n    print(json.dumps(m._inspect(sys.argv[1])))\n"
            "except m.RecordingError as e:\n    print(json.dumps({'error': str(e)}))\n")
    from jaxfusion.viz import _rrd

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([x for x in sys.path if x])}
    env.setdefault("RUST_BACKTRACE", "0")
    r = subprocess.run([sys.executable, "-c", code, os.fspath(p), _rrd.__file__], capture_output=True, text=True,
                       env=env)
    err = r.stderr.splitlines()
    if r.returncode != 0:
        why = f"signal {-r.returncode}" if r.returncode < 0 else f"exit {r.returncode}"
        # a Rust panic prints "thread ... panicked at FILE:" and then its message
        at = next((i for i, ln in enumerate(err) if " panicked at " in ln), None)
        msg = err[at + 1].strip() if at is not None and at + 1 < len(err) else (err[-1].strip() if err else "")
        raise RecordingError(f"{p}: does not load as a rerun recording (the reader aborted: {why}"
                             f"{'; ' + msg[:200] if msg else ''})")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    if "error" in out:
        raise RecordingError(out["error"])
    cut = next((ln for ln in err if "incomplete last message of a truncated RRD" in ln), None)
    if cut is not None:  # the reader only warns, and returns what came before the cut
        import re

        m = re.search(r"(\d+) bytes at byte offset (\d+)", cut)
        where = f": {m.group(1)} bytes at byte offset {m.group(2)} were cut off" if m else ""
        raise RecordingError(f"{p}: is a truncated rerun recording{where}")
    # without its footer a file may have lost its end, or come from an older rerun: say so
    out["footer"] = not any("has no footer" in ln for ln in err)
    if out["time_range_s"] is not None:
        out["time_range_s"] = tuple(out["time_range_s"])
    return out


__all__ = ["GATE_COLOURS", "GATE_LABELS", "default_blueprint", "MapRecorder", "SegmentedRecorder", "cone_radius", "Series", "RecordingError",
           "read_recording", "inspect_recording"]
