"""Map metrics against a rasterised ground truth (host-side NumPy, vectorised).

Ground truth is the world rasterised at the grid's resolution, one boolean mask per named
object (:func:`ground_truth`): a cell belongs to an object when a point of the object's outline
lies in it (outlines are sampled every quarter cell) or, for a filled footprint (a box), when
its centre lies inside.  A zero-thickness wall or pane along a grid axis is thus one cell wide
(a point on a cell boundary belongs to the cell above / to the right of it, as
:func:`jaxfusion.world_to_cell`).

Metrics, for an occupied map (``(H, W)`` bool, indexed ``[iy, ix]``) and an *observed* mask:

* **detection** of an object: the fraction of its outline cells (a box's faces, a pane's or a
  wall's cells) that have an occupied cell within one cell (the 3 x 3 neighbourhood, Chebyshev
  distance <= 1) (:func:`detection`);
* **false positives**: occupied, observed cells more than two cells (Chebyshev) from every
  object, counted and as a fraction of the observed cells (:func:`false_positives`);
* **apparent width** of a pane: the extent, along the pane, of the occupied cells near its line
  that no other object explains, against its real length (:func:`apparent_width`; the
  overestimation of section IV-B of Forouher et al.).

"Within ``k`` cells" is always the Chebyshev distance (a ``(2k+1)``-square neighbourhood).
Worlds are read duck-typed: any object with ``objects``, each having ``name``, ``vertices``
(``(K, 2)`` m), ``closed`` and ``filled`` (as :class:`jaxfusion.sim.indoor.WorldObject`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxfusion.core.grid import Grid


def _grid_params(grid):
    if not isinstance(grid, Grid) or grid.ndim != 2:
        raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
    return np.asarray(grid.origin, np.float64), float(grid.resolution), tuple(grid.shape)


def _bool_map(name, value, shape=None):
    a = np.asarray(value)
    if a.dtype != np.bool_:
        raise ValueError(f"{name} must be a bool array, got dtype {a.dtype}")
    if a.ndim != 2 or (shape is not None and a.shape != tuple(shape)):
        want = "(H, W)" if shape is None else str(tuple(shape))
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


def rasterise_outline(grid: Grid, vertices, *, closed: bool = False, filled: bool = False):
    """Cells of ``grid`` touched by a polyline or polygon.

    Args:
        grid: a 2D :class:`~jaxfusion.Grid`.
        vertices: ``(K, 2)`` map-frame vertices (m).
        closed: True when the last vertex joins the first.
        filled: True to add the cells whose centre lies inside the (closed) polygon (even-odd).

    Returns:
        ``(H, W)`` bool, indexed ``[iy, ix]``; parts outside the grid are dropped.

    Raises:
        ValueError: for a grid that is not 2D, vertices not ``(K, 2)`` finite with ``K >= 2``,
            or ``filled`` without ``closed``.
    """
    origin, res, (h, w) = _grid_params(grid)
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"vertices must be a finite (K, 2) array with K >= 2, got shape {v.shape}")
    if filled and not closed:
        raise ValueError("filled requires closed=True")
    a = v if closed else v[:-1]
    b = np.roll(v, -1, axis=0) if closed else v[1:]
    out = np.zeros((h, w), bool)
    lengths = np.hypot(*(b - a).T)
    n = np.maximum(np.ceil(lengths / (0.25 * res)).astype(np.int64), 1) + 1
    seg = np.repeat(np.arange(a.shape[0]), n)
    frac = np.concatenate([np.linspace(0.0, 1.0, k) for k in n])
    pts = a[seg] + frac[:, None] * (b - a)[seg]
    ij = np.floor((pts - origin) / res).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    out[ij[ok, 1], ij[ok, 0]] = True
    if filled:
        xs = origin[0] + (np.arange(w) + 0.5) * res
        ys = origin[1] + (np.arange(h) + 0.5) * res
        cx, cy = np.meshgrid(xs, ys)
        cx, cy = cx.reshape(-1, 1), cy.reshape(-1, 1)
        ax, ay, bx, by = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
        straddle = (ay > cy) != (by > cy)
        dy = np.where(straddle, by - ay, 1.0)
        xcross = ax + (cy - ay) * (bx - ax) / dy
        inside = (np.sum(straddle & (cx < xcross), axis=1) % 2) == 1
        out |= inside.reshape(h, w)
    return out


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Per-object masks of a world rasterised onto a grid.

    Attributes:
        grid: the 2D grid.
        names: object names.
        masks: ``(O, H, W)`` bool, one mask per object, indexed ``[object, iy, ix]``
            (filled footprints included).
        outlines: ``(O, H, W)`` bool, the cells of each object's outline only (a box's
            faces, not its inside: what a range sensor can see); equal to ``masks`` for walls
            and panes.
        vertices: each object's ``(K, 2)`` vertices (m), for :func:`apparent_width`.
    """

    grid: Grid
    names: tuple[str, ...]
    masks: np.ndarray
    outlines: np.ndarray
    vertices: tuple

    def index(self, name: str) -> int:
        if name not in self.names:
            raise ValueError(f"no object named {name!r}; objects are {self.names}")
        return self.names.index(name)

    def mask(self, name: str) -> np.ndarray:
        """``(H, W)`` bool mask of the object ``name``."""
        return self.masks[self.index(name)]

    @property
    def any(self) -> np.ndarray:
        """``(H, W)`` bool, cells of any object."""
        return np.any(self.masks, axis=0)


