"""Lee et al.'s terrain pipeline ("Development of Advanced Sonar Sensor Model for Underwater
Terrain Mapping based on Occupancy Grids"): soundings or scanned pings in, a 3D occupancy grid
and its terrain out.

* :func:`map_pings`: the step every pipeline shares, a survey's pings into a 3D map in
  consecutive batches (:func:`jaxfusion.underwater.sonar3d.integrate_survey_3d`), optionally
  calling back after each batch.
* :func:`survey_terrain`: the paper's pipeline for a mechanically scanned pencil beam (the
  simulated lake of :mod:`jaxfusion.sim.lake`): the straight-segment filter
  (:func:`straight_segments`, the paper drops the turns), ``p_confidence`` from each ping's
  echo profile, the 3D update, the grid terrain, the raw and the grid points.
* :func:`soundings_terrain`: a 3D occupancy grid from down-looking soundings (position, depth,
  optional heading and ``p_confidence``), then the grid terrain
  (:func:`jaxfusion.underwater.terrain.terrain_from_grid`).  Coordinates are UTM metres minus a
  round offset (so that float32 keeps centimetres); the offset and the EPSG code travel with the
  result for export (:mod:`jaxfusion.io.geotiff`, :func:`jaxfusion.io.maps.save_terrain`).
* :func:`humminbird_terrain`: the Lake Powell Humminbird recording; each ping's echo profile
  gives ``p_confidence`` (:func:`jaxfusion.underwater.acoustics.sonar_confidence`: sandstone bottom,
  Francois-Garrison fresh-water absorption at the beam's frequency, source level calibrated as
  the 95th percentile of the absorption- and reflection-corrected evidence, so that a typical
  strong echo scores 1).
* :func:`nmea_terrain`: an NMEA-0183 depth log (no echo profile: ``p_confidence = 1``), in a
  window of the track (a 26 km passage does not fit a fine 3D grid): by default the square
  around the place where the track comes back to itself most often.
* :func:`track_crossings`: pairs of soundings close in space, from different lines (files) or
  from one line far apart in time, the number of distinct crossings they rest on, and the raw
  and grid depth differences there (the self-consistency check the data's README asks for).
* :func:`jaxfusion.underwater.survey.survey_files_terrain`: a survey of many files (and tide and
  draft reduction) to one grid, on top of these.

How good a terrain is (the paper's Table 4) is :mod:`jaxfusion.eval.terrain`'s business.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxfusion import _validate as V
from jaxfusion.core.beams import Beams, ReadingCounts, make_beams
from jaxfusion.core.grid import Grid, make_grid
from jaxfusion.core.models import LeeSonarModel, SensorModel
from jaxfusion.core.update import empty_logodds
from jaxfusion.io.geo import to_local_metres
from jaxfusion.underwater.scan import MechanicalScan, ping_confidence, raw_points
from jaxfusion.underwater.sonar3d import (
    Sonar3DConfig,
    _check_batch,
    integrate_batched_3d,
    integrate_survey_3d,
    make_sonar_config,
)
from jaxfusion.underwater.terrain import occupied_points, terrain_from_grid


def map_pings(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams, *, batch: int = 2048,
              on_batch=None) -> tuple[np.ndarray, ReadingCounts]:
    """A survey's pings into a 3D map that starts at the prior: consecutive batches of
    ``batch`` pings, each batch's increments summed, then clamped.

    Args:
        config, grid, model: as :func:`jaxfusion.underwater.sonar3d.integrate_batched_3d`.
        beams: the ``B`` pings in time order.
        batch: pings summed before each clamp (a positive int).
        on_batch: optional ``on_batch(i, grid, logodds, sl)`` called after batch ``i`` with the
            map so far (a JAX array) and ``sl``, the ``(b,)`` indices into ``beams`` of the
            batch's pings (for visualisation).  Without it the batches run in one call
            (:func:`~jaxfusion.underwater.sonar3d.integrate_survey_3d`); with it one call each
            (:func:`~jaxfusion.underwater.sonar3d.integrate_batched_3d`), to the same map.

    Returns:
        ``(logodds, counts)``: the ``(D, H, W)`` float32 map (NumPy) and the reading kinds of
        all ``B`` pings.

    Raises:
        ValueError: as :func:`~jaxfusion.underwater.sonar3d.integrate_survey_3d`.
    """
    L = empty_logodds(grid, config.prior)
    if on_batch is None:
        L, counts = integrate_survey_3d(config, grid, model, beams, L, batch=batch)
        return np.asarray(L), counts
    batch = min(_check_batch(batch), max(beams.n, 1))
    counts = ReadingCounts.zeros()
    host = {f: np.asarray(getattr(beams, f)) for f in beams.__dataclass_fields__}  # slices on the host
    for i, s0 in enumerate(range(0, beams.n, batch)):
        sl = np.arange(s0, min(s0 + batch, beams.n))
        pad = batch - len(sl)
        # the last batch is padded to the others' size with NaN readings of zero opening (IGNORED,
        # they touch no cell, and are taken off the count), so every batch runs one compiled shape
        part = Beams(**{f: _pad_tail(v[s0:s0 + batch], pad, np.nan if f == "range" else 0.0) for f, v in host.items()})
        L, c = integrate_batched_3d(config, grid, model, part, L)
        counts = counts + ReadingCounts(c.hit, c.no_echo, c.too_close, c.ignored - pad)
        on_batch(i, grid, L, sl)
    return np.asarray(L), counts


def _pad_tail(v, pad: int, fill: float):
    """``v`` with ``pad`` entries of ``fill`` appended (``v`` itself when ``pad`` is 0)."""
    if not pad:
        return v
    return np.concatenate([v, np.full((pad,) + v.shape[1:], fill, v.dtype)])


def straight_segments(heading, t, *, max_rate_rad_s: float = 0.05, window_s: float = 2.0) -> np.ndarray:
    """Keep pings on straight segments: the heading changes less than ``max_rate_rad_s`` over a
    centred window of ``window_s`` seconds (unwrapped heading, so a line at +-pi is straight).

    Returns:
        ``(P,)`` bool mask.

    Raises:
        ValueError: for mismatched shapes or a non-positive rate or window.
    """
    h = np.unwrap(np.asarray(heading, np.float64))
    tt = np.asarray(t, np.float64)
    if h.shape != tt.shape or h.ndim != 1:
        raise ValueError(f"heading and t must be 1D of the same shape, got {h.shape} and {tt.shape}")
    if not (max_rate_rad_s > 0 and window_s > 0):
        raise ValueError(f"max_rate_rad_s and window_s must be > 0, got {max_rate_rad_s!r}, {window_s!r}")
    lo = np.searchsorted(tt, tt - window_s / 2)
    hi = np.minimum(np.searchsorted(tt, tt + window_s / 2, side="right") - 1, len(tt) - 1)
    span = np.maximum(tt[hi] - tt[lo], 1e-9)
    rate = np.abs(h[hi] - h[lo]) / span
    return rate < max_rate_rad_s


def course_over_ground(x, y, *, min_step_m: float = 5.0) -> np.ndarray:
    """Heading (rad, counter-clockwise from east, unwrapped) of a track from its positions.

    The track is cut into steps of at least ``min_step_m`` (GPS jitter of a slow or stopped
    boat would otherwise read as turning); each step's direction is placed at its middle
    sounding and interpolated in between.  A track that never moves ``min_step_m`` is straight
    (heading 0).

    Args:
        x, y: ``(K,)`` finite positions (m) in track order.

    Raises:
        ValueError: for mismatched shapes or a non-positive ``min_step_m``.
    """
    xx, yy = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if xx.shape != yy.shape or xx.ndim != 1:
        raise ValueError(f"x and y must be 1D of the same shape, got {xx.shape} and {yy.shape}")
    step = V.positive("min_step_m", min_step_m)
    anchors = [0]
    for i in range(1, len(xx)):
        a = anchors[-1]
        if math.hypot(xx[i] - xx[a], yy[i] - yy[a]) >= step:
            anchors.append(i)
    if len(anchors) < 2:
        return np.zeros(len(xx))
    a = np.asarray(anchors)
    h = np.unwrap(np.arctan2(np.diff(yy[a]), np.diff(xx[a])))
    mid = (a[:-1] + a[1:]) / 2.0
    return np.interp(np.arange(len(xx), dtype=np.float64), mid, h)


@dataclasses.dataclass(frozen=True)
class SurveyMap:
    """The result of :func:`survey_terrain`.

    Attributes:
        grid: the 3D grid; logodds: its ``(D, H, W)`` map (NumPy float32).
        keep: ``(P,)`` bool, pings kept by the straight-segment filter with a finite range.
        confidence: ``(P,)`` ``p_confidence`` of every ping.
        raw: ``(K, 3)`` raw sonar points of the kept pings (m).
        grid_points: ``(M, 3)`` centres of the occupied cells (m).
        terrain: ``(H, W)`` elevation of the occupied surface (m, NaN where unobserved).
        counts: reading kinds integrated (:meth:`jaxfusion.ReadingCounts.as_dict`).
    """

    grid: Grid
    logodds: np.ndarray
    keep: np.ndarray
    confidence: np.ndarray
    raw: np.ndarray
    grid_points: np.ndarray
    terrain: np.ndarray
    counts: dict


def survey_terrain(pings, scan: MechanicalScan, *, heading, t, extent_xy, max_depth_m: float,
                   resolution: float = 0.1, threshold: float = 0.7, batch: int = 4096, on_batch=None) -> SurveyMap:
    """Lee et al.'s pipeline on a mechanically scanned survey: the straight-segment filter,
    ``p_confidence`` from the echo profiles, the 3D log-odds update with
    :class:`jaxfusion.LeeSonarModel`, the grid terrain, the raw and the grid points.

    Args:
        pings: ``P`` pings with the fields of :class:`jaxfusion.sim.lake.Pings`: beam poses
            ``bx, by, bz, yaw, pitch`` ``(P,)`` (m, rad), ``range_m`` ``(P,)`` (m; not finite:
            no echo), ``profile`` ``(P, N)`` echo strength every ``spacing_m`` (m),
            ``reflection_c`` ``(P,)`` the bottom's ``|C|`` and ``source_level``.
        scan: the sonar head (openings, ranges and largest tilt).
        heading, t: ``(P,)`` measured vehicle heading (rad) and ping times (s), for the
            straight-segment filter.
        extent_xy: ``(width, height)`` (m) of the surveyed area ``[0, width] x [0, height]``;
            max_depth_m: its deepest point (m); the grid spans both, 1 m deeper.
        resolution: cell size (m).
        threshold: the occupancy probability a cell must exceed to count as terrain: above a
            single weak (low-confidence) mark, below a single confident one.
        batch, on_batch: as :func:`map_pings` (``sl`` indexes ``pings``).

    Raises:
        ValueError: as :func:`straight_segments` and :func:`map_pings`.
    """
    keep = straight_segments(heading, t) & np.isfinite(pings.range_m)
    r_eff = np.where(np.isfinite(pings.range_m), pings.range_m, 0.0)
    conf = np.asarray(ping_confidence(pings.profile, r_eff, spacing_m=pings.spacing_m, bottom=pings.reflection_c,
                                      source_level=pings.source_level))
    D = int(math.ceil((max_depth_m + 1.0) / resolution))
    H = int(math.ceil(extent_xy[1] / resolution))
    W = int(math.ceil(extent_xy[0] / resolution))
    grid = make_grid((0.0, 0.0, -D * resolution), resolution, (D, H, W))
    model = LeeSonarModel()
    fov, fov_v = math.radians(scan.fov_deg), math.radians(scan.fov_v_deg)
    # GPS / compass noise tilts nothing: the head's tilt is the scan angle
    cfg = make_sonar_config(resolution, scan.max_range_m, fov, fov_v, model, max_tilt=scan.max_tilt + 1e-3)
    idx = np.nonzero(keep)[0]
    beams = make_beams(pings.bx[idx], pings.by[idx], pings.yaw[idx], pings.range_m[idx], z=pings.bz[idx],
                       pitch=pings.pitch[idx], min_range=scan.min_range_m, max_range=scan.max_range_m, fov=fov,
                       fov_v=fov_v, confidence=np.clip(conf[idx], 0, 1))
    cb = None if on_batch is None else (lambda i, g, L, sl: on_batch(i, g, L, idx[sl]))
    L, counts = map_pings(cfg, grid, model, beams, batch=batch, on_batch=cb)
    raw = raw_points(pings.bx[keep], pings.by[keep], pings.bz[keep], pings.yaw[keep], pings.pitch[keep],
                     pings.range_m[keep])
    terrain, _ = terrain_from_grid(grid, L, threshold=threshold)
    return SurveyMap(grid=grid, logodds=L, keep=keep, confidence=conf, raw=raw,
                     grid_points=occupied_points(grid, L, threshold=threshold), terrain=terrain,
                     counts=counts.as_dict())


@dataclasses.dataclass(frozen=True)
class TerrainResult:
    """A terrain grid built from soundings.

    Attributes:
        grid: the 3D :class:`jaxfusion.Grid` (local metres: UTM minus ``offset``).
        logodds: ``(D, H, W)`` float32 map.
        depth: ``(H, W)`` float32 grid terrain depth (m, positive down), NaN where unobserved.
        x, y: ``(K,)`` local positions (m) of the soundings used; raw_depth: ``(K,)`` (m).
        t: ``(K,)`` time (s); confidence: ``(K,)`` ``p_confidence`` used.
        offset: ``(2,)`` UTM easting / northing (m) of local ``(0, 0)``.
        epsg: EPSG code of the UTM zone.
        crs_wkt: WKT of the projected CRS.
        coverage_m2: observed grid columns times the cell area; raw_coverage_m2: columns holding
            at least one sounding.
        summary: what the reader and the quality step did (echo-sounder paths: ``format``,
            the counts of :func:`jaxfusion.underwater.quality.clean_soundings`, ``no_position``,
            ``outside_window``, ``time``, and the reader's damage counts); empty otherwise.
            :func:`survey_files_terrain`: ``sources`` (one such dict per file, plus
            ``outside_tide`` and ``above_datum``), ``total`` (their counts summed), ``datum``
            (:func:`jaxfusion.underwater.datum.reduce_to_datum`'s settings and ``text``),
            ``frame`` and ``skipped_files``.
        line: ``(K,)`` int, the index into ``sources`` of the file each sounding came from
            (all 0 for a single recording); track crossings pair soundings by it.
        sources: the recordings read, in order (``str`` paths).
    """

    grid: Grid
    logodds: np.ndarray
    depth: np.ndarray
    x: np.ndarray
    y: np.ndarray
    raw_depth: np.ndarray
    t: np.ndarray
    confidence: np.ndarray
    offset: np.ndarray
    epsg: int
    crs_wkt: str
    coverage_m2: float
    raw_coverage_m2: float
    summary: dict = dataclasses.field(default_factory=dict)
    line: np.ndarray | None = None
    sources: tuple = ()

    def __post_init__(self):
        if self.line is None:
            object.__setattr__(self, "line", np.zeros(np.shape(self.x), np.int64))
        if np.shape(self.line) != np.shape(self.x):
            raise ValueError(f"line must have x's shape {np.shape(self.x)}, got {np.shape(self.line)}")

    def depth_at(self, x, y) -> np.ndarray:
        """Grid terrain depth (m) at local ``(x, y)`` (nearest column; NaN outside / unobserved)."""
        g = self.grid
        o = np.asarray(g.origin, np.float64)
        ix = np.floor((np.asarray(x) - o[0]) / g.resolution).astype(int)
        iy = np.floor((np.asarray(y) - o[1]) / g.resolution).astype(int)
        H, W = self.depth.shape
        ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        out = np.full(np.shape(ix), np.nan)
        out[ok] = self.depth[iy[ok], ix[ok]]
        return out


class GridTooLargeError(ValueError):
    """A terrain grid over ``max_cells``, with what would make it fit.

    Attributes:
        cells, max_cells: the grid's cell count and the limit; shape: its ``(D, H, W)``.
        resolution: the cell size asked for (m).
        coarser_m: the finest cell size (m, a round value) whose grid fits, None if none does.
        window_m: the largest square window (m) of the track whose grid fits at ``resolution``,
            None where none does or a window does not apply.
    """

    def __init__(self, cells, max_cells, shape, resolution, coarser_m, window_m):
        self.cells, self.max_cells, self.shape = int(cells), int(max_cells), tuple(shape)
        self.resolution, self.coarser_m, self.window_m = float(resolution), coarser_m, window_m
        super().__init__(self.advice())

    def advice(self, resolution: str = "resolution=", window: str = "window_m=", max_cells: str = "max_cells=",
               unit: str = " m") -> str:
        """The message, naming the settings as ``resolution`` / ``window`` / ``max_cells`` say
        (the CLI passes its flags)."""
        D, H, W = self.shape
        ways = []
        if self.coarser_m is not None:
            ways.append(f"coarser cells ({resolution}{self.coarser_m:g}{unit} or more)")
        if self.window_m is not None:
            ways.append(f"a smaller window ({window}{self.window_m:g}{unit} or less)")
        ways.append(f"a larger limit ({max_cells}{self.cells} or more)")
        how = ", ".join(ways[:-1]) + (" or " if len(ways) > 1 else "") + ways[-1]
        return (f"the grid would hold {self.cells} cells ({D} deep x {H} x {W} at {self.resolution:g} m cells), "
                f"over the limit of {self.max_cells}; use {how}")


#: Round cell sizes (m) tried by ``resolution="auto"`` and the grid-too-large advice.
_NICE_RES = tuple(sorted({round(k * 0.05, 2) for k in range(1, 21)} | {round(k * 0.25, 2) for k in range(5, 21)}
                         | {float(k) for k in range(6, 51)}))


def _grid_shape(x, y, d, res, fov_deg, transducer_depth_m, margin_m, extent=None):
    """``(D, H, W, x0, y0, max_range)`` of the grid :func:`soundings_terrain` builds; ``extent``
    optionally caps the soundings' ``(width, height)`` (m), for a window."""
    max_d = float(np.max(d)) + transducer_depth_m
    max_range = float(np.max(d)) * 1.1 + 0.5
    pad = margin_m + max_range * math.tan(math.radians(fov_deg) / 2)
    ex, ey = float(np.ptp(x)), float(np.ptp(y))
    if extent is not None:
        ex, ey = min(ex, extent[0]), min(ey, extent[1])
    x0, y0 = np.min(x) - pad, np.min(y) - pad
    W = int(math.ceil((ex + 2 * pad) / res))
    H = int(math.ceil((ey + 2 * pad) / res))
    D = int(math.ceil((max_d * 1.15 + 1.0) / res))
    return D, H, W, x0, y0, max_range


def _fitting_resolution(x, y, d, fov_deg, transducer_depth_m, margin_m, max_cells, at_least):
    for r in _NICE_RES:
        if r + 1e-9 >= at_least:
            D, H, W, *_ = _grid_shape(x, y, d, r, fov_deg, transducer_depth_m, margin_m)
            if D * H * W <= max_cells:
                return r
    return None


def _fitting_window(x, y, d, res, fov_deg, transducer_depth_m, margin_m, max_cells):
    def fits(w):
        D, H, W, *_ = _grid_shape(x, y, d, res, fov_deg, transducer_depth_m, margin_m, extent=(w, w))
        return D * H * W <= max_cells
    big = max(float(np.ptp(x)), float(np.ptp(y)))
    if not fits(0.0) or big <= 0:
        return None
    lo, hi = 0.0, big
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    step = 10.0 if lo >= 20 else 1.0
    w = math.floor(lo / step) * step
    return w if w > 0 else None


def auto_resolution(x, y, depth, *, fov_deg: float = 20.0, max_cells: int = 40_000_000,
                    transducer_depth_m: float = 0.0, margin_m: float = 3.0) -> tuple[float, str]:
    """The cell size ``resolution="auto"`` picks for soundings, and why (one line of text).

    The rule, from the depth range, the beam footprint and the track spacing:

    1. footprint: a cone of full angle ``fov_deg`` at depth ``d`` lights a disc of diameter
       ``2 d tan(fov/2)``; a disc of diameter ``f`` always holds a cell centre of a square grid
       of cells no larger than ``f / sqrt(2)``.  With ``d`` the 10th-percentile depth, cells of
       ``r_foot = sqrt(2) d10 tan(fov/2)`` give a column to (nearly) every sounding but the
       shallowest tenth, and to those too wherever neighbouring cones overlap.
    2. track spacing: cells finer than half the median step between consecutive soundings
       leave gaps along the track and buy nothing, so ``r = max(r_foot, step / 2, 0.05 m)``,
       rounded down to a round value (0.05 m steps below 1 m).
    3. depth range and extent: if that grid (the deepest sounding sets its depth, the track its
       width) holds more than ``max_cells`` cells, the next round value that fits.

    Args:
        x, y: ``(K,)`` positions (m); depth: ``(K,)`` depths (m), finite and positive.
        fov_deg, max_cells, transducer_depth_m, margin_m: as :func:`soundings_terrain`.

    Returns:
        ``(resolution_m, why)``.

    Raises:
        GridTooLargeError: when no round cell size up to 50 m fits ``max_cells``.
    """
    x, y, d = (np.asarray(v, np.float64) for v in (x, y, depth))
    d10 = float(np.percentile(d, 10))
    foot = 2 * d10 * math.tan(math.radians(fov_deg) / 2)
    r_foot = foot / math.sqrt(2)
    steps = np.hypot(np.diff(x), np.diff(y))
    steps = steps[steps > 0]
    step = float(np.median(steps)) if len(steps) else 0.0
    want = max(r_foot, step / 2, 0.05)
    r = max([v for v in _NICE_RES if v <= want + 1e-9] or [0.05])
    why = (f"auto: 10th-percentile depth {d10:.2f} m, {fov_deg:g} deg cone footprint {foot:.2f} m -> cells <= "
           f"{r_foot:.2f} m so each cone holds a cell centre; along-track step {step:.2f} m")
    fit = _fitting_resolution(x, y, d, fov_deg, transducer_depth_m, margin_m, max_cells, r)
    if fit is None:
        D, H, W, *_ = _grid_shape(x, y, d, r, fov_deg, transducer_depth_m, margin_m)
        raise GridTooLargeError(D * H * W, max_cells, (D, H, W), r, None,
                                _fitting_window(x, y, d, r, fov_deg, transducer_depth_m, margin_m, max_cells))
    if fit > r + 1e-9:
        why += f"; {r:g} m would exceed max_cells {max_cells}, so {fit:g} m"
    return fit, why


def soundings_terrain(x, y, depth, *, t=None, heading=None, confidence=None, resolution=0.5,
                      fov_deg: float = 20.0, transducer_depth_m: float = 0.0, margin_m: float = 3.0,
                      threshold: float = 0.6, max_cells: int = 40_000_000, offset=(0.0, 0.0), epsg: int = 0,
                      crs_wkt: str = "", batch: int = 2048) -> TerrainResult:
    """Grid terrain from down-looking soundings (a circular cone of ``fov_deg``) in local metres,
    with Lee et al.'s model (:func:`map_pings` in batches of ``batch``).

    Args:
        x, y: ``(K,)`` positions (m); depth: ``(K,)`` depth below the cone's apex (m), which sits
            ``transducer_depth_m`` below z = 0 (the waterline where the depth is below it).
        t: optional ``(K,)`` times (s); heading: optional ``(K,)`` (rad, only orients the cone).
        confidence: optional ``(K,)`` ``p_confidence`` in [0, 1] (default 1).
        resolution: cell size (m), or ``"auto"`` (:func:`auto_resolution`).
        fov_deg: the cone's full opening angle (deg, in (0, 180)).
        threshold: occupancy probability of a terrain cell.
        max_cells: refuse grids larger than this (memory).

    The result's ``summary`` holds ``resolution_m``, ``resolution_why`` (for ``"auto"``),
    ``fov_deg`` and ``grid_cells``.

    Raises:
        ValueError: for mismatched shapes, no finite sounding, a ``resolution`` that is neither
            positive nor ``"auto"``, ``fov_deg`` outside (0, 180), a non-positive ``max_cells``.
        GridTooLargeError: (a ValueError) for a grid over ``max_cells``, saying what would fit.
    """
    x, y, d = (np.asarray(V.array(n, v, ndim=1), np.float64) for n, v in (("x", x), ("y", y), ("depth", depth)))
    if not (x.shape == y.shape == d.shape):
        raise ValueError(f"x, y and depth must have the same shape, got {x.shape}, {y.shape}, {d.shape}")
    fov_deg = V.positive("fov_deg", fov_deg)
    if fov_deg >= 180:
        raise ValueError(f"fov_deg must be a full cone angle in (0, 180) deg, got {fov_deg!r}")
    if isinstance(max_cells, bool) or not isinstance(max_cells, (int, np.integer)) or max_cells < 1:
        raise ValueError(f"max_cells must be a positive integer, got {max_cells!r}")
    tt = np.arange(len(x), dtype=np.float64) if t is None else np.asarray(t, np.float64)
    hd = np.zeros_like(x) if heading is None else np.asarray(heading, np.float64)
    conf = np.ones_like(x) if confidence is None else np.clip(np.asarray(confidence, np.float64), 0, 1)
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(d) & (d > 0) & np.isfinite(hd) & np.isfinite(conf)
    if not ok.any():
        raise ValueError("depth must hold at least one finite, positive sounding with a finite position")
    x, y, d, tt, hd, conf = x[ok], y[ok], d[ok], tt[ok], hd[ok], conf[ok]
    why = ""
    if isinstance(resolution, str):
        if resolution.strip().lower() != "auto":
            raise ValueError(f"resolution must be a cell size in metres or 'auto', got {resolution!r}")
        resolution, why = auto_resolution(x, y, d, fov_deg=fov_deg, max_cells=max_cells,
                                          transducer_depth_m=transducer_depth_m, margin_m=margin_m)
    res = V.positive("resolution", resolution)
    D, H, W, x0, y0, max_range = _grid_shape(x, y, d, res, fov_deg, transducer_depth_m, margin_m)
    if D * H * W > max_cells:
        raise GridTooLargeError(
            D * H * W, max_cells, (D, H, W), res,
            _fitting_resolution(x, y, d, fov_deg, transducer_depth_m, margin_m, max_cells, res * 1.0001),
            _fitting_window(x, y, d, res, fov_deg, transducer_depth_m, margin_m, max_cells))
    grid = make_grid((x0, y0, -D * res), res, (D, H, W))
    model = LeeSonarModel(eps=max(0.15, 0.6 * res))
    fov = math.radians(fov_deg)
    cfg = make_sonar_config(res, max_range, fov, fov, model, max_tilt=math.radians(1.0))
    n = len(x)
    beams = make_beams(x, y, hd, d, z=np.full(n, -transducer_depth_m), pitch=np.full(n, -math.pi / 2),
                       min_range=0.1, max_range=max_range, fov=fov, fov_v=fov, confidence=conf)
    Ln, _ = map_pings(cfg, grid, model, beams, batch=batch)
    elev, obs = terrain_from_grid(grid, Ln, threshold=threshold)
    depth_map = (-elev).astype(np.float32)
    ix = np.floor((x - x0) / res).astype(int)
    iy = np.floor((y - y0) / res).astype(int)
    raw_cov = len(np.unique(iy * W + ix)) * res * res
    return TerrainResult(grid=grid, logodds=Ln, depth=depth_map, x=x, y=y, raw_depth=d + transducer_depth_m, t=tt,
                         confidence=conf, offset=np.asarray(offset, np.float64), epsg=int(epsg), crs_wkt=crs_wkt,
                         coverage_m2=float(obs.sum() * res * res), raw_coverage_m2=float(raw_cov),
                         summary={"resolution_m": res, "resolution_why": why, "fov_deg": fov_deg,
                                  "grid_cells": D * H * W, "grid_shape": (D, H, W)})


def _utm_local(lat, lon):
    """UTM coordinates minus a round (100 m) offset, the offset, EPSG and WKT."""
    xu, yu, proj = to_local_metres(lat, lon, kind="utm")
    off = np.array([np.floor(np.nanmin(xu) / 100.0) * 100.0, np.floor(np.nanmin(yu) / 100.0) * 100.0])
    return xu - off[0], yu - off[1], off, int(proj.crs.to_epsg() or 0), proj.crs.to_wkt()


def humminbird_confidence(beam, *, bottom: str = "Sandstone", temperature_c: float = 15.0,
                          alpha_m: float = 0.1, beta_m: float = 0.3, percentile: float = 95.0) -> np.ndarray:
    """``p_confidence`` of every ping of a :class:`jaxfusion.io.humminbird.HumminbirdBeam`.

    The echo profile is the uint8 amplitude (taken as linear echo strength), the range the
    unit's depth; absorption is Francois-Garrison in fresh water at the beam's frequency; the
    source level ``p`` is calibrated on the recording as the ``percentile`` of
    ``I_evidence / (|C| two_way(R))`` (documented assumption: the recording holds mostly good
    echoes).
    """
    import jax.numpy as jnp

    from jaxfusion.underwater.acoustics import FrancoisGarrison, echo_evidence, material, sonar_confidence

    prof = np.where(beam.mask, beam.amplitude, 0).astype(np.float32)
    r = np.asarray(beam.depth_m, np.float64)
    freq = float(np.median(beam.frequency_hz))
    absorb = FrancoisGarrison(freq, temperature_c=temperature_c, salinity_ppt=0.5, depth_m=float(np.nanmedian(r)))
    c = abs(material(bottom).c)
    ev, valid = echo_evidence(jnp.asarray(prof), jnp.asarray(r, jnp.float32), spacing_m=beam.sample_spacing_m,
                              alpha_m=alpha_m, beta_m=beta_m)
    ev, valid = np.asarray(ev, np.float64), np.asarray(valid)
    corr = ev / (c * np.asarray(absorb.two_way_factor(jnp.asarray(r, jnp.float32)), np.float64))
    p = float(np.percentile(corr[valid], percentile)) if valid.any() else 1.0
    conf, _ = sonar_confidence(jnp.asarray(prof), jnp.asarray(r, jnp.float32), spacing_m=beam.sample_spacing_m,
                               reflection_c=c, absorption=absorb, source_level=max(p, 1e-6), alpha_m=alpha_m,
                               beta_m=beta_m)
    return np.asarray(conf, np.float64)


def humminbird_terrain(path, *, beam: str = "B001", fov_deg: float = 20.0, resolution: float = 0.25,
                       **kw) -> TerrainResult:
    """Terrain of a Humminbird recording (``.DAT`` or folder) from one down beam.

    ``B001`` is the 200 kHz beam (about 20 deg), ``B000`` the 83 kHz one (about 60 deg).  The
    heading (clockwise from north) is turned into the map's counter-clockwise-from-east yaw.

    Raises:
        ValueError: naming ``beam`` when the recording has no such beam (and as
            :func:`jaxfusion.io.humminbird.read_recording`).
    """
    from jaxfusion.io.humminbird import read_recording

    rec = read_recording(path)
    if beam not in rec.beams:
        raise ValueError(f"beam must be one of {sorted(rec.beams)}, got {beam!r}")
    b = rec.beams[beam]
    x, y, off, epsg, wkt = _utm_local(b.latitude_deg, b.longitude_deg)
    conf = humminbird_confidence(b)
    yaw = np.pi / 2 - np.asarray(b.heading_rad, np.float64)
    try:
        return soundings_terrain(x, y, b.depth_m, t=b.time_s, heading=yaw, confidence=conf, resolution=resolution,
                                 fov_deg=fov_deg, offset=off, epsg=epsg, crs_wkt=wkt, **kw)
    except GridTooLargeError as e:  # a recording is mapped whole: no window to advise
        raise GridTooLargeError(e.cells, e.max_cells, e.shape, e.resolution, e.coarser_m, None) from None


def _busiest_window(x, y, t, size_m, min_dt_s):
    """Centre of the ``size_m`` square where most sounding pairs come back to the same spot
    (within ``size_m / 50``) after ``min_dt_s``; the track's median point if none does."""
    pairs = _close_pairs(x, y, t, size_m / 50.0, min_dt_s)
    if len(pairs) == 0:
        return float(np.median(x)), float(np.median(y))
    px = x[pairs[:, 0]]
    py = y[pairs[:, 0]]
    key = np.floor(px / size_m) * 1e6 + np.floor(py / size_m)
    vals, cnt = np.unique(key, return_counts=True)
    best = vals[np.argmax(cnt)]
    m = key == best
    return float(np.median(px[m])), float(np.median(py[m]))


def _close_pairs(x, y, t, radius, min_dt, *, line=None, same_line=False, max_pairs=None):
    """Index pairs ``(i, j)``, ``i < j``, within ``radius`` (m) and at least ``min_dt`` (s) apart.

    With ``line``: ``same_line=False`` keeps pairs of different lines (no time condition),
    ``same_line=True`` pairs of one line at least ``min_dt`` apart.  The search stops after
    ``max_pairs`` pairs (None: no limit); ``(pairs, truncated)`` is returned then.
    """
    cell = max(radius, 1e-6)
    kx = np.floor(x / cell).astype(np.int64)
    ky = np.floor(y / cell).astype(np.int64)
    order = np.lexsort((ky, kx))
    buckets: dict = {}
    for i in order:
        buckets.setdefault((int(kx[i]), int(ky[i])), []).append(int(i))
    out = []
    n = 0
    truncated = False
    for (cx, cy), members in buckets.items():
        cand = []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                cand.extend(buckets.get((cx + dx, cy + dy), []))
        cand = np.asarray(cand)
        for i in members:
            j = cand[cand > i]
            if len(j) == 0:
                continue
            near = np.hypot(x[j] - x[i], y[j] - y[i]) <= radius
            if line is None:
                near &= np.abs(t[j] - t[i]) >= min_dt
            elif same_line:
                near &= (line[j] == line[i]) & (np.abs(t[j] - t[i]) >= min_dt)
            else:
                near &= line[j] != line[i]
            k = j[near]
            if len(k):
                out.append(np.stack([np.full(len(k), i, np.int64), k.astype(np.int64)], axis=1))
                n += len(k)
            if max_pairs is not None and n >= max_pairs:
                truncated = True
                break
        if truncated:
            break
    pairs = np.concatenate(out)[:max_pairs] if out else np.zeros((0, 2), np.int64)
    return (pairs, truncated) if max_pairs is not None else pairs


def _echo_sounder_terrain(x, y, depth, valid, t, summary, *, window_m, centre, min_revisit_s, max_depth_m,
                          despike_window, heading=None, straight_only: bool = False, **kw) -> TerrainResult:
    """The quality step (:func:`jaxfusion.underwater.quality.clean_soundings`, in file order, over
    the whole log), then (``straight_only``) the straight-segment filter, then the window, then
    :func:`soundings_terrain`; ``summary`` gains the counts.  ``heading``: optional ``(K,)``
    recorded heading (rad, any convention: only its changes count), NaN where none."""
    from jaxfusion.underwater.quality import clean_soundings

    q = clean_soundings(depth, valid=valid, max_depth_m=max_depth_m, despike_window=despike_window)
    has_pos = np.isfinite(x) & np.isfinite(y)
    keep = q.keep & has_pos
    summary = {**summary, **q.counts, "no_position": int(np.sum(q.keep & ~has_pos)), **q.settings}
    if not keep.any():
        raise ValueError(f"path {summary['path']} holds no usable sounding with a position "
                         f"({', '.join(f'{k} {v}' for k, v in q.counts.items())})")
    t = np.where(np.isfinite(t), t, np.arange(len(t)) * 2.0)
    if straight_only:
        straight_filter(x, y, t, keep, heading, summary)
        if not keep.any():
            raise ValueError(f"path {summary['path']}: the straight-segment filter removed every sounding; "
                             f"drop straight_only")
    else:
        summary.update(not_straight=0, straight="off")
    if window_m is not None:
        xi, yi, ti = x[keep], y[keep], t[keep]
        cx, cy = centre if centre is not None else _busiest_window(xi, yi, ti, window_m, min_revisit_s)
        inside = (np.abs(x - cx) <= window_m / 2) & (np.abs(y - cy) <= window_m / 2)
        if not (keep & inside).any():
            raise ValueError(f"no sounding falls in the {window_m} m window around ({cx:.1f}, {cy:.1f})")
        summary["outside_window"] = int(np.sum(keep & ~inside))
        keep &= inside
    else:
        summary["outside_window"] = 0
    summary["used"] = int(keep.sum())
    res = soundings_terrain(x[keep], y[keep], depth[keep], t=t[keep], **kw)
    return dataclasses.replace(res, summary={**summary, **res.summary}, sources=(str(summary["path"]),))


def straight_filter(x, y, t, keep, heading, summary: dict) -> None:
    """Lee et al.'s straight-segment filter on a real track, in place: ``keep`` (``(K,)`` bool)
    loses the soundings in turns, and ``summary`` gains ``straight`` (where the heading came
    from) and ``not_straight`` (how many were removed).

    The heading is the recorded one (``heading``, ``(K,)`` rad in any convention: only its
    changes count; NaN where none) when more than half the kept soundings have it, else the
    course over ground (:func:`course_over_ground`).  Lee et al.'s 2 s window assumes many pings
    a second; a logger writing a fix every 2 s would see no neighbour in it, so the turn rate
    is measured over at least +-2 soundings.  Times that go backwards (a time-of-day log past
    midnight, shuffled rows) fall back to row order.
    """
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        summary.update(not_straight=0, straight="no soundings")
        return
    hd = None if heading is None else np.asarray(heading, np.float64)[idx]
    if hd is not None and np.isfinite(hd).mean() > 0.5:
        ok = np.isfinite(hd)
        hd = np.interp(np.arange(len(idx)), np.nonzero(ok)[0], np.unwrap(hd[ok]))
        summary["straight"] = "recorded heading"
    else:
        hd = course_over_ground(x[idx], y[idx])
        summary["straight"] = "course over ground (no heading in the file)"
    tk = np.asarray(t, np.float64)[idx]
    if np.any(np.diff(tk) < 0) or not np.all(np.isfinite(tk)):
        tk = np.arange(len(idx), dtype=np.float64)
        summary["straight"] += ", row order (times go backwards)"
    dt = np.diff(tk)
    dt = dt[dt > 0]
    win = max(2.0, 4.0 * float(np.median(dt))) if len(dt) else 2.0
    straight = straight_segments(hd, tk, window_s=win)
    summary["not_straight"] = int(np.sum(~straight))
    summary["straight"] += f", heading change < 0.05 rad/s over {win:g} s"
    keep[idx[~straight]] = False


def _fixes_summary(path, fixes, fmt, n_duplicates=0):
    ref = fixes.reference
    return {"path": str(path), "format": fmt, "lines": fixes.n_lines, "skipped_lines": len(fixes.skipped),
            "skipped": fixes.skipped[:5],
            "bad_checksum": fixes.n_bad_checksum, "no_checksum": fixes.n_no_checksum,
            "proprietary": dict(fixes.proprietary), "bad_offset": fixes.n_bad_offset,
            "bad_position": fixes.n_bad_position, "time_backwards": fixes.n_time_backwards,
            "below_waterline": int(np.sum(ref == "waterline")), "below_transducer": int(np.sum(ref == "transducer")),
            "offset_applied": int(np.sum(fixes.offset_applied)), "keel_offset": int(np.sum(fixes.keel_offset)),
            "duplicates": int(n_duplicates),
            "kinds": {str(k): int(v) for k, v in zip(*np.unique(fixes.kind, return_counts=True))},
            "time": "column" if np.all(np.isfinite(fixes.time_s)) else "row order (soundings before any time)"}


def nmea_terrain(path, *, window_m: float | None = 300.0, centre=None, resolution: float = 0.5,
                 fov_deg: float = 20.0, min_revisit_s: float = 300.0, max_depth_m: float | None = 200.0,
                 despike_window: int = 11, **kw) -> TerrainResult:
    """Terrain of an NMEA-0183 depth log in a ``window_m`` square of the track.

    The quality step (:func:`jaxfusion.underwater.quality.clean_soundings`) runs first over the
    whole log in file order: no-bottom (empty depth) and zero soundings are dropped, then depths
    beyond ``max_depth_m`` (None: off), then the spikes of the running median / MAD despiker over
    ``despike_window`` soundings (0: off).  ``result.summary`` counts each.

    The depth mapped is the depth below the waterline where the log says it (DPT with a positive
    transducer offset, DBS), else below the transducer; one kind of depth sentence is kept per
    fix (:meth:`jaxfusion.io.nmea.DepthFixes.one_per_fix`); the summary counts both.

    With ``straight_only`` (in ``kw``) the straight-segment filter of Lee et al.
    (:func:`straight_segments`) drops the turns, from the recorded heading (HDT / HDG / HDM) where
    the log has one, else from the course over ground (:func:`course_over_ground`); the turn rate
    is measured over at least +-2 soundings (Lee's 2 s window holds no neighbour in a log of one
    fix every 2 s).  It is off by default: Lee et al. drop the turns because a mechanically
    scanned pencil beam is misplaced while the vehicle yaws, but a down-looking echo sounder's
    depth does not depend on the heading, and on a harbour log the turns are where the boat
    works close to the quays, the shallow water a survey wants.  ``summary["not_straight"]``
    counts what it removed (125 of 7189 soundings on the Plaka passage).

    Args:
        window_m: side (m) of the square mapped; None maps the whole track.
        centre: optional ``(x, y)`` local UTM-minus-offset centre (m) of the window; by default
            the place the track revisits most often (after at least ``min_revisit_s``).
        kw: as :func:`soundings_terrain`.

    Raises:
        ValueError: as :func:`jaxfusion.io.nmea.read_nmea_depths`, and when no sounding with a
            position falls in the window.
    """
    from jaxfusion.io.nmea import read_nmea_depths

    return _fixes_terrain(path, read_nmea_depths(path), "NMEA-0183", window_m=window_m, centre=centre,
                          resolution=resolution, fov_deg=fov_deg, min_revisit_s=min_revisit_s,
                          max_depth_m=max_depth_m, despike_window=despike_window, **kw)


def n2k_terrain(path, **kw) -> TerrainResult:
    """Terrain of a canboat NMEA-2000 CSV depth log; arguments as :func:`nmea_terrain`.

    Raises:
        ValueError: as :func:`jaxfusion.io.nmea.read_n2k_depths` and :func:`nmea_terrain`.
    """
    from jaxfusion.io.nmea import read_n2k_depths

    kw = {"window_m": 300.0, "min_revisit_s": 300.0, "max_depth_m": 200.0, "despike_window": 11, **kw}
    return _fixes_terrain(path, read_n2k_depths(path), "NMEA-2000 (canboat CSV)", centre=kw.pop("centre", None),
                          **kw)


def _fixes_terrain(path, fixes, fmt, **kw) -> TerrainResult:
    fixes, n_dup = fixes.one_per_fix()
    pos = fixes.has_position
    if not pos.any():
        raise ValueError(f"path {path} holds no depth with a position")
    x = np.full(len(fixes), np.nan)
    y = np.full(len(fixes), np.nan)
    x[pos], y[pos], off, epsg, wkt = _utm_local(fixes.latitude_deg[pos], fixes.longitude_deg[pos])
    return _echo_sounder_terrain(x, y, fixes.reference_depth_m(), fixes.valid, np.asarray(fixes.time_s, np.float64),
                                 _fixes_summary(path, fixes, fmt, n_dup), heading=np.radians(fixes.heading_deg),
                                 offset=off, epsg=epsg, crs_wkt=wkt, **kw)


def table_terrain(path, *, columns=None, crs_epsg: int | None = None, window_m: float | None = None, centre=None,
                  resolution=0.5,
                  fov_deg: float = 20.0, min_revisit_s: float = 300.0, max_depth_m: float | None = 200.0,
                  despike_window: int = 11, **kw) -> TerrainResult:
    """Terrain of a CSV / text table of soundings (:func:`jaxfusion.io.soundings.read_soundings_table`),
    through the same quality step as :func:`nmea_terrain` (in row order).  Latitude / longitude
    go to UTM (its EPSG code travels with the result); easting / northing are used as they are
    (EPSG 0: unknown) unless ``crs_epsg`` names their projected CRS
    (:func:`jaxfusion.io.geo.projected_crs`), which then travels with the result.  The whole
    table is mapped unless ``window_m`` is given.  A heading column (``heading``, ``hdg``,
    ``course``) feeds the straight-segment filter (``straight_only`` in ``kw``).

    Raises:
        ValueError: as :func:`jaxfusion.io.soundings.read_soundings_table` and :func:`nmea_terrain`;
            naming ``crs_epsg`` when the table has latitude / longitude, or as
            :func:`~jaxfusion.io.geo.projected_crs`.
    """
    from jaxfusion.io.soundings import read_soundings_table

    tab = read_soundings_table(path, columns=columns)
    if crs_epsg is not None and tab.geographic:
        raise ValueError(f"crs_epsg={crs_epsg!r} applies to easting/northing tables; {path} has latitude/longitude, "
                         f"which go to their UTM zone by themselves")
    if tab.geographic:
        pos = np.isfinite(tab.latitude_deg) & np.isfinite(tab.longitude_deg)
        if not pos.any():
            raise ValueError(f"path {path} holds no row with a position")
        x = np.full(len(tab), np.nan)
        y = np.full(len(tab), np.nan)
        x[pos], y[pos], off, epsg, wkt = _utm_local(tab.latitude_deg[pos], tab.longitude_deg[pos])
    else:
        off = np.array([np.floor(np.nanmin(tab.x_m) / 100.0) * 100.0, np.floor(np.nanmin(tab.y_m) / 100.0) * 100.0])
        x, y, epsg, wkt = tab.x_m - off[0], tab.y_m - off[1], 0, ""
        if crs_epsg is not None:
            from jaxfusion.io.geo import projected_crs

            crs = projected_crs(crs_epsg)
            epsg, wkt = int(crs.to_epsg() or 0), crs.to_wkt()
    summary = {"path": str(path), "format": f"table ({tab.delimiter}-separated, {tab.encoding})",
               "lines": tab.n_lines, "skipped_lines": len(tab.skipped), "skipped": tab.skipped[:5],
               "comment_lines": tab.n_comment_lines, "blank_lines": tab.n_blank_lines,
               "repeated_positions": tab.n_repeated_positions, "time": tab.time_source,
               "columns": dict(tab.columns),
               "crs": "UTM from latitude/longitude" if tab.geographic else
               (f"EPSG:{epsg} (--epsg)" if epsg else "unknown (easting/northing without --epsg)")}
    heading = None if np.all(np.isnan(tab.heading_deg)) else np.radians(tab.heading_deg)
    return _echo_sounder_terrain(x, y, tab.depth_m, tab.valid, tab.time_s, summary, heading=heading,
                                 window_m=window_m,
                                 centre=centre, min_revisit_s=min_revisit_s, max_depth_m=max_depth_m,
                                 despike_window=despike_window, resolution=resolution, fov_deg=fov_deg,
                                 offset=off, epsg=epsg, crs_wkt=wkt, **kw)


def file_terrain(path, *, columns=None, resolution=0.5, max_depth_m: float | None = 200.0,
                 despike_window: int = 11, crs_epsg: int | None = None, **kw) -> TerrainResult:
    """Terrain of any recording jaxfusion reads, told apart by content
    (:func:`jaxfusion.io.soundings.sniff_format`, never by suffix): a Humminbird recording
    (:func:`humminbird_terrain`), an NMEA-0183 log (:func:`nmea_terrain`), a canboat NMEA-2000
    CSV (:func:`n2k_terrain`) or a table of soundings (:func:`table_terrain`, or any file when
    ``columns`` is given).  ``max_depth_m`` and ``despike_window`` (the quality step) apply to
    the echo-sounder formats, not to the Humminbird's echo profiles; ``kw`` goes to the
    reader's function (``window_m``, ``centre``, ``straight_only``: echo-sounder formats only;
    ``crs_epsg``: easting / northing tables only).  One path only: a survey of several files
    (and a tide or draft reduction) is :func:`jaxfusion.underwater.survey.survey_files_terrain`.

    Raises:
        ValueError: as :func:`~jaxfusion.io.soundings.sniff_format` (listing the formats) and
            as the reader's function; naming the option given to a format it does not apply to.
    """
    from jaxfusion.io.soundings import sniff_format

    fmt = sniff_format(path, columns=columns)
    if crs_epsg is not None and fmt != "table":
        raise ValueError(f"crs_epsg={crs_epsg!r} applies to tables with easting/northing; {path} is {FORMAT_NAMES[fmt]}, "
                         f"whose latitude/longitude go to their UTM zone by themselves")
    if fmt == "humminbird":
        bad = [k for k in ("window_m", "centre", "straight_only") if kw.get(k) not in (None, False)]
        if bad:
            raise ValueError(f"{bad[0]} applies to echo-sounder logs and tables, not to the Humminbird "
                             f"recording {path} (mapped whole)")
        kw = {k: v for k, v in kw.items() if k not in ("window_m", "centre", "straight_only")}
        return humminbird_terrain(path, resolution=resolution, **kw)
    kw.update(resolution=resolution, max_depth_m=max_depth_m, despike_window=despike_window)
    if fmt == "nmea0183":
        return nmea_terrain(path, **kw)
    if fmt == "n2k":
        return n2k_terrain(path, **kw)
    return table_terrain(path, columns=columns, crs_epsg=crs_epsg, **kw)


#: How :func:`file_terrain`'s messages name each format.
FORMAT_NAMES = {"humminbird": "a Humminbird recording", "nmea0183": "an NMEA-0183 log",
                "n2k": "an NMEA-2000 (canboat CSV) log", "table": "a table"}


@dataclasses.dataclass(frozen=True)
class CrossingStats:
    """Depth differences of one kind of sounding pairs (:func:`track_crossings`).

    Attributes:
        n_pairs: pairs of soundings within ``radius_m`` of each other.
        n_crossings: the distinct places those pairs rest on: connected groups (8-neighbours)
            of cells of side ``2 * radius_m`` holding the midpoints of pairs of the same two
            lines (a revisit: of the same line), counted over every such pair of lines.  Two
            straight lines that cross once give one crossing, two passes along the same
            track one long one.
        raw_median_abs_m, raw_rms_m: of the raw depth differences of those pairs.
        grid_median_abs_m, grid_rms_m: of the differences between each paired raw sounding and
            the grid terrain at its position (the grid is the one consistent surface the
            passes vote for).
        grid_split_median_abs_m: of the differences between two grids built from the first and
            the second half of the recording, at the pairs' midpoints (NaN if not computed).
        truncated: the pair search stopped at ``max_pairs`` (the statistics rest on the pairs
            found first).
    """

    n_pairs: int
    n_crossings: int
    raw_median_abs_m: float
    raw_rms_m: float
    grid_median_abs_m: float
    grid_rms_m: float
    grid_split_median_abs_m: float = float("nan")
    truncated: bool = False


@dataclasses.dataclass(frozen=True)
class Crossings:
    """Depth differences where the survey's lines cross and where a line comes back to itself.

    Attributes:
        between_lines: pairs of soundings from different lines (files; ``result.line``),
            with no condition on time (a file's time field may be constant).
        revisits: pairs from the same line at least ``min_dt_s`` apart (its time; where a
            file has no time, the row order), reported apart; ``n_pairs`` 0 when switched off.
        combined: both kinds together; ``n_pairs``, ``raw_median_abs_m`` and the other
            attributes of :class:`CrossingStats` read from it.
        radius_m, min_dt_s: the settings used.
    """

    between_lines: CrossingStats
    revisits: CrossingStats
    combined: CrossingStats
    radius_m: float
    min_dt_s: float

    @property
    def n_pairs(self) -> int:
        return self.combined.n_pairs

    @property
    def n_crossings(self) -> int:
        return self.combined.n_crossings

    @property
    def raw_median_abs_m(self) -> float:
        return self.combined.raw_median_abs_m

    @property
    def raw_rms_m(self) -> float:
        return self.combined.raw_rms_m

    @property
    def grid_median_abs_m(self) -> float:
        return self.combined.grid_median_abs_m

    @property
    def grid_rms_m(self) -> float:
        return self.combined.grid_rms_m

    @property
    def grid_split_median_abs_m(self) -> float:
        return self.combined.grid_split_median_abs_m


def _n_crossings(mx, my, li, lj, cell) -> int:
    """Connected groups (8-neighbours) of occupied ``cell``-sized cells per unordered line pair."""
    if len(mx) == 0:
        return 0
    a, b = np.minimum(li, lj), np.maximum(li, lj)
    keys = np.unique(np.stack([a, b, np.floor(mx / cell).astype(np.int64), np.floor(my / cell).astype(np.int64)],
                              axis=1), axis=0)
    parent = list(range(len(keys)))

    def find(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    index = {tuple(int(v) for v in row): n for n, row in enumerate(keys)}
    for n, (la, lb, cx, cy) in enumerate(keys.tolist()):
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                m = index.get((la, lb, cx + dx, cy + dy))
                if m is not None:
                    ra, rb = find(n), find(m)
                    if ra != rb:
                        parent[ra] = rb
    return len({find(n) for n in range(len(keys))})


def _pair_stats(result, pairs, split, cell, truncated=False) -> CrossingStats:
    nan = float("nan")
    if len(pairs) == 0:
        return CrossingStats(0, 0, nan, nan, nan, nan, nan, truncated)
    i, j = pairs[:, 0], pairs[:, 1]
    raw = result.raw_depth[i] - result.raw_depth[j]
    gi = result.depth_at(result.x[i], result.y[i]) - result.raw_depth[i]
    gj = result.depth_at(result.x[j], result.y[j]) - result.raw_depth[j]
    g = np.concatenate([gi, gj])
    g = g[np.isfinite(g)]
    mx, my = (result.x[i] + result.x[j]) / 2, (result.y[i] + result.y[j]) / 2
    split_med = nan
    if split is not None:
        a, b = split
        dd = a.depth_at(mx - (a.offset[0] - result.offset[0]), my - (a.offset[1] - result.offset[1])) - \
            b.depth_at(mx - (b.offset[0] - result.offset[0]), my - (b.offset[1] - result.offset[1]))
        dd = dd[np.isfinite(dd)]
        split_med = float(np.median(np.abs(dd))) if len(dd) else nan
    line = np.asarray(result.line)
    return CrossingStats(n_pairs=int(len(pairs)), n_crossings=_n_crossings(mx, my, line[i], line[j], cell),
                         raw_median_abs_m=float(np.median(np.abs(raw))), raw_rms_m=float(np.sqrt(np.mean(raw * raw))),
                         grid_median_abs_m=float(np.median(np.abs(g))) if len(g) else nan,
                         grid_rms_m=float(np.sqrt(np.mean(g * g))) if len(g) else nan,
                         grid_split_median_abs_m=split_med, truncated=bool(truncated))


def track_crossings(result: TerrainResult, *, radius_m: float = 1.0, min_dt_s: float = 30.0,
                    revisits: bool = True, split=None, max_pairs: int = 2_000_000) -> Crossings:
    """Raw against grid depth differences where the survey's lines cross (soundings of
    different lines, ``result.line``) and, apart, where a line comes back to itself.

    Pairs of different lines need no time apart: that is what makes a file with a constant time
    field usable.  (A line split over two files, as loggers cut a track by the hour, meets
    itself where the files join: that junction counts as a crossing.)

    Args:
        result: a :class:`TerrainResult` (one line unless it came from :func:`survey_files_terrain`).
        radius_m: how close (m) two soundings must be to pair.
        min_dt_s: the least time (s) between the soundings of a same-line revisit.
        revisits: False leaves the same-line pairs out (``revisits.n_pairs`` 0).
        split: optional ``(first, second)`` :class:`TerrainResult` built from two halves of the
            recording, for the grid-against-grid difference at the crossings.
        max_pairs: each kind's pair search stops after this many pairs (``truncated``).

    Raises:
        ValueError: naming the argument for a non-positive ``radius_m`` or ``max_pairs``, or a
            negative ``min_dt_s``.
    """
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be a finite number > 0, got {radius_m!r}")
    if not (np.isfinite(min_dt_s) and min_dt_s >= 0):
        raise ValueError(f"min_dt_s must be a finite number >= 0, got {min_dt_s!r}")
    if isinstance(max_pairs, bool) or not isinstance(max_pairs, (int, np.integer)) or max_pairs < 1:
        raise ValueError(f"max_pairs must be a positive integer, got {max_pairs!r}")
    line = np.asarray(result.line)
    cell = 2.0 * radius_m
    x, y, t = result.x, result.y, result.t
    between, tr_b = _close_pairs(x, y, t, radius_m, min_dt_s, line=line, same_line=False, max_pairs=max_pairs)
    if revisits:
        again, tr_a = _close_pairs(x, y, t, radius_m, min_dt_s, line=line, same_line=True, max_pairs=max_pairs)
    else:
        again, tr_a = np.zeros((0, 2), np.int64), False
    sb = _pair_stats(result, between, split, cell, tr_b)
    sa = _pair_stats(result, again, split, cell, tr_a)
    sc = _pair_stats(result, np.concatenate([between, again]), split, cell, tr_a or tr_b)
    return Crossings(between_lines=sb, revisits=sa, combined=sc, radius_m=float(radius_m), min_dt_s=float(min_dt_s))


__all__ = ["map_pings", "straight_segments", "SurveyMap", "survey_terrain", "TerrainResult", "soundings_terrain",
           "humminbird_confidence", "humminbird_terrain", "GridTooLargeError", "auto_resolution",
           "course_over_ground", "straight_filter", "nmea_terrain", "n2k_terrain", "table_terrain",
           "file_terrain", "Crossings", "CrossingStats", "track_crossings"]
