"""Cone rasterisation: which grid cells a beam touches, at what range and bearing, in what class.

Geometry only: no sensor model, no map values (OctoMap's split of "which cells" from "what
update").  Each beam is rasterised into a **fixed window** whose shape is static, sized from
the largest reach (``max_range`` plus the marking band) over the resolution and the widest
opening angle, never from the data.

The window hugs the cone.  The beam is first turned by a multiple of 90 degrees (an exact
relabelling of grid indices) so that its axis lies within 45 degrees of the window's ``u`` axis;
the window then holds ``n_u`` columns across ``u`` and, in each column, a run of ``n_v``
consecutive cells along ``v`` starting where the cone enters that column, ``n_v`` rounded up
to whole blocks of :data:`RUN_LANES` cells (the width of XLA's vector loop).  For a 35 degree
cone of 3 m at 0.03 m this is 106 x 80 cells instead of the 201 x 201 square around the sensor;
the smaller windows of a set (:func:`cone_windows`) start their runs at their own reach.
Inside the window the class of each cell is decided exactly, on the cell centre, with dot and
cross products (no ``atan2``):

* inside the opening angle:  ``d . a >= |d| cos(fov / 2)``, ``d`` = centre - sensor, ``a`` = axis;
* marking:   inside, ``|r - R| <= band`` and the reading marks;
* clearing:  inside, ``r < clear_limit`` (``R - band`` for a hit, ``max_range`` for no echo);
* irrelevant otherwise, or outside the grid (its flat index is then the sentinel ``H * W``).

In 3D (:func:`rasterise_3d`) the window is a box of columns in ``(u, w)`` with a run along the
third axis; the cone is elliptical with half-angles ``fov / 2`` across and ``fov_v / 2`` along
the vertical, tested by the same dot products in the beam frame.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxfusion import _validate as V
from jaxfusion.codes import CLEARING, HIT, IRRELEVANT, MARKING, NO_ECHO, TOO_CLOSE
from jaxfusion.core.grid import Grid


class ConeWindow(eqx.Module):
    """Static shape of the per-beam window (2D).

    Attributes:
        resolution: grid resolution (m).
        reach: farthest distance from the sensor a cell can be touched at (m):
            the largest ``max_range`` plus the largest marking band.
        max_half_angle: widest half opening angle the window covers (rad).
        u_start: first column relative to the sensor's column (cells, <= 0).
        n_u, n_v: number of columns, and of cells per column.
        pad_v: padding of the run buffer (cells, >= ``n_v``); windows of one
            :func:`cone_windows` set share the largest ``n_v`` as their padding so that they
            write into the same buffer.
        own_start: a smaller window of a set, whose runs start where a cone of its own reach
            enters each column rather than the largest window's (:func:`run_offset`).
    """

    resolution: float = eqx.field(static=True)
    reach: float = eqx.field(static=True)
    max_half_angle: float = eqx.field(static=True)
    u_start: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_v: int = eqx.field(static=True)
    pad_v: int = eqx.field(static=True, default=0)
    own_start: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.pad_v and self.pad_v < self.n_v:
            raise ValueError(f"pad_v {self.pad_v} must be >= n_v {self.n_v}")

    @property
    def pad(self) -> int:
        return self.pad_v or self.n_v

    @property
    def size(self) -> int:
        return self.n_u * self.n_v


#: runs are a multiple of this many cells: XLA's CPU loops over a run's cells in blocks of 16
#: float32 lanes and finishes the remainder one cell at a time, so a 70-cell run costs more
#: than an 80-cell one
RUN_LANES = 16


def _lanes(n: int) -> int:
    return -(-int(n) // RUN_LANES) * RUN_LANES


@functools.lru_cache(maxsize=512)
def _max_column_span(reach_cells: float, half_angle: float) -> float:
    """Largest length (cells) of a column's intersection with a cone of radius ``reach_cells``
    and half angle ``half_angle`` whose axis is within 45 degrees of the column normal,
    sampled densely (the span is Lipschitz in both arguments; a 1-cell margin is added by the
    caller).  Every window's runs start where a cone of its own reach enters the column
    (:func:`run_offset` for the smaller windows of a :func:`cone_windows` set).  Memoised: the
    dense sample costs ~0.1 s of NumPy, and every :func:`jaxfusion.fusion_params` /
    :func:`jaxfusion.make_config` sizes its windows with it (4 calls a config)."""
    phi = np.linspace(-np.pi / 4, np.pi / 4, 721)[:, None]
    lo_u = -reach_cells if half_angle > np.pi / 4 else 0.0
    du = np.linspace(lo_u, reach_cells, 4001)[None, :]
    lo, hi = _column_interval_np(du, phi, half_angle, reach_cells)
    return float(np.max(np.where(hi > lo, hi - lo, 0.0)))


def _column_interval_np(du, phi, half_angle, reach):
    """NumPy twin of :func:`_column_interval` (for sizing the window)."""
    a1, a2 = phi - half_angle, phi + half_angle
    c1, s1, c2, s2 = np.cos(a1), np.sin(a1), np.cos(a2), np.sin(a2)
    big = 4.0 * reach + 4.0
    chord = np.sqrt(np.maximum(reach**2 - du**2, 0.0))
    lo, hi = -chord, chord
    with np.errstate(divide="ignore", invalid="ignore"):
        # cross(d1, p) >= 0  <=>  c1 v >= s1 du
        b1 = np.where(np.abs(c1) > 1e-9, s1 * du / c1, 0.0)
        lo = np.where(c1 > 1e-9, np.maximum(lo, b1), lo)
        hi = np.where(c1 < -1e-9, np.minimum(hi, b1), hi)
        # cross(p, d2) >= 0  <=>  c2 v <= s2 du
        b2 = np.where(np.abs(c2) > 1e-9, s2 * du / c2, 0.0)
        hi = np.where(c2 > 1e-9, np.minimum(hi, b2), hi)
        lo = np.where(c2 < -1e-9, np.maximum(lo, b2), lo)
    lo = np.clip(lo, -big, big)
    hi = np.clip(hi, -big, big)
    return lo, hi


def cone_window(resolution: float, max_range: float, max_fov: float, max_band: float = 0.0) -> ConeWindow:
    """Size the static 2D window for beams up to ``max_range`` (m), ``max_fov`` (rad) and a
    marking band of half-width up to ``max_band`` (m) at ``resolution`` (m).

    Raises:
        ValueError: for a non-positive resolution or range, a negative band, or an opening
            angle outside (0, pi).
    """
    res = V.positive("resolution", resolution)
    rmax = V.positive("max_range", max_range)
    fov = float(max_fov)
    if not (0.0 < fov < math.pi):
        raise ValueError(f"max_fov must lie in (0, pi) rad, got {max_fov!r}")
    band = float(max_band)
    if not (band >= 0.0 and math.isfinite(band)):
        raise ValueError(f"max_band must be >= 0, got {max_band!r}")
    half = fov / 2.0
    reach = rmax + band
    rc = reach / res
    span = _max_column_span(rc, half)
    n_v = _lanes(int(math.ceil(span)) + 3)
    if half > math.pi / 4:
        u_start, n_u = -int(math.ceil(rc)) - 1, 2 * int(math.ceil(rc)) + 3
    else:
        u_start, n_u = -1, int(math.ceil(rc)) + 3
    return ConeWindow(resolution=res, reach=reach, max_half_angle=half, u_start=u_start, n_u=n_u, n_v=n_v)


def cone_windows(resolution: float, max_range: float, max_fov: float, max_band: float = 0.0,
                 buckets: int = 4) -> tuple[ConeWindow, ...]:
    """A set of ``buckets`` static windows of growing reach (``reach * k / buckets``), the last
    one equal to :func:`cone_window`'s.

    The batched update sorts beams by how far they reach and gives each chunk of beams the
    smallest window that holds them all (one loop per window over its chunks), so a 0.5 m
    echo is not evaluated over a 3 m window.  The windows share their first columns and their
    run-buffer padding; the smaller ones start each column's run at their own reach
    (:func:`run_offset`).  Cones wider than 90 degrees get a single window.
    """
    full = cone_window(resolution, max_range, max_fov, max_band)
    if int(buckets) < 1:
        raise ValueError(f"buckets must be >= 1, got {buckets!r}")
    if full.max_half_angle > math.pi / 4 or buckets == 1:
        return (full,)
    res = full.resolution
    out = []
    for k in range(1, int(buckets)):
        reach_k = full.reach * k / buckets
        span = _max_column_span(reach_k / res, full.max_half_angle)  # runs start at the own reach
        out.append(ConeWindow(resolution=res, reach=reach_k, max_half_angle=full.max_half_angle,
                              u_start=full.u_start, n_u=int(math.ceil(reach_k / res)) + 3,
                              n_v=min(_lanes(int(math.ceil(span)) + 3), full.n_v), pad_v=full.n_v, own_start=True))
    out.append(ConeWindow(resolution=res, reach=full.reach, max_half_angle=full.max_half_angle,
                          u_start=full.u_start, n_u=full.n_u, n_v=full.n_v, pad_v=full.n_v))
    return tuple(out)


def _column_interval(du, c1, s1, c2, s2, reach):
    """Interval ``[lo, hi]`` (same units as ``du``) of ``v`` where the vertical line ``u = du``
    meets the wedge between directions ``(c1, s1)`` and ``(c2, s2)`` (counter-clockwise) and
    the disc of radius ``reach``."""
    chord = jnp.sqrt(jnp.maximum(reach * reach - du * du, 0.0))
    lo, hi = -chord, chord
    eps = 1e-7
    safe1 = jnp.where(jnp.abs(c1) > eps, c1, 1.0)
    safe2 = jnp.where(jnp.abs(c2) > eps, c2, 1.0)
    b1 = s1 * du / safe1
    b2 = s2 * du / safe2
    lo = jnp.where(c1 > eps, jnp.maximum(lo, b1), lo)
    hi = jnp.where(c1 < -eps, jnp.minimum(hi, b1), hi)
    hi = jnp.where(c2 > eps, jnp.minimum(hi, b2), hi)
    lo = jnp.where(c2 < -eps, jnp.maximum(lo, b2), lo)
    return lo, hi


_TAN_PI_8 = 0.41421356237309503


def bearing(across, along):
    """Angle (rad, in [0, pi]) between the beam axis and a cell: ``atan2(|across|, along)``.

    XLA's CPU ``atan2`` is scalar code (many times slower than a ``log``), so this is a
    vectorisable minimax evaluation instead: reduce to ``t = min / max`` in [0, 1], fold
    ``t > tan(pi / 8)`` onto ``(t - 1) / (t + 1) = (min - max) / (min + max)`` (one division
    either way), a degree-9 odd polynomial (the classic Cephes ``atanf`` coefficients), then
    undo the folds.  Agrees with ``numpy.arctan2`` to
    within 3e-7 rad (tested), i.e. float32 rounding.
    """
    ya = jnp.abs(across)
    xa = jnp.abs(along)
    big = jnp.maximum(ya, xa)
    small = jnp.minimum(ya, xa)
    # t = small / big, folded onto (t - 1) / (t + 1) past tan(pi / 8): one division either way
    fold = small > jnp.float32(_TAN_PI_8) * big
    num = jnp.where(fold, small - big, small)
    den = jnp.where(fold, small + big, big)
    t = num / jnp.where(den > 0, den, 1.0)
    z = t * t
    poly = ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    a = t + t * z * poly
    a = jnp.where(fold, a + jnp.float32(np.pi / 4), a)
    a = jnp.where(ya > xa, jnp.float32(np.pi / 2) - a, a)
    return jnp.where(along < 0, jnp.float32(np.pi) - a, a)


def bearing_narrow(across, along):
    """:func:`bearing` for cells known to lie within ``pi / 8`` of the axis when it matters.

    Where ``|across| <= tan(pi / 8) * along`` this equals :func:`bearing` (the same polynomial
    without the fold, the same division); elsewhere it returns a finite value of no meaning
    (``pi / 2`` at or behind the sensor, the polynomial at ``t = 1`` past 45 degrees).  Cones of
    half angle up to ``pi / 8`` (22.5 deg) use it: only their inside cells' bearings are read.
    Cheaper by the fold's compare, selects and min / max, and XLA keeps it in one fusion with
    the rest of the per-cell work (the folded version's division and fold became four separate
    loops).
    """
    ya = jnp.abs(across)
    ahead = along > 0
    t = jnp.minimum(ya / jnp.where(ahead, along, 1.0), 1.0)
    z = t * t
    poly = ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    return jnp.where(ahead, t + t * z * poly, jnp.float32(np.pi / 2))


class Raster(eqx.Module):
    """The cells of one beam's window (with a leading ``B`` axis for a batch).

    The window is ``n_u`` columns of ``n_v`` cells, cell ``t`` of a column at ``v`` index
    ``j0 + t``.  Each column is one *run* of consecutive grid cells along x (an "x-run", a
    piece of grid row ``iy``) or along y (a "y-run", a piece of grid column ``ix``).  Runs
    are addressed in a *run buffer* (:func:`run_buffer_shape`): rows ``0 .. H-1`` are the
    grid's rows padded by ``pad`` cells on both sides, rows ``H .. H+W-1`` its columns (the
    transposed grid, padded the same way), and row ``H + W`` is a dump row for runs that miss
    the grid.  A run is one contiguous slice ``buffer[row, start:start + n_v]``, so updates are
    slice scatters, not per-cell scatters.  Cells are laid out in run order: where ``v`` runs
    against the grid index (``flip``), cell ``t`` of a column is at ``v`` index
    ``j0 + n_v - 1 - t``, so per-cell values scatter as they are (no reversal, which would
    make XLA compute them twice).

    Attributes:
        row: ``(n_u,)`` int32 run-buffer row of each column's run.
        start: ``(n_u,)`` int32 run-buffer column of each run's first cell.
        flip: ``()`` bool, the beam's ``v`` axis runs against the grid index.
        flat: ``(n_u, n_v)`` int32 row-major grid index of each cell, or ``H * W`` (sentinel)
            where the cell is irrelevant or outside the grid.
        r: ``(n_u, n_v)`` float32 distance (m) from the sensor to the cell centre.
        a2: ``(n_u, n_v)`` float32 squared normalised bearing ``(theta / half_angle) ** 2``.
        theta: ``(n_u, n_v)`` float32 bearing from the beam axis (rad, >= 0).
        klass: ``(n_u, n_v)`` int8 class: 0 irrelevant (or outside the grid), 1 clearing,
            2 marking.
        cone: ``(n_u, n_v)`` int8 class ignoring the grid's bounds (cells outside the grid
            fall into the run buffer's padding, so updates need no bounds test).
    """

    row: Int[Array, "... U"]
    start: Int[Array, "... U"]
    flip: Array
    flat: Int[Array, "... U V"]
    r: Float[Array, "... U V"]
    a2: Float[Array, "... U V"]
    theta: Float[Array, "... U V"]
    klass: Int[Array, "... U V"]
    cone: Int[Array, "... U V"]


def beam_limits(kind, R, max_range, band):
    """Per-beam: does it mark, does it clear, and up to what range it clears (m)."""
    marks = (kind == HIT) | (kind == TOO_CLOSE)
    clear_limit = jnp.where(kind == HIT, R - band, jnp.where(kind == NO_ECHO, max_range, 0.0))
    clears = (kind == HIT) | (kind == NO_ECHO)
    return marks, clears, clear_limit


class BeamPrep(eqx.Module):
    """Per-beam and per-column quantities of a beam's window (the cheap part of rasterising).

    Computed once per beam so that the per-cell stage (:func:`cells`) reads them as inputs:
    left to itself XLA fuses this arithmetic into the per-cell loop and recomputes it there.
    Scalars per beam, ``(n_u,)`` arrays per column (leading ``B`` axis for a batch).
    ``reach`` is how far the beam touches cells (m), for choosing a window of a set.
    ``seg_o`` and ``seg_n`` lay the beam's own cone out in segments of :data:`SEG_CELLS`
    cells (:func:`segment_cells`): column ``c`` holds ``seg_n[c]`` segments, the first starting
    ``seg_o[c]`` cells after ``j0[c]``, numbered from ``seg_s[c]`` (the segments of the columns
    before it).
    """

    k: Int[Array, "..."]
    flip: Array
    cphi: Float[Array, "..."]
    sphi: Float[Array, "..."]
    cos_half: Float[Array, "..."]
    inv_half: Float[Array, "..."]
    R: Float[Array, "..."]
    band: Float[Array, "..."]
    clear_limit: Float[Array, "..."]
    marks: Array
    clears: Array
    reach: Float[Array, "..."]
    col: Int[Array, "... U"]
    j0: Int[Array, "... U"]
    du: Float[Array, "... U"]
    dv0: Float[Array, "... U"]
    along0: Float[Array, "... U"]
    across0: Float[Array, "... U"]
    line: Int[Array, "... U"]
    line_ok: Array
    du_cells: Float[Array, "... U"]
    sv: Float[Array, "..."]
    seg_o: Int[Array, "... U"]
    seg_n: Int[Array, "... U"]
    seg_s: Int[Array, "... U"]


class BeamScalars(eqx.Module):
    """The per-beam scalars of :func:`prepare` (leading ``B`` axis for a batch): the beam in its
    turned frame (``k`` quarter turns, sensor at ``(su, sv)`` cells, cone edges ``(c1, s1)`` and
    ``(c2, s2)``), its classes' limits and reach.  :func:`prepare_columns` derives the
    per-column quantities from them; the batched update sorts and slices these few scalars
    rather than a beam's ``n_u`` columns of each per-column array."""

    k: Int[Array, "..."]
    cphi: Float[Array, "..."]
    sphi: Float[Array, "..."]
    cos_half: Float[Array, "..."]
    inv_half: Float[Array, "..."]
    c1: Float[Array, "..."]
    s1: Float[Array, "..."]
    c2: Float[Array, "..."]
    s2: Float[Array, "..."]
    su: Float[Array, "..."]
    sv: Float[Array, "..."]
    R: Float[Array, "..."]
    band: Float[Array, "..."]
    clear_limit: Float[Array, "..."]
    marks: Array
    clears: Array
    reach: Float[Array, "..."]