def ground_truth(world, grid: Grid) -> GroundTruth:
    """Rasterise every object of ``world`` onto ``grid`` (see the module docs).

    Raises:
        ValueError: for a grid that is not 2D or a world without objects.
    """
    _grid_params(grid)
    objs = tuple(getattr(world, "objects", ()))
    if not objs:
        raise ValueError("world must have a non-empty objects attribute")
    masks = np.stack([rasterise_outline(grid, o.vertices, closed=o.closed, filled=o.filled)
                      for o in objs])
    outlines = np.stack([rasterise_outline(grid, o.vertices, closed=o.closed) if o.filled
                         else masks[i] for i, o in enumerate(objs)])
    return GroundTruth(grid=grid, names=tuple(o.name for o in objs), masks=masks, outlines=outlines,
                       vertices=tuple(np.asarray(o.vertices, np.float64) for o in objs))


def dilate(mask, cells: int) -> np.ndarray:
    """Chebyshev dilation: True where a True cell lies within ``cells`` cells (a square
    neighbourhood of side ``2 * cells + 1``); ``cells = 0`` returns a copy."""
    m = np.asarray(mask, bool)
    if isinstance(cells, bool) or int(cells) != cells or cells < 0:
        raise ValueError(f"cells must be a non-negative int, got {cells!r}")
    k = int(cells)
    if k == 0:
        return m.copy()
    h, w = m.shape
    p = np.pad(m, k)
    rows = np.zeros((h + 2 * k, w), bool)
    for dx in range(2 * k + 1):  # a separable max filter: 2 (2k + 1) shifted ORs
        rows |= p[:, dx:dx + w]
    out = np.zeros((h, w), bool)
    for dy in range(2 * k + 1):
        out |= rows[dy:dy + h]
    return out


def detection(occupied, truth: GroundTruth, *, within=None, radius: int = 1) -> dict[str, float]:
    """Per object, the fraction of its cells with an occupied cell within ``radius`` cells.

    The cells counted are the object's *outline* (:attr:`GroundTruth.outlines`): a range
    sensor sees a box's faces, never its inside.

    Args:
        occupied: ``(H, W)`` bool occupied map.
        truth: :class:`GroundTruth` on the same grid.
        within: optional ``(H, W)`` bool: only object cells inside it count (e.g. the
            observed cells, or the part of a long wall that the robot passed).
        radius: Chebyshev radius in cells (default 1: a mark in a neighbouring cell counts).
            The tolerance is the project's; Forouher et al. compare their maps by eye
            (Figs. 8-10) and give no quantitative comparison.

    Returns:
        ``{name: fraction}``; NaN for an object with no (counted) cells.

    Raises:
        ValueError: for maps that are not ``(H, W)`` bool on the truth's grid.
    """
    occ = _bool_map("occupied", occupied, truth.grid.shape)
    near = dilate(occ, radius)
    masks = truth.outlines
    if within is not None:
        masks = masks & _bool_map("within", within, truth.grid.shape)[None]
    n = masks.sum(axis=(1, 2))
    hit = (masks & near[None]).sum(axis=(1, 2))
    frac = np.where(n > 0, hit / np.maximum(n, 1), np.nan)
    return {name: float(f) for name, f in zip(truth.names, frac)}


def false_positives(occupied, observed, truth: GroundTruth, *, margin: int = 2) -> tuple[int, float]:
    """Occupied, observed cells more than ``margin`` cells (Chebyshev) from every object.

    Returns:
        ``(count, fraction)``: the number of such cells and their fraction of the observed
        cells (0.0 when nothing was observed).

    Raises:
        ValueError: for maps that are not ``(H, W)`` bool on the truth's grid.
    """
    occ = _bool_map("occupied", occupied, truth.grid.shape)
    obs = _bool_map("observed", observed, truth.grid.shape)
    fp = occ & obs & ~dilate(truth.any, margin)
    count = int(fp.sum())
    n_obs = int(obs.sum())
    return count, (count / n_obs if n_obs else 0.0)


