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

Timelines: ``step`` (sequence, the scan step) and ``time`` (duration, seconds of the log).  Each
step should have a time of its own (:func:`distinct_times` spreads the sub-steps of one bin), or
the viewer shows only one of the steps that share a time.

Entities (all 2D, in the pixel frame of the map images):

* ``map``: the annotation context of the layers: class 0 ``free`` (light), 254 ``lethal``
  (yellow), 255 ``unknown`` (dark) (costmap_2d values, so a costmap is logged as it is);
* ``map/fused``: the fused costmap (``rr.SegmentationImage``, uint8 0 / 254 / 255);
* ``map/camera``: the binary camera layer (``rr.SegmentationImage``, same values);
* ``map/ultrasound``: the ultrasound layer's occupancy probability as classes ``0 ..``
  :data:`PROB_LEVELS` (``rr.SegmentationImage``, its own annotation context on the same scale:
  :func:`probability_colours`, light 0, dark 0.5, yellow 1), so free space has one colour in all
  three maps;
* ``map/truth``: the ground truth (static ``rr.SegmentationImage``, 1 = object, its own
  annotation context, 0 transparent);
* ``map/grid/lines`` and ``map/grid/scale``: the 1 m grid and a 1 m scale bar (static);
* ``map/robot``: the robot's position (``rr.Points2D``) and ``map/robot/heading``
  (``rr.Arrows2D``); ``map/path``: the path so far (``rr.LineStrips2D``);
* ``map/cones``: the step's ultrasound cones (``rr.LineStrips2D``), coloured by gate case
  (:data:`GATE_COLOURS`; no text labels), only for steps with readings;