def prepare_beam(window: ConeWindow, grid: Grid, x, y, yaw, half_angle, R, band, kind, max_range) -> BeamScalars:
    """The per-beam scalars of :func:`prepare` (same arguments); ``vmap`` it over beams."""
    res = jnp.float32(grid.resolution)
    gx = (x - grid.origin[0]) / res
    gy = (y - grid.origin[1]) / res
    # turn by k quarter turns so the axis is within 45 degrees of u; (u, v) are then
    # k=0: (x, y)   k=1: (y, -x)   k=2: (-x, -y)   k=3: (-y, x)
    k = jnp.mod(jnp.round(yaw / (jnp.pi / 2)).astype(jnp.int32), 4)
    phi = yaw - k.astype(jnp.float32) * jnp.float32(jnp.pi / 2)
    phi = jnp.arctan2(jnp.sin(phi), jnp.cos(phi))  # scalar per beam: in [-pi/4, pi/4]
    su = jnp.select([k == 0, k == 1, k == 2], [gx, gy, -gx], -gy)
    sv = jnp.select([k == 0, k == 1, k == 2], [gy, -gx, -gy], gx)
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    ca, sa = jnp.cos(half_angle), jnp.sin(half_angle)
    c1, s1 = cphi * ca + sphi * sa, sphi * ca - cphi * sa  # edge at phi - alpha
    c2, s2 = cphi * ca - sphi * sa, sphi * ca + cphi * sa  # edge at phi + alpha
    marks, clears, clear_limit = beam_limits(kind, R, max_range, band)
    R = jnp.asarray(R, jnp.float32)
    band = jnp.asarray(band, jnp.float32)
    reach = jnp.where(marks, R + band, jnp.where(clears, clear_limit, 0.0))
    return BeamScalars(k=k, cphi=cphi, sphi=sphi, cos_half=ca, inv_half=1.0 / half_angle, c1=c1, s1=s1, c2=c2,
                       s2=s2, su=su, sv=sv, R=R, band=band, clear_limit=clear_limit, marks=marks, clears=clears,
                       reach=reach)