def apparent_width(occupied, truth: GroundTruth, name: str = "pane", *, band: float = 0.15,
                   reach: float | None = None, gap: int = 2) -> float:
    """Apparent width (m) of the straight object ``name`` (a pane) in an occupied map.

    Occupied cells whose centre lies within ``band`` (m) of the pane's line and within
    ``reach`` (m) beyond either end are projected onto the line, in bins of one cell.  Cells
    within one cell of another object (and not of the pane itself) are *explained*: they do
    not count, but their bins are neutral, so that a stand or wall at the pane's end neither
    adds to the width nor cuts off a spill beyond it.  Runs of occupied or neutral bins
    separated by at most ``gap`` empty bins are merged; the width is the extent of the
    counted cells of the widest run that overlaps the pane, from its first cell's near edge to
    its last cell's far edge (a perfect map gives the real width to within a cell; a pane seen
    only at its two ends gives the width of one end, not the distance between them).  0.0 when
    no counted cell lies in such a run.

    Args:
        occupied: ``(H, W)`` bool occupied map.
        truth: :class:`GroundTruth` (the pane's end points come from its vertices).
        name: the object; its first and last vertices define the line.
        band: half-width (m) of the strip around the line.
        reach: how far beyond each end to look (m); default the pane's length.
        gap: empty bins bridged within one run.

    Raises:
        ValueError: for a bad map, an unknown name, a non-positive band, a negative reach or
            gap.
    """
    occ = _bool_map("occupied", occupied, truth.grid.shape)
    i = truth.index(name)
    if not (math.isfinite(band) and band > 0):
        raise ValueError(f"band must be > 0, got {band!r}")
    if isinstance(gap, bool) or int(gap) != gap or gap < 0:
        raise ValueError(f"gap must be a non-negative int, got {gap!r}")
    v = truth.vertices[i]
    a, b = v[0], v[-1]
    length = float(np.hypot(*(b - a)))
    if length <= 0:
        raise ValueError(f"object {name!r} has zero length")
    rch = length if reach is None else float(reach)
    if not (math.isfinite(rch) and rch >= 0):
        raise ValueError(f"reach must be >= 0, got {reach!r}")
    u = (b - a) / length
    nrm = np.array([-u[1], u[0]])
    others = np.delete(truth.masks, i, axis=0)
    explained = (dilate(np.any(others, axis=0), 1) & ~truth.masks[i] if others.shape[0]
                 else np.zeros_like(occ))
    origin, res, _ = _grid_params(truth.grid)
    lo = -rch - res
    nb = int(np.floor((length + rch - lo) / res)) + 2

    def strip(mask):
        iy, ix = np.nonzero(mask)
        c = origin + (np.stack([ix, iy], axis=-1) + 0.5) * res
        s = (c - a) @ u
        keep = (np.abs((c - a) @ nrm) <= band) & (s >= -rch) & (s <= length + rch)
        s = s[keep]
        return s, np.floor((s - lo) / res).astype(np.int64)

    s, bins = strip(occ & ~explained)
    if s.size == 0:
        return 0.0
    _, nbins = strip(explained)
    occ_bins = np.zeros(nb, bool)
    occ_bins[bins] = True
    neutral = np.zeros(nb, bool)
    neutral[nbins] = True
    # runs over occupied-or-neutral bins, bridging gaps of at most `gap` empty bins
    idx = np.nonzero(occ_bins | neutral)[0]
    breaks = np.nonzero(np.diff(idx) > gap + 1)[0]
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    run_lo = lo + starts * res
    run_hi = lo + (ends + 1) * res
    hit = (run_hi >= 0.0) & (run_lo <= length)
    inrun = (bins[:, None] >= starts[None, :]) & (bins[:, None] <= ends[None, :])  # (n, runs)
    counted = np.any(inrun, axis=0) & hit
    if not np.any(counted):
        return 0.0
    big = np.where(inrun, s[:, None], np.inf).min(axis=0)
    top = np.where(inrun, s[:, None], -np.inf).max(axis=0)
    span = np.where(counted, top - big + res, 0.0)
    return float(span.max())


def map_metrics(occupied, observed, truth: GroundTruth, *, pane: str | None = "pane",
                within=None) -> dict:
    """Every metric of one map: detection per object, false positives, and (when ``pane``
    names an object) its apparent and real width.

    Returns:
        ``{"detection": {name: fraction}, "false_positive_cells": int,
        "false_positive_fraction": float, "observed_cells": int, "occupied_cells": int}``
        plus ``"pane_width"``, ``"pane_real_width"`` and ``"pane_overestimation"`` (m) when a
        pane is given.
    """
    occ = _bool_map("occupied", occupied, truth.grid.shape)
    obs = _bool_map("observed", observed, truth.grid.shape)
    count, frac = false_positives(occ, obs, truth)
    out = {"detection": detection(occ, truth, within=within), "false_positive_cells": count,
           "false_positive_fraction": frac, "observed_cells": int(obs.sum()),
           "occupied_cells": int(occ.sum())}
    if pane is not None:
        v = truth.vertices[truth.index(pane)]
        real = float(np.hypot(*(v[-1] - v[0])))
        wdt = apparent_width(occ, truth, pane)
        out.update(pane_width=wdt, pane_real_width=real, pane_overestimation=wdt - real)
    return out


__all__ = ["rasterise_outline", "GroundTruth", "ground_truth", "dilate", "detection",
           "false_positives", "apparent_width", "map_metrics"]