* ``gate/<case>``: the number of readings of each gate case in the step (``rr.Scalars``, in
  the cones' colours), only for steps with readings;
* ``metrics/...``: whatever :meth:`MapRecorder.log_metrics` is given (``rr.Scalars``;
  :meth:`MapRecorder.style_series` names and colours a series).

The per-step rows go out with ``send_columns`` and the maps through a batcher holding 2 MiB
(:func:`batcher`), so ``rerun rrd stats`` finds the file at its lower bound of chunks.  The
blueprint (:func:`default_blueprint`) fixes the map views to the map's extent and shows one
time-series panel per :class:`PlotPanel`.  :func:`blueprint_views` reads the views back and
:func:`recording_problems` names what would make a recording hard to read.

Map images are logged **north up**: image row 0 is the grid's last row (largest y), so the
viewer shows the map the right way round; pixel ``(u, v)`` of cell ``(ix, iy)`` is
``(ix, H - 1 - iy)`` and a map point ``(x, y)`` (m) is drawn at ``u = (x - x0) / res``,
``v = H - (y - y0) / res``.  :func:`read_recording` flips them back to ``[iy, ix]``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import pathlib
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from jaxfusion.codes import GATE_NAMES
from jaxfusion.io.atomic import TMP_PREFIX, PendingFile
from jaxfusion.viz._rrd import RecordingError, _chunks, _inspect, _not_loading  # noqa: F401 -- public here

if TYPE_CHECKING:  # the grid is imported where it is checked: reading a recording needs no JAX
    from jaxfusion.core.grid import Grid

#: colour of each gate case (none, A, B, C), for the cones and the gate plot alike
GATE_COLOURS = ((150, 150, 150), (40, 160, 40), (230, 120, 20), (220, 30, 30))
GATE_LABELS = GATE_NAMES

#: fixed colour of each map kind in every plot (camera, ultrasound, fused, and the forward kinds)
KIND_COLOURS = {"camera": (0, 150, 220), "ultrasound": (230, 60, 160), "fused": (40, 160, 40),
                "forward": (150, 100, 220), "forward_fused": (140, 90, 40)}

#: the one colour scale of the three maps: free (occupancy probability 0) light, unknown
#: (0.5) dark, occupied (1) yellow; the costmap classes take the same three colours
FREE_RGB, UNKNOWN_RGB, OCCUPIED_RGB = (238, 238, 238), (70, 72, 84), (255, 212, 0)
#: the ultrasound layer is logged as probability classes 0 .. PROB_LEVELS (class / PROB_LEVELS)
PROB_LEVELS = 200
#: colour of the 1 m grid and the scale bar (as in the PNG figures)
GRID_RGB = (110, 160, 210)
ROBOT_RGB = (30, 90, 230)

#: annotation classes of the costmap-valued layers
_LAYER_CLASSES = [rr.AnnotationInfo(id=0, label="free", color=(*FREE_RGB, 255)),
                  rr.AnnotationInfo(id=254, label="lethal", color=(*OCCUPIED_RGB, 255)),
                  rr.AnnotationInfo(id=255, label="unknown", color=(*UNKNOWN_RGB, 255))]
_TRUTH_CLASSES = [rr.AnnotationInfo(id=0, label="", color=(0, 0, 0, 0)),
                  rr.AnnotationInfo(id=1, label="ground truth", color=(120, 120, 255, 255))]


def probability_colours(p) -> np.ndarray:
    """``(..., 3)`` uint8 colours of occupancy probabilities ``p`` on the maps' one scale:
    light at 0 (free), dark at 0.5 (unknown), yellow at 1 (occupied), linear between."""
    p = np.clip(np.asarray(p, np.float64), 0.0, 1.0)[..., None]
    f, u, o = (np.asarray(c, np.float64) for c in (FREE_RGB, UNKNOWN_RGB, OCCUPIED_RGB))
    lo = f + (u - f) * (p / 0.5)
    hi = u + (o - u) * ((p - 0.5) / 0.5)
    return np.round(np.where(p <= 0.5, lo, hi)).astype(np.uint8)


def _prob_classes():
    levels = np.arange(PROB_LEVELS + 1) / PROB_LEVELS
    cols = probability_colours(levels)
    return [rr.AnnotationInfo(id=int(k), label=f"P(occupied) {levels[k]:.3f}", color=(*map(int, cols[k]), 255))
            for k in range(PROB_LEVELS + 1)]


# rerun's ChannelDatatype codes (ImageFormat.channel_datatype) -> NumPy dtypes
_CHANNEL_DTYPES = {6: np.uint8, 7: np.int8, 8: np.uint16, 9: np.int16, 10: np.uint32, 11: np.int32,
                   12: np.uint64, 13: np.int64, 33: np.float16, 34: np.float32, 35: np.float64}


def batcher() -> rr.ChunkBatcherConfig:
    """The recordings' chunk batcher: rows wait until 2 MiB of them are held (or the stream is
    flushed), not 200 ms as by default, so a slow run does not write one small chunk per row."""
    return rr.ChunkBatcherConfig(flush_tick=datetime.timedelta(hours=1), flush_num_bytes=2 * 1024 * 1024)


@dataclasses.dataclass(frozen=True)
class PlotPanel:
    """One time-series panel of :func:`default_blueprint`.

    Attributes:
        name: the panel's title.
        contents: the entity paths (or ``path/**`` patterns) it plots.
        y_range: fixed ``(lo, hi)`` of the y axis (None: fit to the data).
    """

    name: str
    contents: tuple[str, ...]
    y_range: tuple[float, float] | None = None


#: the gate-count panel every map recording has
GATE_PANEL = PlotPanel("gate cases per step (beams)", ("gate/**",))

_MAP_KEY = "light free · yellow occupied · dark unknown"


def default_blueprint(shape: tuple[int, int] | None = None, plots=None, *, truth: bool = True,
                      extra_layers=()) -> rrb.Blueprint:
    """The layout of a map recording: the fused map, the camera and ultrasound layers side by
    side (each with the 1 m grid, the scale bar, the robot, the path and the cones), and below
    them one time-series panel per :class:`PlotPanel` of ``plots`` (default: everything under
    ``metrics`` in one panel, then :data:`GATE_PANEL`).

    Args:
        shape: the maps' ``(H, W)`` in cells: each map view is fixed to the map's extent
            (``rrb.VisualBounds2D``), so it neither zooms onto the robot at the start nor jumps.
        plots: the :class:`PlotPanel` list (the gate panel is not added to a given list).
        truth: the recording draws the ground truth over the fused map (the title says so).
        extra_layers: ``(entity, view name)`` pairs of further map layers (e.g. the forward
            model's maps, :meth:`MapRecorder.log_layer`), each in a view of its own after the
            three.
    """
    extra_layers = tuple(extra_layers)
    layers = ("map/fused", "map/truth", "map/camera", "map/ultrasound") + tuple(e for e, _ in extra_layers)

    def only(*shown):  # everything under map/ (grid, robot, path, cones) but the other layers
        return ["+ map/**", *(f"- {x}" for x in layers if x not in shown)]

    bounds = None
    if shape is not None:
        h, w = (int(v) for v in shape)
        bounds = rrb.VisualBounds2D(x_range=[0.0, float(w)], y_range=[0.0, float(h)])
    maps = rrb.Horizontal(
        rrb.Spatial2DView(name=f"fused map ({_MAP_KEY}{'; blue truth' if truth else ''})", origin="map",
                          contents=only("map/fused", "map/truth"), visual_bounds=bounds),
        rrb.Spatial2DView(name=f"camera layer ({_MAP_KEY})", origin="map",
                          contents=only("map/camera"), visual_bounds=bounds),
        rrb.Spatial2DView(name="ultrasound P(occupied): light 0 · dark 0.5 · yellow 1", origin="map",
                          contents=only("map/ultrasound"), visual_bounds=bounds),
        *(rrb.Spatial2DView(name=f"{title} ({_MAP_KEY})", origin="map", contents=only(entity), visual_bounds=bounds)
          for entity, title in extra_layers),
    )
    panels = [PlotPanel("metrics", ("metrics/**",)), GATE_PANEL] if plots is None else list(plots)
    views = [rrb.TimeSeriesView(name=pl.name, contents=list(pl.contents),
                                axis_y=None if pl.y_range is None else rrb.ScalarAxis(range=pl.y_range),
                                plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True))
             for pl in panels]
    return rrb.Blueprint(rrb.Vertical(maps, rrb.Horizontal(*views), row_shares=[3, 2]), collapse_panels=True)