def _column_du(window: ConeWindow, bs: BeamScalars):
    col = jnp.floor(bs.su).astype(jnp.int32) + window.u_start + jnp.arange(window.n_u, dtype=jnp.int32)
    return col, col.astype(jnp.float32) + 0.5 - bs.su


def segment_count(window: ConeWindow, grid: Grid, bs: BeamScalars) -> Int[Array, ""]:
    """How many segments of :data:`SEG_CELLS` cells one beam's own cone needs, ``sum(seg_n)``
    of :func:`prepare_columns` (the batched update's sort key), without the other columns'
    quantities."""
    _, du_cells = _column_du(window, bs)
    res = jnp.float32(grid.resolution)
    _, seg_n = _own_columns(window, du_cells, bs.c1, bs.s1, bs.c2, bs.s2, bs.reach / res, bs.sv, None)
    return jnp.sum(seg_n)


def prepare_columns(window: ConeWindow, grid: Grid, bs: BeamScalars) -> BeamPrep:
    """The per-column quantities of one beam's window from its :func:`prepare_beam` scalars:
    the :class:`BeamPrep` that :func:`prepare` gives."""
    res = jnp.float32(grid.resolution)
    H, W = grid.shape
    k = bs.k
    col, du_cells = _column_du(window, bs)
    lo, _ = _column_interval(du_cells, bs.c1, bs.s1, bs.c2, bs.s2, jnp.float32(window.reach) / res)
    j0 = jnp.floor(lo + bs.sv - 0.5).astype(jnp.int32) - 1  # first v index of each column
    du = du_cells * res
    dv0 = (j0.astype(jnp.float32) + 0.5 - bs.sv) * res
    # run lines: x-runs (k = 1, 3) live in buffer row iy, y-runs (k = 0, 2) in row H + ix
    line = jnp.select([k == 0, k == 1, k == 2], [H + col, col, H - col - 1], -col - 1)
    x_run = (k == 1) | (k == 3)
    line_ok = jnp.where(x_run, (line >= 0) & (line < H), (line >= H) & (line < H + W))
    seg_o, seg_n = _own_columns(window, du_cells, bs.c1, bs.s1, bs.c2, bs.s2, bs.reach / res, bs.sv, j0)
    return BeamPrep(
        k=k, flip=(k == 1) | (k == 2), cphi=bs.cphi, sphi=bs.sphi, cos_half=bs.cos_half, inv_half=bs.inv_half,
        R=bs.R, band=bs.band, clear_limit=bs.clear_limit, marks=bs.marks, clears=bs.clears, reach=bs.reach,
        col=col, j0=j0, du=du, dv0=dv0, along0=du * bs.cphi + dv0 * bs.sphi, across0=dv0 * bs.cphi - du * bs.sphi,
        line=line.astype(jnp.int32), line_ok=line_ok, du_cells=du_cells, sv=bs.sv, seg_o=seg_o, seg_n=seg_n,
        seg_s=_cumsum(seg_n, block=False) - seg_n)


