"""Calibration from the user's own logs: ``jaxfusion calibrate ultrasound LOG... --reference REF``.

The path from a recording to a fit, with an honest report of what the data identify:

1. :func:`read_reference` reads the known layout of the room: a ``map_server`` map (its
   ``.yaml`` and image, as ``jaxfusion export --format occupancy-grid`` writes them) or a
   ``.map.npz``; :func:`camera_reference` instead builds the logs' own depth-camera layer with
   the fusion pipeline (ultrasound off) and keeps only the cells the camera observed.
2. :func:`read_log_readings` reads every ultrasound reading of a jaxfusion log with its sensor's
   map-frame pose (the robot pose, linearly interpolated at the reading's time, composed with
   the sensor's mounting pose) and marks the last ``holdout`` fraction of the log's time span
   as held out.  A sensor is a ``sensor_id`` (``TOPIC:FRAME_ID`` for a converted bag); the same
   id in several logs is one sensor.
3. :func:`calibrate_logs` fits, on the readings that are not held out, the beam-mixture range
   model of every sensor (:func:`calib.fit_range_model`, BFGS, against the reference's
   occupied cells as line segments, each ray's first surface looked up in a ray table cast once
   per reading at 0.5 deg bearings, :func:`calib.expected_range_table`) and then the inverse model of the mapper in use
   (Levenberg-Marquardt, against the reference's empirical occupancy around the echoes), per
   sensor at its own fitted opening angle (``sensors`` in the params file; the mapper takes
   a per-sensor model with a per-beam sensor index) and for all sensors at once (their tables
   added up, bearings in units of each sensor's half-angle, at the median fitted angle:
   ``inverse_model`` and ``fov``, for sensors the file does not name).  Every table comes from
   one pass over the readings (:func:`calib.occupancy_tables`), every fit from one ``vmap``
   (:func:`calib.fit_inverse_models`).  It then scores the default against the calibrated models
   on the held-out readings: the range model's log-likelihood per reading, and the map those
   readings build (:func:`jaxfusion.integrate_sequential` on the reference's grid, occupied
   where the log-odds are above 0, free below) against the reference: occupied and free IoU
   and false positives (cells the map marks occupied where the reference is free), counted
   in the reference's known cells that either map observed.

Bad input raises :class:`CalibrationInputError` (a ``ValueError``) naming the file and what is
missing; a fit that fails is reported in :attr:`LogCalibration.failed`, never raised.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tempfile

import numpy as np

from jaxfusion.codes import FREE_COST, LETHAL
from jaxfusion.core.update import stack_models

from ._beam_mixture import (
    PARAM_NAMES,
    TABLE_STEP_DEG,
    beam_mixture,
    expected_range,
    fit_range_model,
    log_likelihood,
    range_data,
    ray_table_of,
    segments_from_occupancy,
)
from ._inverse import fit_inverse_models, occupancy_tables
from ._params_io import model_to_params
from ._result import FitResult

#: fraction of each log's time span held out by default (the last 30 %)
HOLDOUT = 0.3
#: the widest opening angle a mapper is given (rad); a fit at the range model's bound (180 deg) is cut here
MAX_MAP_FOV = math.radians(170.0)
#: the inverse models ``--model`` may name
INVERSE_MODELS = ("ForouherGaussian", "TextbookModel", "LeeSonarModel")


class CalibrationInputError(ValueError):
    """Input that cannot be calibrated as given: the message names the file and what is missing."""


@dataclasses.dataclass(frozen=True)
class Reference:
    """A reference map on a 2D grid (row ``i`` at ``y = origin[1] + (i + 0.5) * resolution``).

    Attributes:
        occupied, free: ``(H, W)`` bool; cells in neither are unknown.
        origin: ``(2,)`` corner of cell ``(0, 0)`` (m).
        resolution: cell size (m).
        source: the file read, or ``"camera"``.
        frame: the frame the map declares (``frame_id`` of a map YAML, ``frame`` or the EPSG code
            of a ``.npz``), or None.
    """

    occupied: np.ndarray
    free: np.ndarray
    origin: np.ndarray
    resolution: float
    source: str
    frame: str | None = None

    @property
    def known(self) -> np.ndarray:
        return self.occupied | self.free

    @property
    def grid(self):
        from jaxfusion.core.grid import make_grid

        return make_grid(tuple(float(v) for v in self.origin), self.resolution, self.occupied.shape)

    def inside(self, x, y) -> np.ndarray:
        """Bool mask of the points ``(x, y)`` (m) inside the map's extent."""
        h, w = self.occupied.shape
        fx = (np.asarray(x) - self.origin[0]) / self.resolution
        fy = (np.asarray(y) - self.origin[1]) / self.resolution
        return (fx >= 0) & (fx < w) & (fy >= 0) & (fy < h)

    def cell(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(row, col, inside)`` of the points ``(x, y)`` (m); row and col clipped into the grid."""
        h, w = self.occupied.shape
        c = np.floor((np.asarray(x) - self.origin[0]) / self.resolution).astype(np.int64)
        r = np.floor((np.asarray(y) - self.origin[1]) / self.resolution).astype(np.int64)
        ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        return np.clip(r, 0, h - 1), np.clip(c, 0, w - 1), ok

    def describe(self) -> dict:
        return {"source": self.source, "frame": self.frame, "origin": [float(v) for v in self.origin],
                "resolution": float(self.resolution), "shape": list(self.occupied.shape),
                "occupied_cells": int(self.occupied.sum()), "free_cells": int(self.free.sum())}


def _reference_from_costmap(d: dict, source: str) -> Reference:
    cm = np.asarray(d["costmap"])
    frame = None
    if "frame" in d:
        frame = str(np.asarray(d["frame"]))
    elif "epsg" in d:
        frame = f"EPSG:{int(np.asarray(d['epsg']))}"
    elif "crs" in d:
        frame = str(np.asarray(d["crs"]))
    occ = cm == LETHAL
    if not occ.any():
        raise CalibrationInputError(f"{source}: the reference map has no occupied cell (costmap value {LETHAL})")
    return Reference(occupied=occ, free=cm == FREE_COST, origin=np.asarray(d["origin"], np.float64).reshape(-1)[:2],
                     resolution=float(np.asarray(d["resolution"]).reshape(-1)[0]), source=source, frame=frame)


def read_reference(path) -> Reference:
    """Read a reference map: a ``map_server`` ``.yaml`` (with its image) or a ``.map.npz``.

    Raises:
        CalibrationInputError: naming the file, for another kind of file, an unreadable map or
            a map without occupied cells.
    """
    from jaxfusion.io.maps import load_map, load_occupancy_grid

    p = pathlib.Path(path)
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            d = load_occupancy_grid(p)
        elif p.suffix.lower() == ".npz":
            d = load_map(p)
        else:
            raise CalibrationInputError(f"{p}: a reference is a map_server map (.yaml + image), a .map.npz "
                                        f"or 'camera'; this file is neither")
    except CalibrationInputError:
        raise
    except ValueError as e:
        raise CalibrationInputError(str(e)) from None
    return _reference_from_costmap(d, str(p))


@dataclasses.dataclass(frozen=True)
class LogReadings:
    """The ultrasound readings of one log, in the map frame.

    Attributes:
        path: the log.
        t: ``(K,)`` float64 s since the log's first stamp.
        sensor: ``(K,)`` object array of sensor ids.
        x, y, yaw: ``(K,)`` float64 sensor poses in the map frame (m, m, rad).
        range, min_range, max_range, fov: ``(K,)`` float64 as logged (m; rad).
        held_out: ``(K,)`` bool: in the last ``holdout`` fraction of the log's time span.
        metadata: the log's manifest metadata.
    """

    path: str
    t: np.ndarray
    sensor: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    range: np.ndarray
    min_range: np.ndarray
    max_range: np.ndarray
    fov: np.ndarray
    held_out: np.ndarray
    metadata: dict

    def select(self, mask) -> LogReadings:
        m = np.asarray(mask, bool)
        kw = {f.name: (getattr(self, f.name)[m] if isinstance(getattr(self, f.name), np.ndarray) else getattr(self, f.name))
              for f in dataclasses.fields(self)}
        return LogReadings(**kw)

    def __len__(self) -> int:
        return int(self.t.size)


def _check_holdout(holdout) -> float:
    h = float(holdout)
    if not (0.0 <= h < 1.0):
        raise ValueError(f"holdout must lie in [0, 1), got {holdout!r}")
    return h


def read_log_readings(path, *, holdout: float = HOLDOUT) -> LogReadings:
    """Every ultrasound / sonar / infrared range reading of the jaxfusion log ``path`` with its
    sensor's map-frame pose (see the module docs).

    Raises:
        CalibrationInputError: naming the log, for a log that cannot be opened, one without robot
            poses or without range readings.
        ValueError: for ``holdout`` outside [0, 1).
    """
    from jaxfusion.frames import compose_mount
    from jaxfusion.io.log import open_log

    h = _check_holdout(holdout)
    p = pathlib.Path(path)
    if not p.exists():
        raise CalibrationInputError(f"{p}: no such log")
    try:
        log = open_log(p)
        poses = log.read("poses")
        rng = log.read("ranges")
    except (ValueError, OSError, KeyError) as e:
        raise CalibrationInputError(" ".join(str(e).split())) from None
    if len(poses) == 0:
        raise CalibrationInputError(f"{p}: the log has no robot poses (table poses is empty); a calibration "
                                    "needs the sensor poses in the reference's frame")
    if len(rng) == 0:
        raise CalibrationInputError(f"{p}: the log has no range readings (table ranges is empty)")
    t0 = float(min(poses.t[0], rng.t[0]))
    pt, t = poses.t - t0, rng.t - t0
    yaw_u = np.unwrap(poses.yaw)
    if len(pt) == 1:
        rx, ry, ryaw = (np.full(t.shape, v[0]) for v in (poses.x, poses.y, yaw_u))
    else:
        rx, ry, ryaw = np.interp(t, pt, poses.x), np.interp(t, pt, poses.y), np.interp(t, pt, yaw_u)
    s = log.sensors
    mounts = {sid: s.pose(sid) for sid in s.sensor_id}
    m = np.array([mounts[sid] for sid in rng.sensor_id], np.float64).reshape(-1, 6)
    sp = compose_mount(np.stack([rx, ry, ryaw], 1), m[:, [0, 1, 3]])
    span = float(t.max() - t.min())
    cut = float(t.min()) + (1.0 - h) * span
    held = (t >= cut) if h > 0 else np.zeros(t.shape, bool)
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    return LogReadings(path=str(p), t=t, sensor=np.asarray(rng.sensor_id, object), x=sp[:, 0], y=sp[:, 1],
                       yaw=(sp[:, 2] + np.pi) % (2 * np.pi) - np.pi, range=f64(rng.range),
                       min_range=f64(rng.min_range), max_range=f64(rng.max_range), fov=f64(rng.fov), held_out=held,
                       metadata=dict(log.metadata))


def check_frames(readings: LogReadings, ref: Reference) -> None:
    """Refuse a reference in another frame than the log's poses.

    The log's frame is its metadata's ``map_frame`` (or ``frame``); a geo-referenced log
    carries ``epsg``.  A reference that declares an EPSG code (a terrain map, say) against a log
    in a local frame, or two declared frames that differ, is refused.

    Raises:
        CalibrationInputError: naming the reference and the log, and both frames.
    """
    md = readings.metadata
    log_frame = md.get("map_frame", md.get("frame"))
    log_epsg = md.get("epsg")
    if ref.frame is None:
        return
    if ref.frame.startswith("EPSG:"):
        if log_epsg is None or f"EPSG:{int(log_epsg)}" != ref.frame:
            raise CalibrationInputError(
                f"{ref.source}: the reference is in {ref.frame} (projected, geo-referenced) but the poses of "
                f"{readings.path} are in {'EPSG:' + str(log_epsg) if log_epsg is not None else 'a local map frame'}; "
                "give a reference in the log's frame")
        return
    if log_frame is not None and str(log_frame) != ref.frame:
        raise CalibrationInputError(f"{ref.source}: the reference is in frame {ref.frame!r} but the poses of "
                                    f"{readings.path} are in frame {str(log_frame)!r}; give a reference in the "
                                    "log's frame")


#: camera references already built in this process, by the logs' files (see :func:`camera_reference`)
_CAMERA_REFERENCES: dict = {}
_CAMERA_REFERENCES_KEPT = 4


def _files_key(p: pathlib.Path) -> tuple:
    """What identifies a log's contents: every file under it, with its size and mtime."""
    p = p.resolve()
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else ([p] if p.exists() else [])
    return (str(p),) + tuple((str(f.relative_to(p)) if f != p else "", f.stat().st_size, f.stat().st_mtime_ns)
                             for f in files)


def camera_reference(logs, *, resolution: float = 0.05, dt: float = 0.1) -> Reference:
    """The logs' own depth-camera layer as a reference: each log replayed through the fusion
    pipeline with the ultrasound off (:func:`jaxfusion.fusion_params` ``use_ultrasound=False``)
    on one fixed grid around all their poses; occupied where a camera layer marks a cell, free
    where one observed it and none marks it; every other cell (glass the camera sees through,
    anything out of its view) unknown.

    Built once per process for the same logs (the same files, sizes and modification times),
    resolution and ``dt``: a second call (``calibrate_logs(..., "camera")`` after a look at the
    reference, say) returns the first one's :class:`Reference`, its arrays read-only.

    Raises:
        CalibrationInputError: naming the log, for a log without camera frames, or when the
            camera layer marks no cell.
    """
    try:
        key = (tuple(_files_key(pathlib.Path(p)) for p in logs), float(resolution), float(dt))
    except OSError:
        key = None
    if key is not None and key in _CAMERA_REFERENCES:
        return _CAMERA_REFERENCES[key]
    ref = _camera_reference(logs, resolution=resolution, dt=dt)
    for a in (ref.occupied, ref.free, ref.origin):
        a.flags.writeable = False
    if key is not None:
        while len(_CAMERA_REFERENCES) >= _CAMERA_REFERENCES_KEPT:
            _CAMERA_REFERENCES.pop(next(iter(_CAMERA_REFERENCES)))
        _CAMERA_REFERENCES[key] = ref
    return ref


def _camera_reference(logs, *, resolution: float, dt: float) -> Reference:
    import jaxfusion as jf
    from jaxfusion.io.log import open_log
    from jaxfusion.replay.driver import grid_around, replay

    paths = [pathlib.Path(p) for p in logs]
    xs, ys, rmax = [], [], 0.5
    for p in paths:
        try:
            lg = open_log(p)
            poses = lg.read("poses")
        except (ValueError, OSError, KeyError) as e:
            raise CalibrationInputError(" ".join(str(e).split())) from None
        if lg.num_rows("clouds") == 0 and lg.num_rows("depth_images") == 0:
            raise CalibrationInputError(f"{p}: --reference camera needs depth-camera frames, and the log has none "
                                        "(tables clouds and depth_images are empty)")
        if len(poses) == 0:
            raise CalibrationInputError(f"{p}: the log has no robot poses (table poses is empty)")
        xs.append(poses.x)
        ys.append(poses.y)
        if lg.num_rows("ranges"):
            rmax = max(rmax, float(np.max(lg.read("ranges").max_range)))
    grid = grid_around(np.concatenate(xs), np.concatenate(ys), resolution, rmax + 0.5)
    params = jf.fusion_params(resolution=resolution, max_range=rmax, use_ultrasound=False, rolling=False)
    with tempfile.TemporaryDirectory():
        res = replay([str(p) for p in paths], params, dt=dt, grid=grid)
    if res.failed:
        src, err = res.failed[0]
        raise CalibrationInputError(" ".join(str(err).split()))
    occ = np.zeros(grid.shape, bool)
    known = np.zeros(grid.shape, bool)
    for i in range(len(res.names)):
        mm = res.merged(params, log=i)
        occ |= np.asarray(mm.camera_occupied)
        known |= np.asarray(mm.known)
    if not occ.any():
        raise CalibrationInputError(f"{paths[0]}: the camera layer marks no cell; nothing to calibrate against")
    return Reference(occupied=occ, free=known & ~occ, origin=np.asarray(grid.origin[:2], np.float64),
                     resolution=float(grid.resolution), source="camera", frame=None)


# ---- the calibration ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SensorFit:
    """One sensor's range-model fit: its id, its readings, the fit and the identification notes."""

    sensor_id: str
    n_fit: int
    n_held_out: int
    fit: FitResult
    notes: dict


@dataclasses.dataclass(frozen=True)
class LogCalibration:
    """What :func:`calibrate_logs` found.

    Attributes:
        sensors: one :class:`SensorFit` per sensor (the range model).
        inverse: the :class:`calib.InverseFit` of the mapper's model fitted to all sensors at
            once (at their median opening angle), or None when no echo was left to fit it on.
        per_sensor: ``{sensor id: (InverseFit, fov)}``: each sensor's own inverse model, fitted
            at its own opening angle, and the opening angle its beams are mapped with (rad).
        fov: the opening angle the calibrated mapper uses (rad).
        counts: readings read, inside the reference's extent, used (camera-observed), fitted, held out.
        held_out: the held-out figures, default against calibrated (see the module docs).
        failed: ``[(what, message, parameters at failure)]`` for every fit that did not succeed.
        doc: the calibration JSON (:func:`calib.save_params` layout) with ``calibration``
            recording the logs, the reference and the held-out figures.
        timings: ``{stage: (wall s, CPU s)}`` of the stages, in order: ``read_logs``,
            ``reference``, ``ray_table``, ``range_fit``, ``occupancy_tables`` (the inverse
            model's empirical tables), ``inverse_model`` (its fits), ``held_out``.
    """

    sensors: list
    inverse: object
    fov: float
    counts: dict
    held_out: dict
    failed: list
    doc: dict
    timings: dict = dataclasses.field(default_factory=dict)
    per_sensor: dict = dataclasses.field(default_factory=dict)

    def report(self) -> str:
        """The per-sensor tables, the inverse-model table and the held-out comparison, as printed."""
        return "\n".join(_report_lines(self))


#: a fitted range scale below this marks a degenerate range fit (see :func:`_identification`)
DEGENERATE_SCALE = 0.5


def _identification(fit: FitResult, i: int) -> dict:
    """Per parameter of row ``i``: "" (identified), "at bound" or "not identified (...)"."""
    out = {}
    names = list(fit.names)
    row = np.asarray(fit.params)[i]
    sigma = float(row[names.index("sigma")]) if "sigma" in names else math.inf
    # a range scale far below 1 is a degenerate optimum: the reading no longer follows the range
    # expected from the reference, so the cone's geometry says nothing about the sensor
    degenerate = "scale" in names and float(row[names.index("scale")]) < DEGENERATE_SCALE
    for j, n in enumerate(names):
        v = float(row[j])
        e = float(np.asarray(fit.stderr)[i, j])
        if degenerate and n in ("fov", "scale", "bias"):
            out[n] = f"not identified (degenerate fit: range scale < {DEGENERATE_SCALE})"
        elif n == "fov" and v > math.radians(175.0):
            out[n] = "at bound (180 deg)"
        elif n == "fov" and v < math.radians(1.0):
            out[n] = "at bound (0 deg)"
        elif n.startswith("w_") and v < 1e-3:
            out[n] = "at bound (0)"
        elif not math.isfinite(e):
            out[n] = "not identified (singular curvature)"
        elif n == "bias" and e > sigma:
            # a bias near 0 is a result, not a failure: it is unpinned when its error exceeds the range noise
            out[n] = "not identified (stderr > range noise)"
        elif e > abs(v) and n != "bias":
            out[n] = "not identified (stderr > value)"
        else:
            out[n] = ""
    return out


def _model(name: str):
    import jaxfusion as jf

    if name not in INVERSE_MODELS:
        raise ValueError(f"model must be one of {INVERSE_MODELS}, got {name!r}")
    return {"ForouherGaussian": jf.ForouherGaussian, "TextbookModel": jf.TextbookModel,
            "LeeSonarModel": jf.LeeSonarModel}[name]()


def _map(ref: Reference, model, fov, r: LogReadings, sensor=None):
    """Log-odds map of readings ``r`` on the reference's grid (the mapper, sequentially); with
    ``sensor``, ``model`` is per sensor (:func:`jaxfusion.core.update.stack_models`) and
    ``fov`` per reading."""
    import jaxfusion as jf

    grid = ref.grid
    fov = np.minimum(np.asarray(fov, np.float64), MAX_MAP_FOV)
    if len(r) == 0:
        return np.asarray(jf.empty_logodds(grid))
    cfg = jf.make_config(ref.resolution, float(np.max(r.max_range)), float(np.max(fov)), model)
    beams = jf.make_beams(r.x, r.y, r.yaw, r.range, min_range=r.min_range, max_range=r.max_range, fov=fov)
    lo, _ = jf.integrate_sequential(cfg, grid, model, beams, jf.empty_logodds(grid), sensor=sensor)
    return np.asarray(lo)


def _agreement(ref: Reference, maps: dict) -> dict:
    """Occupied / free IoU and false positives of each log-odds map against the reference, in the
    reference's known cells that some map observed."""
    seen = np.zeros(ref.occupied.shape, bool)
    for lo in maps.values():
        seen |= np.abs(lo) > 1e-6
    within = seen & ref.known
    out = {}
    for tag, lo in maps.items():
        occ, free = (lo > 1e-6) & within, (lo < -1e-6) & within
        ro, rf = ref.occupied & within, ref.free & within
        iou = lambda a, b: float(np.sum(a & b) / max(np.sum(a | b), 1))  # noqa: E731
        out[tag] = {"occupied_iou": iou(occ, ro), "free_iou": iou(free, rf),
                    "false_positive_cells": int(np.sum(occ & rf)), "occupied_cells": int(occ.sum()),
                    "cells_scored": int(within.sum())}
    return out


def _mean_ll(mixture_rows: np.ndarray, sensors: list, r: LogReadings, seg, fov_of) -> tuple[float, int]:
    """Mean log-likelihood per reading of ``r`` under per-sensor mixtures (rows in PARAM_NAMES order)."""
    import jax.numpy as jnp

    tot, n = 0.0, 0
    for i, sid in enumerate(sensors):
        sel = (r.sensor == sid) & ~np.isnan(r.range)
        if not sel.any():
            continue
        row = mixture_rows[i]
        m = beam_mixture(**{k: float(row[j]) for j, k in enumerate(PARAM_NAMES)})
        f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
        mu = expected_range(jnp.float32(fov_of(i) / 2), f32(r.x[sel]), f32(r.y[sel]), f32(r.yaw[sel]), seg)
        ll = np.asarray(log_likelihood(m, mu, f32(r.range[sel]), float(r.min_range[sel][0]),
                                       float(r.max_range[sel][0])))
        tot += float(np.sum(ll))
        n += int(sel.sum())
    return (tot / n if n else float("nan")), n


def _camera_observed(ref: Reference, r: LogReadings) -> np.ndarray:
    """Readings whose end point (the echo, or max range for no echo) lies in a cell the camera observed."""
    end = np.where(np.isfinite(r.range) & (r.range < r.max_range), r.range, r.max_range)
    end = np.where(np.isnan(end), r.max_range, end)
    ex, ey = r.x + end * np.cos(r.yaw), r.y + end * np.sin(r.yaw)
    row, col, ok = ref.cell(ex, ey)
    return ok & ref.known[row, col]


def calibrate_logs(logs, reference, *, holdout: float = HOLDOUT, model: str = "ForouherGaussian",
                   max_steps: int = 200, camera_resolution: float = 0.05) -> LogCalibration:
    """Fit the range model of every sensor and the mapper's inverse model on the logs' readings
    that are not held out, and score default against calibrated on the held-out ones (see the
    module docs).

    Args:
        logs: jaxfusion log directories.
        reference: a :class:`Reference`, a path for :func:`read_reference`, or ``"camera"``
            (:func:`camera_reference`: readings are used only where their end point lies in a
            cell the camera observed).
        holdout: fraction of each log's time span, at its end, held out of the fit (0: none,
            and no held-out figures).
        model: the mapper's inverse model, one of :data:`INVERSE_MODELS`.
        max_steps: the BFGS and Levenberg-Marquardt step limits.
        camera_resolution: the camera reference's cell size (m).

    Raises:
        CalibrationInputError: naming the file, for a log or reference that cannot be read, a
            reference in another frame, or no reading inside the reference's extent.
        ValueError: for a bad ``holdout``, ``model`` or ``max_steps``.
    """
    h = _check_holdout(holdout)
    start = _model(model)
    if isinstance(max_steps, bool) or int(max_steps) < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    paths = [str(p) for p in logs]
    if not paths:
        raise ValueError("logs must name at least one log")
    timings = {}
    with _Stage(timings, "read_logs"):
        per_log = [read_log_readings(p, holdout=h) for p in paths]
    with _Stage(timings, "reference"):
        if isinstance(reference, Reference):
            ref = reference
        elif str(reference) == "camera":
            ref = camera_reference(paths, resolution=camera_resolution)
        else:
            ref = read_reference(reference)
    counts = {"read": 0, "inside_reference": 0, "camera_observed": None, "fitted": 0, "held_out": 0}
    kept = []
    for r in per_log:
        check_frames(r, ref)
        inside = ref.inside(r.x, r.y)
        counts["read"] += len(r)
        counts["inside_reference"] += int(inside.sum())
        if not inside.any():
            raise CalibrationInputError(
                f"{r.path}: none of its {len(r)} readings was taken inside the reference's extent ({ref.source}: "
                f"x {ref.origin[0]:.2f}..{ref.origin[0] + ref.occupied.shape[1] * ref.resolution:.2f} m, "
                f"y {ref.origin[1]:.2f}..{ref.origin[1] + ref.occupied.shape[0] * ref.resolution:.2f} m; "
                f"its sensors are at x {np.min(r.x):.2f}..{np.max(r.x):.2f}, y {np.min(r.y):.2f}..{np.max(r.y):.2f} m)")
        r = r.select(inside)
        if ref.source == "camera":
            obs = _camera_observed(ref, r)
            counts["camera_observed"] = (counts["camera_observed"] or 0) + int(obs.sum())
            r = r.select(obs)
        kept.append(r)
    allr = _concat(kept)
    if len(allr) == 0:
        raise CalibrationInputError(f"{paths[0]}: no reading ends in a cell the camera observed; nothing to fit")
    train, held = allr.select(~allr.held_out), allr.select(allr.held_out)
    counts["fitted"], counts["held_out"] = len(train), len(held)
    if len(train) == 0:
        raise CalibrationInputError(f"{paths[0]}: every reading inside the reference is held out; lower --holdout")
    sensors = sorted(set(train.sensor.tolist()))
    seg = segments_from_occupancy(ref.occupied, ref.origin, ref.resolution)

    # 1. the range model, per sensor (one vmapped BFGS per range interval)
    rows = np.zeros((len(sensors), len(PARAM_NAMES)))
    ses = np.full((len(sensors), len(PARAM_NAMES)), np.nan)
    sensor_fits, failed = [], []
    groups = {}
    for i, sid in enumerate(sensors):
        sel = train.sensor == sid
        key = (float(np.min(train.min_range[sel])), float(np.max(train.max_range[sel])))
        groups.setdefault(key, []).append(i)
    fits = {}
    for (lo, hi), idx in groups.items():
        ids = [sensors[i] for i in idx]
        sel = np.isin(train.sensor, ids)
        sidx = np.asarray([ids.index(s) for s in train.sensor[sel]], np.int32)
        data = range_data(sidx, train.x[sel], train.y[sel], train.yaw[sel], train.range[sel], min_range=lo,
                          max_range=hi, n_sensors=len(ids))
        fov0 = float(np.median(train.fov[sel]))
        # first surfaces from a ray table cast once for all the group's sensors (an occupancy
        # map has hundreds of cell edges)
        with _Stage(timings, "ray_table") as st:
            table = st.done(ray_table_of(data, seg, step_deg=TABLE_STEP_DEG))
        # the data-driven start only (a grid of opening angles, 8-130 deg, with the robust bias
        # and noise of each): a second start from the logged angle would double the cost
        with _Stage(timings, "range_fit") as st:
            fit = st.done(fit_range_model(data, seg, init=beam_mixture(fov=fov0), max_steps=int(max_steps),
                                          starts="grid", table=table))
        for k, i in enumerate(idx):
            fits[i] = (fit, k)
    range_json = {}
    for i, sid in enumerate(sensors):
        fit, k = fits[i]
        one = FitResult(names=fit.names, units=fit.units, params=fit.params[k:k + 1], stderr=fit.stderr[k:k + 1],
                        result=fit.result[k:k + 1], steps=fit.steps[k:k + 1], loss=fit.loss[k:k + 1], n=fit.n[k:k + 1])
        rows[i], ses[i] = np.asarray(one.params)[0], np.asarray(one.stderr)[0]
        notes = _identification(one, 0)
        sensor_fits.append(SensorFit(sensor_id=sid, n_fit=int(np.sum(train.sensor == sid)),
                                     n_held_out=int(np.sum(held.sensor == sid)), fit=one, notes=notes))
        msg = one.messages()[0]
        if msg != "successful":
            failed.append((f"range model, sensor {sid}", msg, {n: float(v) for n, v in zip(one.names, rows[i])}))
        range_json[sid] = dict(one.to_json(), identification=notes)

    # 2. the inverse model of the mapper: of each sensor at its own fitted opening angle, and of
    # all sensors at once (their tables added up, bearings in units of each sensor's half-angle,
    # mapped at the median angle); every table from one pass over the readings, every fit
    # under one vmap
    tables_stage = _Stage(timings, "occupancy_tables").__enter__()
    fov_range = float(np.clip(np.median(rows[:, 0]), math.radians(1.0), MAX_MAP_FOV))
    uses_width = model != "ForouherGaussian"
    fov_s = np.clip(rows[:, 0], math.radians(1.0), MAX_MAP_FOV)
    sidx = np.searchsorted(np.asarray(sensors, object), train.sensor).astype(np.int32)
    inv, per_inv = None, {}
    try:
        tables = occupancy_tables(ref.grid, ref.occupied, _beams(train, fov_s[sidx]), sidx, len(sensors), d_min=-1.0,
                                  d_max=max(0.2, 2 * ref.resolution), n_theta=4, mask=ref.known,
                                  pooled_half=fov_range / 2)
    except ValueError as e:
        tables = [None] * (len(sensors) + 1)
        failed.append(("inverse model", " ".join(str(e).split()), {}))
    tables_stage.__exit__(None, None, None)
    inverse_stage = _Stage(timings, "inverse_model").__enter__()
    have = [i for i, t in enumerate(tables) if t is not None]
    if not have:
        failed.append(("inverse model", "beams hold no echo (HIT) whose cone meets the reference's known cells", {}))
    fits_inv = fit_inverse_models([tables[i] for i in have], start, max_steps=int(max_steps)) if have else []
    for i, f in zip(have, fits_inv):
        pooled = i == len(sensors)
        msg = f.fit.messages()[0]
        if msg != "successful":
            failed.append((f"inverse model ({model})" + ("" if pooled else f", sensor {sensors[i]}"), msg,
                           {n: float(v) for n, v in zip(f.fit.names, np.asarray(f.fit.params))}))
        f = _inside_bounds(f)
        fov_i = min(float(2 * f.width), MAX_MAP_FOV) if uses_width else float(fov_range if pooled else fov_s[i])
        if pooled:
            inv, fov_cal = f, fov_i
        else:
            per_inv[sensors[i]] = (f, fov_i)
    if inv is None:
        fov_cal = fov_range
    for i in sorted(set(range(len(sensors))) - set(have)):
        failed.append((f"inverse model, sensor {sensors[i]}", "no echo whose cone meets the reference's known "
                       "cells; the sensor keeps the all-sensor model", {}))
    inverse_stage.__exit__(None, None, None)

    # 3. held out: default against calibrated
    held_fig = {}
    held_stage = _Stage(timings, "held_out").__enter__()
    if len(held):
        default_rows = np.zeros_like(rows)
        for i, sid in enumerate(sensors):
            d = beam_mixture(fov=float(np.median(allr.fov[allr.sensor == sid])))
            default_rows[i] = [float(getattr(d, n)) for n in PARAM_NAMES]
        ll_d, n_ll = _mean_ll(default_rows, sensors, held, seg, lambda i: default_rows[i, 0])
        ll_c, _ = _mean_ll(rows, sensors, held, seg, lambda i: rows[i, 0])
        fov_default = float(np.median(held.fov))
        maps = {"default": _map(ref, start, fov_default, held)}
        fov_deg = {"default": math.degrees(fov_default)}
        if inv is not None:
            # each held-out reading mapped with its sensor's own inverse model and opening angle
            # (the all-sensor model where a sensor has none)
            models = [per_inv.get(sid, (inv, fov_cal))[0].model for sid in sensors]
            fovs = np.array([per_inv.get(sid, (inv, fov_cal))[1] for sid in sensors])
            hidx = np.searchsorted(np.asarray(sensors, object), held.sensor).astype(np.int32)
            known = np.isin(held.sensor, np.asarray(sensors, object))
            h2 = held.select(known)
            maps["calibrated"] = _map(ref, stack_models(models), fovs[hidx[known]], h2, sensor=hidx[known])
            fov_deg["calibrated"] = float(np.degrees(np.median(fovs[hidx[known]]))) if known.any() else math.nan
        held_fig = {"readings": n_ll, "log_likelihood_per_reading": {"default": ll_d, "calibrated": ll_c},
                    "map": _agreement(ref, maps), "fov_deg": fov_deg}
    held_stage.__exit__(None, None, None)

    doc = {"fov": fov_cal,
           "range_model": {"sensors": [{n: float(v) for n, v in zip(PARAM_NAMES, row)} for row in rows],
                           "sensor_ids": sensors},
           "fits": {"range_model": range_json},
           "calibration": {"logs": paths, "reference": ref.describe(), "holdout": h, "model": model,
                           "readings": counts, "held_out": held_fig,
                           "failed": [{"fit": w, "message": m, "parameters": p} for w, m, p in failed]}}
    if inv is not None:
        doc["inverse_model"] = model_to_params(inv.model)
        doc["fits"]["inverse_model"] = inv.fit.to_json()
    if per_inv:
        doc["sensors"] = {sid: {"fov": fv, "inverse_model": model_to_params(f.model)} for sid, (f, fv) in per_inv.items()}
        doc["fits"]["inverse_model_per_sensor"] = {sid: f.fit.to_json() for sid, (f, _) in per_inv.items()}
    return LogCalibration(sensors=sensor_fits, inverse=inv, fov=fov_cal, counts=counts, held_out=held_fig,
                          failed=failed, doc=doc, timings=timings, per_sensor=per_inv)


class _Stage:
    """Adds a stage's wall and CPU seconds to ``timings[name]`` (``done`` blocks on a result, so
    that the work JAX dispatched is counted in the stage that did it)."""

    def __init__(self, timings: dict, name: str):
        self.timings, self.name = timings, name

    def __enter__(self):
        import time

        self.t, self.c = time.perf_counter(), time.process_time()
        return self

    def done(self, value):
        import jax

        return jax.block_until_ready(value)

    def __exit__(self, *exc):
        import time

        w, c = self.timings.get(self.name, (0.0, 0.0))
        self.timings[self.name] = (w + time.perf_counter() - self.t, c + time.process_time() - self.c)
        return False


def _inside_bounds(inv):
    """The fitted inverse model with every value that ended exactly on a bound of its open interval
    moved 0.1 % of the interval inside (the mapper and the params file refuse a value on a bound,
    e.g. ``amp_free = 0.5``); the fit's record keeps the value it reached."""
    import equinox as eqx
    import jax.numpy as jnp

    from jaxfusion.core.models import check_model

    try:
        check_model(inv.model)
        return inv
    except ValueError:
        pass
    m = inv.model
    for name, (lo, hi) in zip(inv.fit.names, inv.fit.bounds):
        if not hasattr(m, name):
            continue
        v = float(getattr(m, name))
        span = (hi - lo) if math.isfinite(hi) else 1.0
        nv = min(max(v, lo + 1e-3 * span), hi - 1e-3 * span) if math.isfinite(hi) else max(v, lo + 1e-6)
        if nv != v:
            m = eqx.tree_at(lambda q: getattr(q, name), m, jnp.float32(nv))
    check_model(m)
    return type(inv)(model=m, width=inv.width, fit=inv.fit)


def _beams(r: LogReadings, fov):
    import jaxfusion as jf

    return jf.make_beams(r.x, r.y, r.yaw, r.range, min_range=r.min_range, max_range=r.max_range,
                         fov=np.asarray(fov, np.float64))


def _concat(parts: list) -> LogReadings:
    if len(parts) == 1:
        return parts[0]
    kw = {}
    for f in dataclasses.fields(LogReadings):
        vals = [getattr(p, f.name) for p in parts]
        kw[f.name] = np.concatenate(vals) if isinstance(vals[0], np.ndarray) else vals[0]
    kw["path"] = ", ".join(p.path for p in parts)
    return LogReadings(**kw)


_SHOW = {"fov": ("deg", 180 / math.pi), "sigma": ("m", 1.0), "scale": ("", 1.0), "bias": ("m", 1.0),
         "lambda_short": ("1/m", 1.0), "w_hit": ("", 1.0), "w_short": ("", 1.0), "w_max": ("", 1.0),
         "w_rand": ("", 1.0)}


def _inverse_lines(inv, title: str) -> list[str]:
    """An inverse-model fit's table: value, standard error, "at bound / not identified"."""
    out = [title, f"{'parameter':<17} {'value':>10} {'stderr':>10}  note"]
    for j, name in enumerate(inv.fit.names):
        v, e = float(np.asarray(inv.fit.params)[j]), float(np.asarray(inv.fit.stderr)[j])
        side = {1: "upper", -1: "lower"}.get(int(inv.fit.pinned(name)))
        note = f"at its {side} bound {inv.fit.bounds[j][1 if side == 'upper' else 0]:.4g} (not identified)" \
            if side else ("not identified (singular curvature)" if not math.isfinite(e) else "")
        es = f"{e:10.4f}" if math.isfinite(e) else f"{'nan':>10}"
        out.append(f"{name:<17} {v:10.4f} {es}  {note}")
    out.append(f"optimistix: {inv.fit.messages()[0]} ({int(inv.fit.steps)} steps)")
    return out


def _report_lines(c: LogCalibration) -> list[str]:
    n = c.counts
    out = [f"readings: {n['read']} read, {n['inside_reference']} inside the reference's extent"
           + (f", {n['camera_observed']} ending in cells the camera observed" if n["camera_observed"] is not None else "")
           + f"; {n['fitted']} fitted, {n['held_out']} held out"]
    for s in c.sensors:
        out.append(f"\n== sensor {s.sensor_id}: beam-mixture range model (BFGS), {s.n_fit} readings fitted, "
                   f"{s.n_held_out} held out ==")
        out.append(f"{'parameter':<14} {'value':>11} {'stderr':>11}  note")
        p, e = np.asarray(s.fit.params)[0], np.asarray(s.fit.stderr)[0]
        for j, name in enumerate(s.fit.names):
            unit, k = _SHOW[name]
            es = f"{e[j] * k:11.4f}" if math.isfinite(float(e[j])) else f"{'nan':>11}"
            out.append(f"{name + (' ' + unit if unit else ''):<14} {p[j] * k:11.4f} {es}  {s.notes[name]}")
        out.append(f"optimistix: {s.fit.messages()[0]} ({int(np.asarray(s.fit.steps)[0])} steps)")
    inv = c.inverse
    if inv is not None:
        out.extend(_inverse_lines(inv, f"\n== inverse model {type(inv.model).__name__} (Levenberg-Marquardt, all "
                                       f"sensors, {int(inv.fit.n)} occupancy bins) =="))
        out.append(f"all-sensor opening angle: {math.degrees(c.fov):.2f} deg (fov and inverse_model in the params "
                   "file: what replay --params maps a sensor the file does not name with)")
    for sid, (f, fov) in c.per_sensor.items():
        out.extend(_inverse_lines(f, f"\n== sensor {sid}: inverse model {type(f.model).__name__} (Levenberg-Marquardt, "
                                     f"{int(f.fit.n)} occupancy bins) =="))
        out.append(f"opening angle mapped with: {math.degrees(fov):.2f} deg")
    if c.per_sensor:
        out.append("\nreplay --params maps each sensor named under sensors in the params file with its own inverse "
                   "model and opening angle")
    ho = c.held_out
    if ho:
        ll = ho["log_likelihood_per_reading"]
        out.append(f"\n== held out ({ho['readings']} readings, the last part of each log by time): default vs calibrated ==")
        out.append(f"range model log-likelihood per reading: default {ll['default']:.4f}, calibrated {ll['calibrated']:.4f}")
        out.append(f"{'map':<11} {'fov deg':>8} {'occ IoU':>8} {'free IoU':>8} {'FP cells':>9} {'occupied':>9} {'scored':>8}")
        for tag, m in ho["map"].items():
            out.append(f"{tag:<11} {ho['fov_deg'][tag]:8.2f} {m['occupied_iou']:8.3f} {m['free_iou']:8.3f} "
                       f"{m['false_positive_cells']:9d} {m['occupied_cells']:9d} {m['cells_scored']:8d}")
    else:
        out.append("\nno readings held out (--holdout 0): no held-out figures")
    for what, msg, params in c.failed:
        ps = ", ".join(f"{k} {v:.4g}" for k, v in params.items())
        out.append(f"FIT FAILED ({what}): {msg}" + (f"; parameters at failure: {ps}" if ps else ""))
    return out


__all__ = ["HOLDOUT", "MAX_MAP_FOV", "INVERSE_MODELS", "CalibrationInputError", "Reference", "read_reference",
           "camera_reference", "LogReadings", "read_log_readings", "check_frames", "SensorFit", "LogCalibration",
           "calibrate_logs"]