def distinct_times(step_time, dt: float) -> np.ndarray:
    """Each step's own time (s): a run of ``n`` steps that share an end time ``t`` (the
    sub-steps of one ``dt`` bin, e.g. several camera frames in it) is spread over the bin, at
    ``t - dt + (i + 1) dt / n``; the run's last step keeps ``t``, so the span is unchanged.

    Raises:
        ValueError: for a ``dt`` that is not > 0, or times that go back.
    """
    t = np.asarray(step_time, np.float64).reshape(-1)
    if not (float(dt) > 0):
        raise ValueError(f"dt must be > 0, got {dt!r}")
    if t.size and np.any(np.diff(t) < 0):
        raise ValueError("step_time must not go back")
    out = t.copy()
    if t.size == 0:
        return out
    starts = np.concatenate([[0], np.nonzero(np.diff(t) > 0)[0] + 1])
    ends = np.concatenate([starts[1:], [t.size]])
    for a, b in zip(starts, ends):
        n = b - a
        if n > 1:
            out[a:b] = t[a] - dt + (np.arange(1, n + 1)) * (dt / n)
    return out


class MapRecorder:
    """Writes a fusion run on ``grid`` to a ``.rrd`` file (see the module docs).

    Args:
        path: the ``.rrd`` file to write (its folder is created).
        grid: the fixed 2D :class:`~jaxfusion.Grid` of every logged map.
        truth: optional ``(H, W)`` bool ground-truth mask, logged once (static).
        blueprint: the layout sent with the recording (default :func:`default_blueprint` with
            ``plots``).
        plots: the :class:`PlotPanel` list of the default blueprint.
        application_id, recording_id: rerun identifiers.

    The per-step rows (robot, path, cones, gate counts, metrics) are kept and sent as columns
    (``send_columns``, one chunk per entity and batch of :data:`BATCH_ROWS` rows) when the
    batch is full and at :meth:`close`; the SDK's batcher gathers the maps into chunks of up to
    2 MiB (:func:`batcher`), so the file is near rerun's lower bound of chunks.
    Use as a context manager or call :meth:`close`.
    """

    #: per-step rows held before they are sent as one chunk per entity
    BATCH_ROWS = 8192

    def __init__(self, path, grid: Grid, *, truth=None, blueprint: rrb.Blueprint | None = None, plots=None,
                 application_id: str = "jaxfusion", recording_id: str | None = None):
        self._set_grid(path, grid)
        self._file = PendingFile(self.path)
        try:
            self.rec = rr.RecordingStream(application_id, recording_id=recording_id, batcher_config=batcher())
            self.rec.save(os.fspath(self._file.tmp))
        except BaseException:
            self._file.discard()
            raise
        self._reset_rows()
        try:
            self._log_static(self.rec, truth, blueprint, plots)
            for k, label in enumerate(GATE_LABELS):
                self.style_series(f"gate/{label}", label, GATE_COLOURS[k])
        except BaseException:
            self.rec.disconnect()
            self._file.discard()
            raise

    def _set_grid(self, path, grid: Grid) -> None:
        """The output path and the map grid (checked: a 2D :class:`Grid`)."""
        from jaxfusion.core.grid import Grid  # here, not at the top: reading a recording needs no JAX

        if not isinstance(grid, Grid) or grid.ndim != 2:
            raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
        self.path = os.fspath(path)
        self.grid = grid
        self.shape = tuple(grid.shape)
        self._origin = np.asarray(grid.origin, np.float64)
        self._res = float(grid.resolution)

    def _reset_rows(self) -> None:
        """A recorder that has logged nothing yet: no path, no rows held, no series styles."""
        self._closed = False
        self._path_xy: list[tuple[float, float]] = []
        self._step, self._time = 0, 0.0
        self._rows: dict[str, list] = {}  # entity -> [(step, time, kind, payload)]
        self._n_rows = 0
        self._styles: list[tuple] = []

    def _log_static(self, rec: rr.RecordingStream, truth, blueprint, plots=None) -> None:
        """The annotation contexts, the ground truth, the 1 m grid and scale bar, the series
        styles held (:meth:`style_series`; all static) and the blueprint."""
        rec.log("map", rr.AnnotationContext(_LAYER_CLASSES), static=True)
        rec.log("map/ultrasound", rr.AnnotationContext(_prob_classes()), static=True)
        if truth is not None:
            t = self._flip(_check_map("truth", truth, self.shape, np.bool_)).astype(np.uint8)
            rec.log("map/truth", rr.AnnotationContext(_TRUTH_CLASSES), static=True)
            rec.log("map/truth", rr.SegmentationImage(t, opacity=0.6, draw_order=5.0), static=True)
        self._log_grid(rec)
        for entity, lines in self._styles:
            rec.log(entity, lines, static=True)
        rec.send_blueprint(default_blueprint(self.shape, plots, truth=truth is not None) if blueprint is None
                           else blueprint)

    # -- coordinates -------------------------------------------------------------------------
    def _flip(self, a):
        return np.ascontiguousarray(np.asarray(a)[::-1])

    def to_pixels(self, xy) -> np.ndarray:
        """``(..., 2)`` map points (m) -> ``(..., 2)`` float32 image pixels (north up)."""
        xy = np.asarray(xy, np.float64)
        u = (xy[..., 0] - self._origin[0]) / self._res
        v = self.shape[0] - (xy[..., 1] - self._origin[1]) / self._res
        return np.stack([u, v], axis=-1).astype(np.float32)

    def _log_grid(self, rec: rr.RecordingStream) -> None:
        """The static 1 m grid (``map/grid/lines``) and a 1 m scale bar (``map/grid/scale``)."""
        h, w = self.shape
        x0, y0 = self._origin
        x1, y1 = x0 + w * self._res, y0 + h * self._res
        lines = [[(gx, y0), (gx, y1)] for gx in range(math.ceil(x0), math.floor(x1) + 1)]
        lines += [[(x0, gy), (x1, gy)] for gy in range(math.ceil(y0), math.floor(y1) + 1)]
        if lines:
            rec.log("map/grid/lines", rr.LineStrips2D([self.to_pixels(s) for s in lines], colors=[GRID_RGB],
                                                      radii=rr.Radius.ui_points(0.75), draw_order=10.0),
                    static=True)
        if x1 - x0 >= 1.5 and y1 - y0 >= 0.5:
            bx, by = x0 + 0.1 * (x1 - x0), y0 + 0.05 * (y1 - y0)
            rec.log("map/grid/scale", rr.LineStrips2D([self.to_pixels([(bx, by), (bx + 1.0, by)])],
                                                      colors=[(20, 20, 20)], radii=rr.Radius.ui_points(3.0),
                                                      labels=["1 m"], show_labels=True, draw_order=40.0),
                    static=True)

    def style_series(self, entity: str, name: str, colour, width: float = 2.0) -> None:
        """The legend name, colour and width of the scalar series ``entity`` (static; a
        :class:`SegmentedRecorder` holds it for the assembled file)."""
        lines = rr.SeriesLines(colors=[tuple(int(c) for c in colour)], names=[name], widths=[width])
        self._styles.append((entity, lines))
        if self.rec is not None:
            self.rec.log(entity, lines, static=True)

    # -- logging -----------------------------------------------------------------------------
    def set_time(self, step: int, time_s: float) -> None:
        """Set the ``step`` sequence and the ``time`` duration (s) for what follows."""
        self._step, self._time = int(step), float(time_s)
        self.rec.set_time("step", sequence=self._step)
        self.rec.set_time("time", duration=self._time)

    def _row(self, entity: str, kind: str, payload) -> None:
        self._rows.setdefault(entity, []).append((self._step, self._time, kind, payload))
        self._n_rows += 1
        if self._n_rows >= self.BATCH_ROWS:
            self.flush_rows()

    def flush_rows(self) -> None:
        """Send the per-step rows held so far, one ``send_columns`` chunk per entity."""
        for entity, rows in self._rows.items():
            steps = [r[0] for r in rows]
            times = np.array([r[1] for r in rows], np.float64)
            idx = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=times)]
            kind = rows[0][2]
            if kind == "scalar":
                cols = rr.Scalars.columns(scalars=np.array([r[3] for r in rows], np.float64))
            elif kind == "point":
                cols = rr.Points2D.columns(positions=np.array([r[3] for r in rows], np.float32).reshape(-1, 2),
                                           radii=np.full(len(rows), 3.0, np.float32),
                                           colors=np.tile(np.array(ROBOT_RGB, np.uint8), (len(rows), 1)),
                                           draw_order=np.full(len(rows), 30.0, np.float32))
            elif kind == "arrow":
                o = np.array([r[3][0] for r in rows], np.float32).reshape(-1, 2)
                v = np.array([r[3][1] for r in rows], np.float32).reshape(-1, 2)
                cols = rr.Arrows2D.columns(origins=o, vectors=v, colors=np.tile(np.array(ROBOT_RGB, np.uint8),
                                                                                (len(rows), 1)),
                                           draw_order=np.full(len(rows), 30.0, np.float32))
            else:  # "strips": (strips, colours) per row
                lengths = [len(r[3][0]) for r in rows]
                strips = [s for r in rows for s in r[3][0]]
                colours = np.array([c for r in rows for c in r[3][1]], np.uint8).reshape(-1, 3)
                cols = rr.LineStrips2D.columns(strips=strips, colors=colours).partition(lengths)
            self.rec.send_columns(entity, indexes=idx, columns=cols)
        self._rows.clear()
        self._n_rows = 0

    def log_pose(self, pose, *, path: bool = True) -> None:
        """The robot's ``(x, y, yaw)`` (m, m, rad): a point, a heading arrow, the path so far.

        With ``path=False`` the pose joins the path but the path is not logged (log it with
        :meth:`log_path`, e.g. once per chunk of a long run: each logged path holds every
        point so far)."""
        x, y, yaw = (float(v) for v in np.asarray(pose, np.float64).reshape(3))
        self._path_xy.append((x, y))
        p = self.to_pixels([x, y])
        arrow = np.array([math.cos(yaw), -math.sin(yaw)], np.float32) * (0.3 / self._res)
        self._row("map/robot", "point", p)
        self._row("map/robot/heading", "arrow", (p, arrow))
        if path:
            self.log_path()

    def extend_path(self, xy) -> None:
        """Join ``(K, 2)`` map points (m) to the path without logging anything."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        self._path_xy.extend((float(x), float(y)) for x, y in xy)

    def log_path(self) -> None:
        """The path so far (``map/path``); nothing while it is empty."""
        if self._path_xy:
            self._row("map/path", "strips", ([self.to_pixels(self._path_xy)], [ROBOT_RGB]))

    def log_beams(self, x, y, yaw, fov, radius, gate) -> None:
        """The step's ultrasound cones and the count of each gate case, for a step with readings.

        Args:
            x, y, yaw, fov: ``(B,)`` sensor poses and opening angles (m, m, rad, rad).
            radius: ``(B,)`` cone radius (m), e.g. the reading (max range for no echo); a NaN
                radius is a slot without a reading (padding): neither counted nor drawn;
                an infinite one is counted, not drawn.
            gate: ``(B,)`` int gate case (0 none, 1 A, 2 B, 3 C), as :class:`StepInfo.gate`.

        A step without readings logs nothing, so the viewer keeps showing the last step's cones
        and counts instead of an empty frame.
        """
        x, y, yaw, fov, r = (np.asarray(v, np.float64).reshape(-1) for v in (x, y, yaw, fov, radius))
        g = np.asarray(gate).reshape(-1).astype(np.int64)
        reading = ~np.isnan(r)
        if not reading.any():
            return
        for k, label in enumerate(GATE_LABELS):
            self._row(f"gate/{label}", "scalar", float(np.sum(g[reading] == k)))
        ok = np.isfinite(r)
        from jaxfusion.viz.png import cone_polygon

        strips = [self.to_pixels(cone_polygon(*v)) for v in zip(x[ok], y[ok], yaw[ok], fov[ok], r[ok])]
        if strips:
            self._row("map/cones", "strips", (strips, [GATE_COLOURS[c] for c in g[ok]]))

    def log_maps(self, costmap, camera_layer, us_prob) -> None:
        """The fused costmap and camera layer (``(H, W)`` uint8, 0 / 254 / 255) and the
        ultrasound probabilities (``(H, W)`` float32, logged as classes of 1 / :data:`PROB_LEVELS`
        on the maps' colour scale), all indexed ``[iy, ix]``."""
        cost = _check_map("costmap", costmap, self.shape, np.uint8)
        cam = _check_map("camera_layer", camera_layer, self.shape, np.uint8)
        prob = _check_map("us_prob", us_prob, self.shape, np.float32)
        self.rec.log("map/fused", rr.SegmentationImage(self._flip(cost), draw_order=0.0))
        self.rec.log("map/camera", rr.SegmentationImage(self._flip(cam), draw_order=0.0))
        q = np.round(np.clip(np.nan_to_num(prob, nan=0.5), 0.0, 1.0) * PROB_LEVELS).astype(np.uint8)
        self.rec.log("map/ultrasound", rr.SegmentationImage(self._flip(q), draw_order=0.0))

    def log_layer(self, entity: str, costmap) -> None:
        """A further map layer ``entity`` (under ``map/``; ``(H, W)`` uint8, 0 free / 254
        occupied / 255 unknown, indexed ``[iy, ix]``), on the costmap's colours."""
        if not entity.startswith("map/"):
            raise ValueError(f"entity must lie under map/, got {entity!r}")
        cost = _check_map(entity, costmap, self.shape, np.uint8)
        self.rec.log(entity, rr.SegmentationImage(self._flip(cost), draw_order=0.0))

    def log_unknown_maps(self) -> None:
        """Every map all unknown (costmap 255, probability 0.5): the start of a run."""
        u = np.full(self.shape, 255, np.uint8)
        self.log_maps(u, u, np.full(self.shape, 0.5, np.float32))

    def log_metrics(self, metrics: dict, prefix: str = "metrics") -> None:
        """Every finite number of a nested dict as ``prefix/key/subkey`` scalars."""
        for key, value in metrics.items():
            name = f"{prefix}/{key}"
            if isinstance(value, dict):
                self.log_metrics(value, name)
            elif isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
                if math.isfinite(float(value)):
                    self._row(name, "scalar", float(value))

    def close(self) -> str:
        """Send the rows held, flush, close the file and move it into place; returns the path."""
        if not self._closed:
            self._closed = True
            self.flush_rows()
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
        grid, truth, blueprint, plots, application_id: as :class:`MapRecorder`.
        segments: the folder of the segments (created).
        recording_id: rerun's recording id of the assembled file (default ``path``'s stem, so
            that a resumed run writes the same id).
    """

    def __init__(self, path, grid: Grid, segments, *, truth=None, blueprint: rrb.Blueprint | None = None,
                 plots=None, application_id: str = "jaxfusion", recording_id: str | None = None):
        self._set_grid(path, grid)
        self.segments = pathlib.Path(segments)
        self.segments.mkdir(parents=True, exist_ok=True)
        if truth is not None:
            truth = _check_map("truth", truth, self.shape, np.bool_)
        self._truth, self._blueprint, self._plots = truth, blueprint, plots
        self._app, self._rid = application_id, recording_id or pathlib.Path(self.path).stem
        self.rec = None
        self._seg: tuple[int, PendingFile, int] | None = None  # (index, pending .rrd, path length at begin)
        self._reset_rows()
        for k, label in enumerate(GATE_LABELS):
            self.style_series(f"gate/{label}", label, GATE_COLOURS[k])

    def segment_path(self, i: int) -> pathlib.Path:
        """Segment ``i``'s ``.rrd`` file (its ``.npz`` note has the same stem)."""
        return self.segments / f"seg-{int(i):06d}.rrd"

    def begin_segment(self, i: int) -> None:
        """Start segment ``i``: what is logged from now on goes to it (an open, uncommitted
        segment is discarded)."""
        self.discard_segment()
        pending = PendingFile(self.segment_path(i))
        try:
            self.rec = rr.RecordingStream(self._app, recording_id=self._rid, batcher_config=batcher())
            self.rec.save(os.fspath(pending.tmp))
        except BaseException:
            pending.discard()
            raise
        self._rows, self._n_rows = {}, 0
        self._seg = (int(i), pending, len(self._path_xy))

    def commit_segment(self, note: dict | None = None) -> pathlib.Path:
        """Close the open segment and move it into place, with its ``.npz`` (the path points it
        added and ``note``, a JSON-able dict given back by :meth:`restore`); returns its path."""
        if self._seg is None:
            raise ValueError(f"{self.path}: no segment is open")
        i, pending, n0 = self._seg
        self.flush_rows()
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
            self._rows, self._n_rows = {}, 0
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
            rec = rr.RecordingStream(self._app, recording_id=self._rid, batcher_config=batcher())
            rec.save(os.fspath(out.tmp))
            try:
                self._log_static(rec, self._truth, self._blueprint, self._plots)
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
                if entity == "map/ultrasound" and arch == "SegmentationImage":
                    img = img.astype(np.float32) / np.float32(PROB_LEVELS)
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