def prepare(window: ConeWindow, grid: Grid, x, y, yaw, half_angle, R, band, kind, max_range) -> BeamPrep:
    """Per-beam stage of :func:`rasterise` (same arguments); ``vmap`` it over beams.  With a
    window set, prepare with the largest window: the smaller ones use its first columns.
    The same as :func:`prepare_columns` of :func:`prepare_beam`."""
    return prepare_columns(window, grid, prepare_beam(window, grid, x, y, yaw, half_angle, R, band, kind, max_range))


def columns(pp: BeamPrep, n_u: int) -> BeamPrep:
    """The first ``n_u`` columns of a :class:`BeamPrep` (for a smaller window of a set)."""
    cut = lambda a: a[..., :n_u]  # noqa: E731
    return eqx.tree_at(lambda p: (p.col, p.j0, p.du, p.dv0, p.along0, p.across0, p.line, p.line_ok, p.du_cells,
                                  p.seg_o, p.seg_n, p.seg_s),
                       pp, tuple(cut(a) for a in (pp.col, pp.j0, pp.du, pp.dv0, pp.along0, pp.across0, pp.line,
                                                  pp.line_ok, pp.du_cells, pp.seg_o, pp.seg_n, pp.seg_s)))


def run_offset(window: ConeWindow, pp: BeamPrep) -> Int[Array, "... U"]:
    """Cells (>= 0) by which each column's run in ``window`` starts after the prepared one.

    :func:`prepare` starts a column's run where the largest window's cone enters it; a smaller
    window of a set only holds beams reaching ``window.reach``, whose cone enters the column
    no earlier than the disc of that radius does: ``j0_k = max(j0, floor(sv - chord_k - 0.5) -
    1)``, the largest window's rule with its own reach.  The offset is an integer, so a cell's
    geometry (formed from its integer distance to ``j0``) is the same in every window."""
    rc = jnp.float32(window.reach / window.resolution)
    chord = jnp.sqrt(jnp.maximum(rc * rc - pp.du_cells * pp.du_cells, 0.0))
    j0k = jnp.floor(pp.sv[..., None] - chord - 0.5).astype(jnp.int32) - 1
    return jnp.maximum(j0k - pp.j0, 0)


#: cells per segment of :func:`segment_cells` (one block of XLA's vector loop, as :data:`RUN_LANES`)
SEG_CELLS = 16
#: cells of margin on either side of a column's interval of the cone, against float rounding
#: (the class of each cell is still decided on its centre; the margin only widens what is tested)
SEG_MARGIN = 0.5
#: segments a beam's block holds in the batched update (:func:`segment_cells` with ``n_seg =
#: SEG_BLOCK``): a chunk of beams runs as many blocks as its largest beam needs, so a beam
#: evaluates at most ``SEG_BLOCK - 1`` segments past its cone's, and one loop body serves every
#: count (one static count per segment size compiled one loop body each: twice the compile
#: time).  32 rather than 16: each block pays a fixed cost (XLA's loop and its small per-beam
#: ops); at 8192 beams 16 took 223 ms of CPU a call against 213 (one A/B on a loaded machine)
SEG_BLOCK = 32


def _cumsum(x: Int[Array, "... N"], block: bool = True) -> Int[Array, "... N"]:
    """Inclusive cumulative sum along the last axis of small non-negative int32 counts
    (totals below 2 ** 24), as float32 products with triangular matrices: with ``block``, in
    blocks of 16 and then the blocks' totals, else as one ``N x N`` product (cheaper for the
    columns of a batch of beams, dearer for long axes).  XLA's CPU ``cumsum`` (a reduce-window)
    cost several times more than either (measured: 4.8 against 1.9 us a beam for a window's
    columns)."""
    hi = jax.lax.Precision.HIGHEST
    n = x.shape[-1]
    if not block:
        tri = jnp.asarray(np.triu(np.ones((n, n))), jnp.float32)
        return jnp.matmul(x.astype(jnp.float32), tri, precision=hi).astype(jnp.int32)
    nb = -(-n // 16)
    xb = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, nb * 16 - n)]).astype(jnp.float32)
    xb = xb.reshape(x.shape[:-1] + (nb, 16))
    inner = jnp.matmul(xb, jnp.asarray(np.triu(np.ones((16, 16))), jnp.float32), precision=hi)
    off = jnp.matmul(inner[..., -1], jnp.asarray(np.triu(np.ones((nb, nb)), 1), jnp.float32), precision=hi)
    out = (inner + off[..., None]).reshape(x.shape[:-1] + (nb * 16,))[..., :n]
    return out.astype(jnp.int32)