def blueprint_views(path) -> list[dict]:
    """The views of the blueprint a ``.rrd`` file carries: ``[{"name", "class" ("2D", "3D",
    "TimeSeries", ...), "origin", "contents": [entity path patterns]}]`` sorted by name
    (empty without a blueprint).

    Raises:
        RecordingError: naming the file when it is missing or does not load.
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such recording")
    views: dict[str, dict] = {}
    try:
        reader = RrdReader(os.fspath(p))
        for store in reader.blueprints():
            for chunk in reader.stream(store=store):
                ent = str(chunk.entity_path).strip("/").split("/")
                if len(ent) < 2 or ent[0] != "view":
                    continue
                rb = chunk.to_record_batch()
                v = views.setdefault(ent[1], {"name": None, "class": None, "origin": None, "contents": []})
                for col, key in (("ViewBlueprint:display_name", "name"), ("ViewBlueprint:class_identifier", "class"),
                                 ("ViewBlueprint:space_origin", "origin"), ("ViewContents:query", "contents")):
                    if col in rb.schema.names:
                        val = rb.column(col).to_pylist()[-1]
                        v[key] = list(val) if key == "contents" else (val[0] if val else None)
    except Exception as e:
        raise _not_loading(p, e) from None
    return sorted(views.values(), key=lambda v: str(v["name"]))

def step_times(path, sequence: str = "step") -> dict[int, set]:
    """``{step: {time (s), ...}}`` over every row of a ``.rrd`` file that has both the
    ``sequence`` timeline (``step``; ``batch`` in the lake survey's) and ``time``."""
    out: dict[int, set] = {}
    for _, rb in _chunks(path):
        names = rb.schema.names
        if sequence in names and "time" in names:
            n = rb.num_rows
            for s, t in zip(_index(rb, sequence, n, np.int64), _index(rb, "time", n, np.float64)):
                out.setdefault(int(s), set()).add(round(float(t), 9))
    return out


def recording_problems(path, sequence: str = "step") -> list[str]:
    """What would make a recording hard to read, as sentences (empty: none): a step of the
    ``sequence`` timeline logged at more than one ``time``, a ``time`` shared by several steps
    (the viewer shows only one of them), and a blueprint view whose contents name no entity of
    the recording."""
    problems = []
    st = step_times(path, sequence)
    for s in sorted(k for k, v in st.items() if len(v) > 1):
        problems.append(f"step {s} is logged at {len(st[s])} times: {sorted(st[s])[:4]}")
    by_time: dict[float, list] = {}
    for s, ts in st.items():
        for t in ts:
            by_time.setdefault(t, []).append(s)
    for t in sorted(k for k, v in by_time.items() if len(v) > 1):
        problems.append(f"time {t:g} s is shared by steps {sorted(by_time[t])[:6]}")
    entities = {e.lstrip("/") for e in _inspect(path)["entities"]}
    for v in blueprint_views(path):
        origin = (v["origin"] or "/").strip("/")
        for pat in v["contents"]:
            q = pat.replace("$origin", origin).strip("/")
            if q.startswith("+ "):
                q = q[2:]
            if q.startswith("- "):
                continue
            if q.endswith("**"):
                base = q[:-2].rstrip("/")
                ok = base == "" or any(e == base or e.startswith(base + "/") for e in entities)
            else:
                ok = q in entities
            if not ok:
                problems.append(f"view {v['name']!r} shows {pat!r}, which names no entity of the recording")
    return problems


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


__all__ = ["GATE_COLOURS", "GATE_LABELS", "KIND_COLOURS", "PROB_LEVELS", "PlotPanel", "GATE_PANEL",
           "probability_colours", "distinct_times", "blueprint_views", "step_times", "recording_problems", "batcher",
           "default_blueprint", "MapRecorder", "SegmentedRecorder", "cone_radius", "Series", "RecordingError",
           "read_recording", "inspect_recording"]