def _own_columns(window: ConeWindow, du_cells, c1, s1, c2, s2, reach_cells, sv, j0):
    """Per column, where the beam's own cone (its reach and opening) lies, in segments of
    :data:`SEG_CELLS` cells: ``(seg_o, seg_n)``, the first cell's offset from ``j0`` and the
    number of segments.  A column never holds more than the window's ``n_v`` cells."""
    lo, hi = _column_interval(du_cells, c1, s1, c2, s2, reach_cells)
    jl = jnp.ceil(lo + sv - 0.5 - SEG_MARGIN)
    jh = jnp.floor(hi + sv - 0.5 + SEG_MARGIN)
    n = jnp.clip(jh - jl + 1.0, 0.0, float(window.n_v))
    # past the reach the chord is 0 and the interval a point: no cell there
    n = jnp.where(jnp.abs(du_cells) <= reach_cells + SEG_MARGIN, n, 0.0)
    seg_n = jnp.ceil(n / SEG_CELLS).astype(jnp.int32)
    if j0 is None:
        return None, seg_n
    # (clipped only so that an empty column's far-off bound converts to int32)
    seg_o = jnp.clip(jl - j0.astype(jnp.float32), -window.n_v, 2 * window.n_v).astype(jnp.int32)
    return seg_o, seg_n


def segment_bound(window: ConeWindow) -> int:
    """Most segments any beam of ``window`` needs: each column holds at most ``n_v`` cells."""
    return window.n_u * -(-window.n_v // SEG_CELLS)


def segment_columns(pp: BeamPrep, n_seg: int) -> Int[Array, " S"]:
    """Column of each of a beam's first ``n_seg`` segments (:func:`segment_cells`; past the
    beam's last segment, its last column): how many columns end at or before it."""
    end = pp.seg_s + pp.seg_n
    return jnp.minimum(_cumsum(jnp.zeros(n_seg, jnp.int32).at[end].add(1, mode="drop")), pp.col.shape[-1] - 1)


def segment_cells(window: ConeWindow, grid: Grid, pp: BeamPrep, n_seg: int, first=0, columns=None) -> Raster:
    """The cells of one beam's own cone in ``n_seg`` segments of :data:`SEG_CELLS` cells,
    from its segment number ``first`` on (an int or a traced int32 scalar: the batched update
    walks a beam's segments in blocks of :data:`SEG_BLOCK`, one loop body for any count).

    Where :func:`cells` evaluates the whole window (every column's run of ``n_v`` cells, most
    of them outside a short or narrow cone), this evaluates only the cells of each column
    that the beam's own cone can reach (``pp.seg_o``, ``pp.seg_n`` of :func:`prepare`, with
    :data:`SEG_MARGIN`), laid out as consecutive segments of a column: segment ``s`` covers
    cells ``seg_o + SEG_CELLS * i .. + SEG_CELLS - 1`` of its column (offsets from ``j0``), in
    run order.  A cell's geometry and class are computed exactly as :func:`cells` computes
    them (the same integer offset from ``j0``), so each cell of the cone is here once with the
    values it has there; the segments past the beam's count, and the cells a segment holds
    beyond its column's interval, are irrelevant (class 0; the former's runs go to the dump
    row).  The beam's cone is covered when ``first + n_seg >= sum(pp.seg_n)``
    (:func:`segment_bound` holds any beam); segments ``first ..`` of successive calls with
    ``first = 0, n_seg, 2 n_seg, ..`` hold each cell once.  ``columns``: these segments'
    columns, ``segment_columns(pp, m)[first:first + n_seg]`` (``m >= first + n_seg``), when
    already computed for all blocks (computed here otherwise).

    Returns:
        A :class:`Raster` of ``n_seg`` runs of :data:`SEG_CELLS` cells.
    """
    H, W = grid.shape
    S = SEG_CELLS
    res = jnp.float32(grid.resolution)
    n_u = pp.col.shape[-1]
    # column of segment s: how many columns end at or before it, i.e. those ending before
    # ``first`` plus a running count of the columns ending at each of the n_seg segments
    end = pp.seg_s + pp.seg_n
    first = jnp.asarray(first, jnp.int32)
    s = first + jnp.arange(n_seg, dtype=jnp.int32)
    if columns is None:
        rel = end - first
        hist = jnp.zeros(n_seg, jnp.int32).at[jnp.where(rel >= 0, rel, n_seg)].add(1, mode="drop")
        base = jnp.sum((rel < 0).astype(jnp.int32))
        c = jnp.minimum(base + _cumsum(hist), n_u - 1)
    else:
        c = columns
    valid = s < end[-1]
    i = s - pp.seg_s[c]
    o0 = pp.seg_o[c] + S * i
    # the per-segment values are materialised before the per-cell loop (fused into it, each
    # cell would repeat its segment's gathers)
    dv0, along0, across0, du, o0, valid = jax.lax.optimization_barrier(
        (pp.dv0[c], pp.along0[c], pp.across0[c], pp.du[c], o0, valid))
    t = jnp.arange(S, dtype=jnp.int32)[None, :]
    o = o0[:, None] + jnp.where(pp.flip, S - 1 - t, t)  # v index - j0 of cell t
    tf = o.astype(jnp.float32) * res
    dv = dv0[:, None] + tf
    along = along0[:, None] + tf * pp.sphi
    across = across0[:, None] + tf * pp.cphi
    du = du[:, None]
    r = jnp.sqrt(du * du + dv * dv)
    inside = along >= r * pp.cos_half
    theta = bearing_narrow(across, along) if window.max_half_angle <= np.pi / 8 else bearing(across, along)
    a2 = jnp.square(theta * pp.inv_half)
    marks = (pp.marks & valid)[:, None]
    clears = (pp.clears & valid)[:, None]
    is_mark = inside & marks & (jnp.abs(r - pp.R) <= pp.band)
    is_clear = inside & clears & (r < pp.clear_limit) & ~is_mark
    cone = jnp.where(is_mark, MARKING, jnp.where(is_clear, CLEARING, IRRELEVANT)).astype(jnp.int8)

    k = pp.k
    j = pp.j0[c][:, None] + o
    cc = pp.col[c][:, None]
    ix = jnp.select([k == 0, k == 1, k == 2], [cc, -j - 1, -cc - 1], j)
    iy = jnp.select([k == 0, k == 1, k == 2], [j, cc, -j - 1], -cc - 1)
    inb = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    cls = jnp.where(inb, cone, IRRELEVANT).astype(jnp.int8)
    flat = jnp.where(cls > 0, iy * W + ix, H * W).astype(jnp.int32)

    j_first = pp.j0[c] + o0
    first = jnp.where(pp.flip, -j_first - S, j_first)
    run_len = jnp.where((k == 1) | (k == 3), W, H)
    pad = window.pad
    ok = valid & pp.line_ok[c] & (first >= -pad) & (first <= run_len)
    row = jnp.where(ok, pp.line[c], H + W).astype(jnp.int32)
    start = jnp.where(ok, first + pad, 0).astype(jnp.int32)
    return Raster(row=row, start=start, flip=pp.flip, flat=flat, r=r, a2=a2, theta=theta, klass=cls, cone=cone)


def cells(window: ConeWindow, grid: Grid, pp: BeamPrep, off: Int[Array, " U"] | None = None) -> Raster:
    """Per-cell stage of :func:`rasterise` for one beam's :class:`BeamPrep` (its first
    ``window.n_u`` columns are used).  ``off``: the window's :func:`run_offset` when already
    computed (computed here otherwise; batched callers compute it per beam beforehand, or XLA
    fuses the per-column square root into the per-cell loop)."""
    if pp.col.shape[-1] != window.n_u:
        pp = columns(pp, window.n_u)
    H, W = grid.shape
    n_v = window.n_v
    res = jnp.float32(grid.resolution)
    # cells are laid out in run order (increasing grid index): where v runs against the grid
    # index (flip), cell t of a column sits at v index j0 + n_v - 1 - t
    # (the offset from j0 is formed as an integer, so a cell gets bit-identical geometry in
    # every window of a set and in either walking direction)
    # offset of each column's run from j0 (0 in the largest window, see :func:`run_offset`)
    if not window.own_start:
        off = jnp.zeros((window.n_u, 1), jnp.int32)
    else:
        off = (run_offset(window, pp) if off is None else off[:window.n_u])[:, None]
    t = jnp.arange(n_v, dtype=jnp.int32)[None, :]
    o = off + jnp.where(pp.flip, n_v - 1 - t, t)  # v index - j0 of cell t
    tf = o.astype(jnp.float32) * res
    dv = pp.dv0[:, None] + tf
    along = pp.along0[:, None] + tf * pp.sphi
    across = pp.across0[:, None] + tf * pp.cphi
    du = pp.du[:, None]
    r = jnp.sqrt(du * du + dv * dv)
    inside = along >= r * pp.cos_half
    # inside a cone of half angle <= pi / 8 every cell is within pi / 8 of the axis
    theta = bearing_narrow(across, along) if window.max_half_angle <= np.pi / 8 else bearing(across, along)
    a2 = jnp.square(theta * pp.inv_half)
    is_mark = inside & pp.marks & (jnp.abs(r - pp.R) <= pp.band)
    is_clear = inside & pp.clears & (r < pp.clear_limit) & ~is_mark
    cone = jnp.where(is_mark, MARKING, jnp.where(is_clear, CLEARING, IRRELEVANT)).astype(jnp.int8)

    # grid indices (only needed by consumers of ``flat`` / ``klass``; dropped under jit otherwise)
    k = pp.k
    j = pp.j0[:, None] + o
    c = pp.col[:, None]
    ix = jnp.select([k == 0, k == 1, k == 2], [c, -j - 1, -c - 1], j)
    iy = jnp.select([k == 0, k == 1, k == 2], [j, c, -j - 1], -c - 1)
    inb = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    cls = jnp.where(inb, cone, IRRELEVANT).astype(jnp.int8)
    flat = jnp.where(cls > 0, iy * W + ix, H * W).astype(jnp.int32)

    # run addresses: the lowest grid index along the run, padded
    j0 = pp.j0 + off[:, 0]
    first = jnp.where(pp.flip, -j0 - n_v, j0)
    run_len = jnp.where((k == 1) | (k == 3), W, H)
    pad = window.pad
    ok = pp.line_ok & (first >= -pad) & (first <= run_len)
    row = jnp.where(ok, pp.line, H + W).astype(jnp.int32)
    start = jnp.where(ok, first + pad, 0).astype(jnp.int32)
    return Raster(row=row, start=start, flip=pp.flip, flat=flat, r=r, a2=a2, theta=theta, klass=cls, cone=cone)


def rasterise(window: ConeWindow, grid: Grid, x, y, yaw, half_angle, R, band, kind, max_range) -> Raster:
    """Rasterise one 2D beam into its static window (pure; ``vmap`` it over beams).

    Args:
        window: static window shape from :func:`cone_window`.
        grid: a 2D grid.
        x, y, yaw: sensor pose in the map frame (m, m, rad), scalars.
        half_angle: half opening angle (rad), at most ``window.max_half_angle``.
        R: effective range (m) from :func:`classify_readings`.
        band: marking half-width (m) around ``R``.
        kind: reading kind (``HIT``, ``NO_ECHO``, ``TOO_CLOSE``, ``IGNORED``).
        max_range: the sensor's maximum range (m).

    Returns:
        A :class:`Raster` of ``window.n_u`` runs of ``window.n_v`` cells.
    """
    return cells(window, grid, prepare(window, grid, x, y, yaw, half_angle, R, band, kind, max_range))


def run_buffer_shape(grid: Grid, window: ConeWindow) -> tuple[int, int]:
    """Shape ``(H + W + 1, max(H, W) + 2 pad)`` of the run buffer (see :class:`Raster`)."""
    H, W = grid.shape
    return H + W + 1, max(H, W) + 2 * window.pad


_RUN_DN = jax.lax.ScatterDimensionNumbers(update_window_dims=(1, 2), inserted_window_dims=(),
                                          scatter_dims_to_operand_dims=(0, 1))
_RUN_GDN = jax.lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(0,),
                                          start_index_map=(0, 1))


def scatter_runs(grid: Grid, window: ConeWindow, row, start, values) -> Float[Array, "H W"]:
    """Sum run values into an ``(H, W)`` grid: one slice scatter-add of ``n_v`` cells per run.

    Args:
        row, start: ``(..., n_u)`` run addresses from :func:`rasterise`.
        values: ``(..., n_u, n_v)`` float32 per-cell values (0 where a cell is not updated).
    """
    buf = jnp.zeros(run_buffer_shape(grid, window), jnp.float32)
    return crop_runs(grid, window, add_runs(buf, window, row, start, values))


def add_runs(buf, window: ConeWindow, row, start, values):
    """Slice scatter-add of ``(..., n_u, n_v)`` run-order values into a run buffer."""
    idx = jnp.stack([row.reshape(-1), start.reshape(-1)], axis=-1)
    return jax.lax.scatter_add(buf, idx, values.reshape(-1, 1, values.shape[-1]), _RUN_DN,
                               mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def crop_runs(grid: Grid, window: ConeWindow, buf) -> Float[Array, "H W"]:
    """Fold a run buffer back onto the ``(H, W)`` grid (rows plus transposed columns)."""
    H, W = grid.shape
    pad = window.pad
    return buf[:H, pad:pad + W] + buf[H:H + W, pad:pad + H].T


def run_buffer(grid: Grid, window: ConeWindow, field, fill) -> Array:
    """Lay an ``(H, W)`` field out as a run buffer (rows, then columns, padded with ``fill``)."""
    H, W = grid.shape
    pad = window.pad
    rows_n, width = run_buffer_shape(grid, window)
    top = jnp.pad(field, ((0, 0), (pad, width - W - pad)), constant_values=fill)
    mid = jnp.pad(field.T, ((0, 0), (pad, width - H - pad)), constant_values=fill)
    dump = jnp.full((1, width), fill, field.dtype)
    return jnp.concatenate([top, mid, dump], axis=0)


def gather_runs(buffer, window: ConeWindow, row, start, n: int | None = None) -> Array:
    """Read ``(..., n_u, n)`` cells of a run buffer (:func:`run_buffer`) at run addresses
    (in the layout of :func:`cells`; ``n`` cells a run, default ``window.n_v``, or
    :data:`SEG_CELLS` for :func:`segment_cells`)."""
    n = window.n_v if n is None else int(n)
    idx = jnp.stack([row.reshape(-1), start.reshape(-1)], axis=-1)
    out = jax.lax.gather(buffer, idx, _RUN_GDN, slice_sizes=(1, n),
                         mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    return out.reshape(row.shape + (n,))


__all__ = ["ConeWindow", "cone_window", "cone_windows", "Raster", "BeamPrep", "BeamScalars", "prepare",
           "prepare_beam", "prepare_columns", "segment_count", "columns", "cells",
           "SEG_CELLS", "SEG_MARGIN", "SEG_BLOCK", "segment_bound", "segment_columns", "segment_cells",
           "rasterise", "run_offset", "add_runs", "crop_runs", "beam_limits", "bearing",
           "run_buffer_shape", "scatter_runs", "run_buffer", "gather_runs"]
