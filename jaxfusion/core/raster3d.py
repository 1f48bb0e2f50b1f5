"""3D pencil-beam rasterisation: which voxels an elliptical sonar cone touches, and how.

Geometry only, as :mod:`jaxfusion.core.raster2d` is in 2D (no sensor model, no map values).

**The cone.**  A beam at ``(x, y, z)`` with heading ``yaw`` (rad, counter-clockwise from +x)
and elevation ``pitch`` (rad, positive up; ``-pi/2`` looks straight down) has the orthonormal
frame (:func:`beam_frame`)

* ``a = (cos p cos y, cos p sin y, sin p)``, the axis;
* ``h = (-sin y, cos y, 0)``, the horizontal direction across the axis (the ``fov`` direction);
* ``b = (-sin p cos y, -sin p sin y, cos p)``, completing it (the ``fov_v`` direction).

A cell centre at offset ``d`` from the sensor has the two bearings
``theta_h = atan2(|d.h|, d.a)`` and ``theta_v = atan2(|d.b|, d.a)`` (with
:func:`jaxfusion.core.raster2d.bearing`, vectorised, no ``atan2``) and the squared normalised
bearing ``a2 = (theta_h / half_h)^2 + (theta_v / half_v)^2``; it lies *inside* the beam when
``d.a > 0`` and ``a2 <= 1``.  ``theta`` (the angle from the axis) is
``atan2(sqrt((d.h)^2 + (d.b)^2), d.a)``.  The class is decided on the cell centre exactly as in
2D: marking ``|r - R| <= band``, clearing ``r < R - band`` (to ``max_range`` for no echo),
irrelevant otherwise or outside the grid (flat index sentinel ``D * H * W``).

**The window** (:class:`ConeWindow3D`) is static, sized from ``max_range / resolution``, the
largest opening angles and (optionally) the largest tilt of a beam from its dominant grid axis,
never from the data.  Per beam:

* ``u`` is the grid axis closest to the beam axis (``|a_u|`` largest); the window holds ``n_u``
  slices ``u = const`` stepping away from the sensor in the beam's direction;
* of the two other axes, ``v`` is the one along which the cone's cross-section is *thinner*
  (the larger diagonal entry of the cone's quadratic form), ``w`` the other;
* in each slice, ``n_w`` columns along ``w`` start where the slice's cross-section starts
  (it scales linearly with the distance, so it is computed once per beam); each column is a
  *run* of ``n_v`` consecutive cells along ``v`` starting where the cone enters that column,
  from the exact intersection of the column's line with the bounding elliptic (quadric) cone
  ``(d.h / tan half_h)^2 + (d.b / tan half_v)^2 <= (d.a)^2``, which contains the beam.

For the Imagenex 881L's 20 x 1.8 degree fan to 10 m at 0.1 m, looking down (tilt <= 30 deg),
that is about 103 x 41 x 9 cells instead of a 203^3 cube.  Runs are addressed in a flat *run
buffer* (:func:`run_buffer_size_3d`): the grid laid out three times, as lines along x, along y
and along z, each line padded by ``n_v`` cells on both sides, plus a dump run; an update is then
one slice scatter-add of ``n_v`` cells per run (:func:`scatter_runs_3d`).

**The beam's own runs.**  The window is sized for the longest and most tilted beam; the batched
update evaluates only the runs a beam's own cone can touch (:func:`prepare_3d`,
:func:`run_columns_3d`): per slice, the columns of the section of its own opening (one column of
margin each side), up to its own reach, numbered slice by slice, and walked in blocks of
:data:`RUN_BLOCK` runs with the window's per-column arithmetic (:func:`_columns_at`, one copy),
so a cell has the same geometry either way.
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
from jaxfusion.codes import CLEARING, IRRELEVANT, MARKING
from jaxfusion.core.grid import Grid
from jaxfusion.core.raster2d import _cumsum, beam_limits, bearing, bearing_narrow

_SLACK, _MARGIN = 1.03, 2

#: Largest tilt (rad) of any direction from its dominant grid axis: ``acos(1 / sqrt(3))``.
ALL_TILTS = math.acos(1.0 / math.sqrt(3.0))


class ConeWindow3D(eqx.Module):
    """Static shape of the per-beam 3D window.

    Attributes:
        resolution: grid resolution (m).
        reach: farthest distance from the sensor a cell can be touched at (m): the largest
            ``max_range`` plus the largest marking band.
        max_half_h, max_half_v: widest half opening angles the window covers (rad).
        max_tilt: largest angle (rad) between a beam axis and its dominant grid axis.
        n_u: slices along the dominant axis; n_w: columns per slice; n_v: cells per run.
    """

    resolution: float = eqx.field(static=True)
    reach: float = eqx.field(static=True)
    max_half_h: float = eqx.field(static=True)
    max_half_v: float = eqx.field(static=True)
    max_tilt: float = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_w: int = eqx.field(static=True)
    n_v: int = eqx.field(static=True)

    @property
    def pad(self) -> int:
        """Run-buffer padding (cells each side of a line): ``n_v``."""
        return self.n_v

    @property
    def size(self) -> int:
        return self.n_u * self.n_w * self.n_v

    @property
    def n_runs(self) -> int:
        return self.n_u * self.n_w


def beam_frame(yaw, pitch):
    """Axis ``a``, across ``h`` and vertical-ish ``b`` unit vectors, each a tuple ``(x, y, z)``."""
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    zero = jnp.zeros_like(cy)
    return (cp * cy, cp * sy, sp), (-sy, cy, zero), (-sp * cy, -sp * sy, cp)


def _quadric(a, h, b, th, tv):
    """``M = h h^T / th^2 + b b^T / tv^2 - a a^T`` as a nested 3 x 3 tuple."""
    ih, iv = 1.0 / (th * th), 1.0 / (tv * tv)
    return tuple(tuple(h[i] * h[j] * ih + b[i] * b[j] * iv - a[i] * a[j] for j in range(3))
                 for i in range(3))


def _section(M, s, u, v, w):
    """Cross-section of the quadric cone by the plane ``d_u = s`` (unit distance along ``u``):
    the ellipse ``x^T A x + 2 q^T x + c <= 0`` in ``x = (d_v, d_w)``; returns its centre
    ``(cv, cw)``, ``k = q^T A^-1 q - c`` and ``A``'s entries."""
    avv, avw, aww = M[v][v], M[v][w], M[w][w]
    qv, qw, c = s * M[u][v], s * M[u][w], M[u][u]
    det = avv * aww - avw * avw
    inv_vv, inv_vw, inv_ww = aww / det, -avw / det, avv / det
    cv = -(inv_vv * qv + inv_vw * qw)
    cw = -(inv_vw * qv + inv_ww * qw)
    k = qv * (inv_vv * qv + inv_vw * qw) + qw * (inv_vw * qv + inv_ww * qw) - c
    return cv, cw, k, avv, avw, aww, det


@functools.lru_cache(maxsize=256)
def _size_np(half_h: float, half_v: float, max_tilt: float):
    """Largest run span along ``v`` and column span along ``w`` (per unit distance along
    ``u``) over all beam headings and elevations within ``max_tilt`` of their dominant axis,
    sampled densely (both are Lipschitz in the angles; the caller adds margins).  Memoised:
    the sample costs ~0.2 s of NumPy and every 3D configuration sizes its window with it."""
    yaw = np.linspace(-np.pi, np.pi, 721)[:, None]
    pitch = np.linspace(-np.pi / 2, np.pi / 2, 361)[None, :]
    yaw, pitch = np.broadcast_arrays(yaw, pitch)
    yaw, pitch = yaw.ravel(), pitch.ravel()
    a, h, b = (tuple(np.asarray(c, np.float64) for c in vec) for vec in beam_frame(yaw, pitch))
    a = tuple(np.broadcast_to(c, yaw.shape) for c in a)
    h = tuple(np.broadcast_to(c, yaw.shape) for c in h)
    b = tuple(np.broadcast_to(c, yaw.shape) for c in b)
    M = _quadric(a, h, b, math.tan(half_h), math.tan(half_v))
    absa = np.abs(np.stack(a))
    dom = np.argmax(absa, axis=0)
    tilt = np.arccos(np.clip(np.max(absa, axis=0), -1.0, 1.0))
    keep = tilt <= max_tilt + 1e-9
    span_v = np.zeros(yaw.shape)
    span_w = np.zeros(yaw.shape)
    for u in range(3):
        o1, o2 = [i for i in range(3) if i != u]
        sel = keep & (dom == u)
        for v, w in ((o1, o2), (o2, o1)):
            pick = sel & ((M[o1][o1] >= M[o2][o2]) if v == o1 else (M[o1][o1] < M[o2][o2]))
            s = np.sign(a[u])
            _, _, k, avv, _, _, det = _section(M, s, u, v, w)
            with np.errstate(invalid="ignore", divide="ignore"):
                sv = 2.0 * np.sqrt(np.maximum(k, 0.0) / avv)
                sw = 2.0 * np.sqrt(np.maximum(k, 0.0) * avv / det)
            span_v = np.where(pick, sv, span_v)
            span_w = np.where(pick, sw, span_w)
    return float(np.max(span_v[keep])), float(np.max(span_w[keep]))


def cone_window_3d(resolution: float, max_range: float, max_fov: float, max_fov_v: float,
                   max_band: float = 0.0, max_tilt: float | None = None, run_multiple: int = 1) -> ConeWindow3D:
    """Size the static 3D window for beams up to ``max_range`` (m), opening angles up to
    ``max_fov`` across and ``max_fov_v`` vertically (rad), a marking band up to ``max_band``
    (m), at ``resolution`` (m).

    Args:
        max_tilt: the largest angle (rad) between a beam axis and the grid axis closest to it;
            ``None`` (default) covers every orientation (``acos(1/sqrt(3))`` = 54.7 deg).  A
            down-looking sonar scanned +-30 deg across track needs ``radians(30)``, which makes
            the window several times smaller.  Beams tilted further are refused by the
            public update functions.
        run_multiple: ``n_v`` (cells a run) rounded up to a multiple of it.  The batched 3D
            update uses :data:`RUN_MULTIPLE`: a run whose length is a multiple of 4 is added
            with whole vector loads and stores, one that is not with masked ones, which this
            2-core AMD EPYC executes several times slower (a 5-cell run cost 35-58 ns to
            scatter, an 8-cell one 19-20 and a 4-cell one 11).  The extra cells of a run lie
            past the cone on its column, so they are irrelevant and change nothing.

    Raises:
        ValueError: for a non-positive resolution or range, a negative band, an opening angle
            outside (0, pi), a tilt outside [0, 54.7 deg], a ``run_multiple`` that is not a
            positive int, or angles so wide that the cone
            would reach 90 degrees from the dominant axis (``max_tilt`` plus the wider half
            angle must stay below 85 degrees).
    """
    res = V.positive("resolution", resolution)
    rmax = V.positive("max_range", max_range)
    fh, fv = float(max_fov), float(max_fov_v)
    if not (0.0 < fh < math.pi):
        raise ValueError(f"max_fov must lie in (0, pi) rad, got {max_fov!r}")
    if not (0.0 < fv < math.pi):
        raise ValueError(f"max_fov_v must lie in (0, pi) rad, got {max_fov_v!r}")
    band = float(max_band)
    if not (band >= 0.0 and math.isfinite(band)):
        raise ValueError(f"max_band must be >= 0, got {max_band!r}")
    tilt = ALL_TILTS if max_tilt is None else float(max_tilt)
    if isinstance(run_multiple, bool) or int(run_multiple) != run_multiple or run_multiple < 1:
        raise ValueError(f"run_multiple must be a positive int, got {run_multiple!r}")
    if not (0.0 <= tilt <= ALL_TILTS + 1e-12):
        raise ValueError(f"max_tilt must lie in [0, {ALL_TILTS:.4f}] rad, got {max_tilt!r}")
    if tilt + max(fh, fv) / 2 >= math.radians(85.0):
        raise ValueError(f"max_fov / max_fov_v too wide for a 3D pencil-beam window: the cone would "
                         f"reach {math.degrees(tilt + max(fh, fv) / 2):.1f} deg from its dominant axis "
                         f"(max_tilt {math.degrees(tilt):.1f} deg); it must stay below 85 deg")
    reach = rmax + band
    rc = reach / res
    span_v, span_w = _size_np(fh / 2, fv / 2, tilt)
    # cell centres up to reach + sqrt(3)/2 cells from the sensor may matter along u
    rho = rc + 1.0
    n_v = int(math.floor(rho * span_v * _SLACK)) + _MARGIN
    n_v = -(-n_v // int(run_multiple)) * int(run_multiple)
    n_w = int(math.floor(rho * span_w * _SLACK)) + _MARGIN
    n_u = int(math.ceil(rc)) + 2
    return ConeWindow3D(resolution=res, reach=reach, max_half_h=fh / 2, max_half_v=fv / 2,
                        max_tilt=tilt, n_u=n_u, n_w=n_w, n_v=n_v)


class Raster3D(eqx.Module):
    """The cells of one beam's 3D window (with a leading ``B`` axis for a batch).

    The window is ``n_u x n_w`` runs of ``n_v`` cells; run ``(k, m)`` covers consecutive grid
    cells along the beam's run axis ``v`` in increasing grid index.

    Attributes:
        axis: int32 ``()``, the run axis ``v`` (0 = x, 1 = y, 2 = z).
        start: ``(n_u, n_w)`` int32 offset of each run's first cell in the flat run buffer
            (:func:`run_buffer_size_3d`); runs that miss the grid point at the dump run.
        flat: ``(n_u, n_w, n_v)`` int32 row-major index into ``(D, H, W)``, or ``D * H * W``
            (sentinel) where the cell is irrelevant or outside the grid.
        r: ``(n_u, n_w, n_v)`` float32 distance (m) from the sensor to the cell centre.
        a2: ``(n_u, n_w, n_v)`` float32 squared normalised bearing
            ``(theta_h / half_h)^2 + (theta_v / half_v)^2``.
        theta: ``(n_u, n_w, n_v)`` float32 angle from the beam axis (rad).
        klass: ``(n_u, n_w, n_v)`` int8 class: 0 irrelevant (or outside the grid), 1 clearing,
            2 marking.
        cone: ``(n_u, n_w, n_v)`` int8 class ignoring the grid's bounds (cells off the grid
            along ``v`` fall into the run buffer's padding, so updates need no bounds test).
    """

    axis: Int[Array, "..."]
    start: Int[Array, "... U Wn"]
    flat: Int[Array, "... U Wn V"]
    r: Float[Array, "... U Wn V"]
    a2: Float[Array, "... U Wn V"]
    theta: Float[Array, "... U Wn V"]
    klass: Int[Array, "... U Wn V"]
    cone: Int[Array, "... U Wn V"]


class Columns3D(eqx.Module):
    """Per-beam and per-column quantities of a window (``(n_u, n_w)`` arrays and scalars), the
    inputs of the per-cell stage.  Distances in cells unless noted.

    Attributes:
        along0, h0, b0: ``(n_u, n_w)`` components along ``a``, ``h``, ``b`` of the offset from
            the sensor to the run's first cell centre.
        step_a, step_h, step_b: ``()`` their change per cell along ``v``.
        iu, iw: ``(n_u, n_w)`` grid index along ``u`` and ``w`` of each run; iv0: its first
            index along ``v``.
        perm: ``(3,)`` int32 the axes ``(u, v, w)``.
        start: ``(n_u, n_w)`` run-buffer offsets.
    """

    along0: Float[Array, "... U Wn"]
    h0: Float[Array, "... U Wn"]
    b0: Float[Array, "... U Wn"]
    step_a: Float[Array, "..."]
    step_h: Float[Array, "..."]
    step_b: Float[Array, "..."]
    iu: Int[Array, "... U Wn"]
    iw: Int[Array, "... U Wn"]
    iv0: Int[Array, "... U Wn"]
    perm: Int[Array, "... 3"]
    start: Int[Array, "... U Wn"]


def run_buffer_size_3d(grid: Grid, window: ConeWindow3D) -> int:
    """Length of the flat run buffer: x-lines ``D*H*(W+2n_v)``, y-lines ``D*W*(H+2n_v)``,
    z-lines ``H*W*(D+2n_v)``, then one dump run of ``n_v`` cells."""
    D, H, W = grid.shape
    n = window.pad
    return D * H * (W + 2 * n) + D * W * (H + 2 * n) + H * W * (D + 2 * n) + n


def _run_offsets(grid: Grid, window: ConeWindow3D):
    D, H, W = grid.shape
    n = window.pad
    base_y = D * H * (W + 2 * n)
    base_z = base_y + D * W * (H + 2 * n)
    dump = base_z + H * W * (D + 2 * n)
    return base_y, base_z, dump


class BeamSlices3D(eqx.Module):
    """Per-beam and per-slice quantities of a beam's window (the cheap part of rasterising; a
    leading ``B`` axis for a batch), from which the columns of the window (:func:`columns_3d`)
    or of the beam's own cone run by run (:func:`run_columns_3d`) follow.  Distances in cells;
    vectors in the beam's ``(u, v, w)`` axes.

    Attributes:
        perm: ``(3,)`` int32 the axes ``(u, v, w)``; s: ``+-1``, the beam's direction along ``u``.
        a, h, b: ``(3,)`` the beam frame (:func:`beam_frame`); g: ``(3,)`` the sensor in cells.
        avv, avw, aww, muu, qv, qw: the quadric cone's entries (:func:`_section`).
        size: ``(3,)`` int32 the grid's cells along ``u``, ``v``, ``w``; base, stride_u,
            stride_w: a run's offset in the run buffer is ``base + stride_u iu + stride_w iw
            + iv0`` (its lines along ``v``, padded).
        iu, rho: ``(n_u,)`` grid index along ``u`` of each slice and its centre plane's distance
            along the beam's ``u`` direction; iw0: ``(n_u,)`` its first column along ``w``.
        run_n: ``(n_u,)`` int32 columns of each slice that the beam's own cone (its reach and
            opening) can touch, ``iw0 ..  iw0 + run_n - 1`` (at most ``n_w``; 0 past the reach);
            run_s: ``(n_u,)`` the runs of the slices before it (the beam's runs are numbered
            slice by slice, :func:`run_columns_3d`).
    """

    perm: Int[Array, "... 3"]
    s: Float[Array, "..."]
    a: Float[Array, "... 3"]
    h: Float[Array, "... 3"]
    b: Float[Array, "... 3"]
    g: Float[Array, "... 3"]
    avv: Float[Array, "..."]
    avw: Float[Array, "..."]
    aww: Float[Array, "..."]
    muu: Float[Array, "..."]
    qv: Float[Array, "..."]
    qw: Float[Array, "..."]
    size: Int[Array, "... 3"]
    base: Int[Array, "..."]
    stride_u: Int[Array, "..."]
    stride_w: Int[Array, "..."]
    iu: Int[Array, "... U"]
    rho: Float[Array, "... U"]
    iw0: Int[Array, "... U"]
    run_n: Int[Array, "... U"]
    run_s: Int[Array, "... U"]


#: float slack (cells) past a beam's reach before a slice is left out of its own cone: the
#: centres of a slice lie ``rho`` cells from the sensor along ``u``, never nearer in range
REACH_SLACK = 0.25


def _line_tables(grid: Grid, window: ConeWindow3D):
    """Run-buffer layout per run axis ``v`` (rows): the base of its lines and the stride of a
    grid index along x, y, z (1 along ``v``: consecutive cells), from :func:`_run_offsets`."""
    D, H, W = grid.shape
    n = window.pad
    base_y, base_z, _ = _run_offsets(grid, window)
    strides = np.array([[1, W + 2 * n, H * (W + 2 * n)],
                        [H + 2 * n, 1, W * (H + 2 * n)],
                        [D + 2 * n, W * (D + 2 * n), 1]], np.int32)
    return np.array([n, base_y + n, base_z + n], np.int32), strides


def prepare_3d(window: ConeWindow3D, grid: Grid, x, y, z, yaw, pitch, half_h, half_v, reach=None) -> BeamSlices3D:
    """Per-beam stage of :func:`rasterise_3d` (scalars in; ``vmap`` it over beams).

    ``reach`` (m): how far the beam touches cells (for :attr:`BeamSlices3D.run_n`); None: the
    window's reach (every slice's columns of the section).
    """
    D, H, W = grid.shape
    n_u, n_w = window.n_u, window.n_w
    res = jnp.float32(grid.resolution)
    g = jnp.stack([(x - grid.origin[0]) / res, (y - grid.origin[1]) / res, (z - grid.origin[2]) / res])
    a, h, b = beam_frame(yaw, pitch)
    M = _quadric(a, h, b, jnp.tan(half_h), jnp.tan(half_v))
    a, h, b = jnp.stack(a), jnp.stack(h), jnp.stack(b)
    M = jnp.stack([jnp.stack(row) for row in M])
    u = jnp.argmax(jnp.abs(a)).astype(jnp.int32)  # the first of equals, as a tie-break
    o1 = jnp.where(u == 0, 1, 0)
    o2 = jnp.where(u == 2, 1, 2)
    thin = M[o1, o1] >= M[o2, o2]
    v = jnp.where(thin, o1, o2)
    w = jnp.where(thin, o2, o1)
    perm = jnp.stack([u, v, w]).astype(jnp.int32)
    Mp = M[perm][:, perm]
    a, h, b, g = a[perm], h[perm], b[perm], g[perm]

    s = jnp.where(a[0] >= 0, 1.0, -1.0)
    avv, avw, aww = Mp[1, 1], Mp[1, 2], Mp[2, 2]
    muv, muw, muu = Mp[0, 1], Mp[0, 2], Mp[0, 0]
    det = jnp.maximum(avv * aww - avw * avw, 1e-30)
    qv, qw = s * muv, s * muw
    cw1 = -((-avw / det) * qv + (avv / det) * qw)
    k1 = qv * ((aww / det) * qv - (avw / det) * qw) + qw * (-(avw / det) * qv + (avv / det) * qw) - muu
    k1 = jnp.maximum(k1, 0.0)
    hw1 = jnp.sqrt(k1 * avv / det)  # half extent of the section along w at unit distance

    gu, gw = g[0], g[2]
    kk = jnp.arange(n_u, dtype=jnp.int32)
    si = jnp.where(s > 0, 1, -1).astype(jnp.int32)
    iu = jnp.floor(gu).astype(jnp.int32) + si * kk  # (n_u,)
    rho = s * (iu.astype(jnp.float32) + 0.5 - gu)  # distance along the beam's u direction
    rho_pos = jnp.maximum(rho, 0.0)
    wlo = rho_pos * (cw1 - hw1)
    iw0 = jnp.ceil(gw + wlo - 0.5).astype(jnp.int32) - 1
    # the section's last column (one of margin, as the first): a column past it holds no cell
    # of the bounding cone, which contains the beam's
    iw1 = jnp.floor(gw + rho_pos * (cw1 + hw1) - 0.5).astype(jnp.int32) + 1
    run_n = jnp.clip(iw1 - iw0 + 1, 0, n_w)
    if reach is not None:
        reach_c = jnp.asarray(reach, jnp.float32) / res
        run_n = jnp.where((rho <= reach_c + REACH_SLACK) & (reach_c > 0), run_n, 0)
    run_n = run_n.astype(jnp.int32)
    bases, strides = _line_tables(grid, window)
    row = jnp.asarray(strides)[v]
    return BeamSlices3D(perm=perm, s=s, a=a, h=h, b=b, g=g, avv=avv, avw=avw, aww=aww, muu=muu, qv=qv, qw=qw,
                        size=jnp.asarray(np.array([W, H, D], np.int32))[perm], base=jnp.asarray(bases)[v],
                        stride_u=row[u], stride_w=row[w], iu=iu, rho=rho, iw0=iw0, run_n=run_n,
                        run_s=_cumsum(run_n, block=False) - run_n)


def _first_cells(window: ConeWindow3D, bp: BeamSlices3D, k, iw):
    """Grid index along ``v`` of the first cell of the runs of columns ``iw`` of slices ``k``:
    one cell before the column's line enters the quadric cone (:func:`_columns_at`)."""
    n_p = window.pad
    g = bp.g
    dw = iw.astype(jnp.float32) + 0.5 - g[2]
    rr = bp.rho[k]
    # v interval of the column's line inside the quadric cone: avv t^2 + 2 B t + C <= 0
    B = bp.avw * dw + rr * bp.qv
    C = bp.aww * dw * dw + 2.0 * rr * bp.qw * dw + rr * rr * bp.muu
    disc = B * B - bp.avv * C
    vlo = (-B - jnp.sqrt(jnp.maximum(disc, 0.0))) / bp.avv
    iv0 = jnp.ceil(g[1] + vlo - 0.5).astype(jnp.int32) - 1
    return jnp.clip(iv0, -2 * n_p - 2, 2**20)  # far-off columns: keep the arithmetic bounded


def _columns_at(window: ConeWindow3D, grid: Grid, bp: BeamSlices3D, k, iw, ok=None, iv0=None) -> Columns3D:
    """The columns ``iw`` (grid index along ``w``) of slices ``k`` (``k`` and ``iw`` of one
    shape): where each column's run starts and its first cell's offset.  One copy of the
    arithmetic for the window (:func:`columns_3d`) and the runs (:func:`run_columns_3d`), so a
    cell has the same geometry in both.  ``ok``: False sends a run to the dump run.

    ``iv0``: the runs' first cells (:func:`_first_cells`) when the caller has them.  Both the
    cells' geometry and the run's address follow from ``iv0``, and XLA recomputes an
    elementwise value in every fusion that reads it (an optimisation barrier does not survive
    the CPU pipeline), where the float expression under its ``ceil`` may round differently: a
    column whose entry lies within an ulp of a cell boundary then has its values written one
    cell off along ``v``.  The batched update therefore computes ``iv0`` one loop step ahead
    and carries it (:func:`run_heads_3d`), so both read the same integers."""
    n_v, n_p = window.n_v, window.pad
    a, h, b, g = bp.a, bp.h, bp.b, bp.g
    dw = iw.astype(jnp.float32) + 0.5 - g[2]
    rr = bp.rho[k]
    if iv0 is None:
        iv0 = _first_cells(window, bp, k, iw)
    dv0 = iv0.astype(jnp.float32) + 0.5 - g[1]
    du = rr * bp.s
    # the offset of the first cell in the beam frame
    along0 = du * a[0] + dv0 * a[1] + dw * a[2]
    h0 = du * h[0] + dv0 * h[1] + dw * h[2]
    b0 = du * b[0] + dv0 * b[1] + dw * b[2]
    # run-buffer addresses (lines along v, padded by n_p cells each side)
    iu = bp.iu[k]
    inb = ((iu >= 0) & (iu < bp.size[0]) & (iw >= 0) & (iw < bp.size[2]) & (iv0 >= -n_p)
           & (iv0 <= bp.size[1] + n_p - n_v))
    if ok is not None:
        inb = inb & ok
    start = bp.base + bp.stride_u * iu + bp.stride_w * iw + iv0
    _, _, dump = _run_offsets(grid, window)
    start = jnp.where(inb, start, dump).astype(jnp.int32)
    return Columns3D(along0=along0, h0=h0, b0=b0, step_a=a[1], step_h=h[1], step_b=b[1],
                     iu=iu, iw=iw, iv0=iv0, perm=bp.perm, start=start)


def columns_3d(window: ConeWindow3D, grid: Grid, x, y, z, yaw, pitch, half_h, half_v) -> Columns3D:
    """Per-column stage of :func:`rasterise_3d` over the whole window (scalars in,
    ``(n_u, n_w)`` out; ``vmap`` it)."""
    bp = prepare_3d(window, grid, x, y, z, yaw, pitch, half_h, half_v)
    k = jnp.broadcast_to(jnp.arange(window.n_u, dtype=jnp.int32)[:, None], (window.n_u, window.n_w))
    iw = bp.iw0[:, None] + jnp.arange(window.n_w, dtype=jnp.int32)[None, :]  # (n_u, n_w)
    return _columns_at(window, grid, bp, k, iw)


#: cells a run of the batched 3D update is rounded up to a multiple of (``cone_window_3d``'s
#: ``run_multiple``): whole vector loads and stores instead of masked ones
RUN_MULTIPLE = 4

#: runs of the beam's own cone a loop step of the batched 3D update evaluates per beam
#: (:func:`run_columns_3d` with ``n_runs = RUN_BLOCK``): a chunk of beams walks as many blocks
#: as its largest beam needs (a run-time trip count), so one loop body serves every reach
RUN_BLOCK = 64


def run_bound_3d(window: ConeWindow3D) -> int:
    """Most runs any beam of ``window`` needs: every column of every slice."""
    return window.n_u * window.n_w


class RunHeads3D(eqx.Module):
    """Integers that fix a block of one beam's runs (:func:`run_heads_3d`): slice ``k``, column
    ``iw``, first cell ``iv0`` along ``v`` and ``ok`` (False: the dump run), each ``(n_runs,)``."""

    k: Int[Array, "... N"]
    iw: Int[Array, "... N"]
    iv0: Int[Array, "... N"]
    ok: Array


def run_heads_3d(window: ConeWindow3D, bp: BeamSlices3D, n_runs: int, first=0) -> RunHeads3D:
    """Slice, column and first cell of runs ``first .. first + n_runs - 1`` of one beam's own
    cone (see :func:`run_columns_3d`, which takes them as ``heads``)."""
    n_u = window.n_u
    first = jnp.asarray(first, jnp.int32)
    end = bp.run_s + bp.run_n
    # slice of run s: how many slices end at or before it, i.e. those ending before ``first``
    # plus a running count of the slices ending at each of the n_runs runs
    rel = end - first
    hist = jnp.zeros(n_runs, jnp.int32).at[jnp.where(rel >= 0, rel, n_runs)].add(1, mode="drop")
    base = jnp.sum((rel < 0).astype(jnp.int32))
    k = jnp.minimum(base + _cumsum(hist), n_u - 1)
    s = first + jnp.arange(n_runs, dtype=jnp.int32)
    iw = bp.iw0[k] + (s - bp.run_s[k])
    return RunHeads3D(k=k, iw=iw, iv0=_first_cells(window, bp, k, iw), ok=s < end[-1])


def run_columns_3d(window: ConeWindow3D, grid: Grid, bp: BeamSlices3D, n_runs: int, first=0,
                   heads: RunHeads3D | None = None) -> Columns3D:
    """Runs ``first .. first + n_runs - 1`` of one beam's own cone (``first`` an int or a traced
    int32 scalar): the batched update walks a beam's runs in blocks of :data:`RUN_BLOCK`.

    A beam's runs are the columns its own cone can touch (:attr:`BeamSlices3D.run_n`), slice
    by slice: run ``s`` is column ``iw0[k] + s - run_s[k]`` of the slice ``k`` with
    ``run_s[k] <= s < run_s[k] + run_n[k]``, with the window's arithmetic for that column
    (:func:`_columns_at`), so each cell of the cone is here once with the geometry it has in
    the window; runs past the beam's last go to the dump run.  The beam's cone is covered when
    ``first + n_runs >= sum(run_n)`` (:func:`run_bound_3d` holds any beam).

    ``heads``: the block's :func:`run_heads_3d` (``first`` and ``n_runs`` are then not used),
    computed where they are materialised (the batched update carries them through its loop)
    so that the cells' geometry and the runs' addresses read one ``iv0`` (:func:`_columns_at`).

    Returns:
        :class:`Columns3D` of ``(n_runs,)`` runs (each ``n_v`` cells, :func:`cells_3d`).
    """
    hd = run_heads_3d(window, bp, n_runs, first) if heads is None else heads
    return _columns_at(window, grid, bp, hd.k, hd.iw, ok=hd.ok, iv0=hd.iv0)


def cells_3d(window: ConeWindow3D, res, col: Columns3D, half_h, half_v, R, band, kind, max_range):
    """Per-cell stage: ``(r, a2, theta, cone)`` of one beam's ``(n_u, n_w, n_v)`` cells (no
    grid indices, the cheap path an update needs)."""
    t = jnp.arange(window.n_v, dtype=jnp.float32).reshape((1,) * col.along0.ndim + (window.n_v,))
    along = col.along0[..., None] + t * col.step_a
    ph = col.h0[..., None] + t * col.step_h
    pb = col.b0[..., None] + t * col.step_b
    r_cells = jnp.sqrt(along * along + ph * ph + pb * pb)
    r = r_cells * res
    # both half angles <= pi / 8 (the 881L's 10 x 0.9 deg): the bearing without the fold equals
    # the folded one wherever both angles are within pi / 8, and past that it exceeds 0.39 rad
    # (it grows monotonically to 0.81 at 45 deg, pi / 2 behind), so the cone test below
    # classifies every cell as the folded bearing would
    narrow = window.max_half_h <= np.pi / 8 and window.max_half_v <= np.pi / 8
    bear = bearing_narrow if narrow else bearing
    th = bear(ph, along)
    tv = bear(pb, along)
    a2 = jnp.square(th * (1.0 / half_h)) + jnp.square(tv * (1.0 / half_v))
    inside = (along > 0) & (a2 <= 1.0)
    marks, clears, clear_limit = beam_limits(kind, R, max_range, band)
    is_mark = inside & marks & (jnp.abs(r - R) <= band)
    is_clear = inside & clears & (r < clear_limit) & ~is_mark
    cone = jnp.where(is_mark, MARKING, jnp.where(is_clear, CLEARING, IRRELEVANT)).astype(jnp.int8)
    theta = bear(jnp.sqrt(ph * ph + pb * pb), along)
    return r, a2, theta, cone


def rasterise_3d(window: ConeWindow3D, grid: Grid, x, y, z, yaw, pitch, half_h, half_v, R, band,
                 kind, max_range) -> Raster3D:
    """Rasterise one 3D beam into its static window (pure; ``vmap`` it over beams).

    Args:
        window: static window shape from :func:`cone_window_3d`.
        grid: a 3D grid.
        x, y, z: sensor position (m); yaw, pitch: axis heading and elevation (rad).
        half_h, half_v: half opening angles across (``fov / 2``) and vertically
            (``fov_v / 2``) (rad), at most the window's.
        R: effective range (m) from :func:`classify_readings`; band: marking half-width (m).
        kind: reading kind; max_range: the sensor's maximum range (m).
    """
    col = columns_3d(window, grid, x, y, z, yaw, pitch, half_h, half_v)
    return raster_of_columns_3d(window, grid, col, half_h, half_v, R, band, kind, max_range)


def raster_of_columns_3d(window: ConeWindow3D, grid: Grid, col: Columns3D, half_h, half_v, R, band, kind,
                         max_range) -> Raster3D:
    """The :class:`Raster3D` of one beam's columns: the whole window's (:func:`columns_3d`,
    as :func:`rasterise_3d`) or a block of its own cone's runs (:func:`run_columns_3d`; the
    arrays are then ``(n_runs, n_v)``)."""
    D, H, W = grid.shape
    r, a2, theta, cone = cells_3d(window, jnp.float32(grid.resolution), col, half_h, half_v, R, band,
                                  kind, max_range)
    u, v = col.perm[0], col.perm[1]
    t = jnp.arange(window.n_v, dtype=jnp.int32).reshape((1,) * col.iv0.ndim + (window.n_v,))
    iv = col.iv0[..., None] + t
    iu = col.iu[..., None]
    iw = col.iw[..., None]
    idx = [jnp.where(u == i, iu, jnp.where(v == i, iv, iw)) for i in range(3)]
    ix, iy, iz = idx
    inb = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H) & (iz >= 0) & (iz < D)
    cls = jnp.where(inb, cone, IRRELEVANT).astype(jnp.int8)
    flat = jnp.where(cls > 0, (iz * H + iy) * W + ix, D * H * W).astype(jnp.int32)
    return Raster3D(axis=v.astype(jnp.int32), start=col.start, flat=flat, r=r, a2=a2, theta=theta,
                    klass=cls, cone=cone)


_RUN_DN = jax.lax.ScatterDimensionNumbers(update_window_dims=(1,), inserted_window_dims=(),
                                          scatter_dims_to_operand_dims=(0,))


def add_runs_3d(buffer, window: ConeWindow3D, start, values):
    """Slice scatter-add of ``(..., n_v)`` run values into a flat run buffer at ``start`` offsets
    (:func:`jaxfusion.core.raster2d.add_runs` in 3D)."""
    idx = start.reshape(-1, 1)
    return jax.lax.scatter_add(buffer, idx, values.reshape(-1, window.n_v), _RUN_DN,
                               indices_are_sorted=False, unique_indices=False,
                               mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def crop_runs_3d(grid: Grid, window: ConeWindow3D, buffer, used=None, into=None) -> Float[Array, "D H W"]:
    """Fold a flat run buffer back onto the ``(D, H, W)`` grid (sum of its three layouts;
    :func:`jaxfusion.core.raster2d.crop_runs` in 3D).

    Args:
        used: optional ``(3,)`` bool, which layouts (run axes x, y, z) any run was added to;
            the others are neither read nor transposed (a ``lax.switch`` over the 8 cases).
            A down-looking sonar's runs lie along x or y, never z, whose layout is the most
            costly to fold back (a transpose of a third of the buffer).
        into: optional ``fn(sum) -> array`` applied to the sum inside each case, so that what
            follows (the update's add and clamp) fuses with the fold instead of reading the sum
            back from memory.
    """
    D, H, W = grid.shape
    n = window.pad
    base_y, base_z, dump = _run_offsets(grid, window)
    parts = (lambda b: b[:base_y].reshape(D, H, W + 2 * n)[:, :, n:n + W],
             lambda b: jnp.swapaxes(b[base_y:base_z].reshape(D, W, H + 2 * n)[:, :, n:n + H], 1, 2),
             lambda b: jnp.transpose(b[base_z:dump].reshape(H, W, D + 2 * n)[:, :, n:n + D], (2, 0, 1)))
    into = (lambda a: a) if into is None else into
    if used is None:
        return into(parts[0](buffer) + parts[1](buffer) + parts[2](buffer))

    def case(mask):
        def go(b):
            out = jnp.zeros((D, H, W), b.dtype)
            for i in range(3):
                if mask >> i & 1:
                    out = out + parts[i](b)
            return into(out)
        return go

    used = jnp.asarray(used)
    index = jnp.sum(used.astype(jnp.int32) * jnp.asarray([1, 2, 4], jnp.int32))
    return jax.lax.switch(index, [case(m) for m in range(8)], buffer)


def scatter_runs_3d(grid: Grid, window: ConeWindow3D, start, values) -> Float[Array, "D H W"]:
    """Sum run values into a ``(D, H, W)`` grid: one slice scatter-add of ``n_v`` cells per run.

    Args:
        start: ``(..., n_u, n_w)`` run-buffer offsets from :func:`rasterise_3d`.
        values: ``(..., n_u, n_w, n_v)`` float32 per-cell values (0 where not updated).
    """
    buf = jnp.zeros((run_buffer_size_3d(grid, window),), jnp.float32)
    return crop_runs_3d(grid, window, add_runs_3d(buf, window, start, values))


__all__ = ["ConeWindow3D", "cone_window_3d", "Raster3D", "Columns3D", "BeamSlices3D", "prepare_3d", "rasterise_3d",
           "columns_3d", "run_columns_3d", "run_heads_3d", "RunHeads3D", "run_bound_3d", "raster_of_columns_3d",
           "RUN_BLOCK", "RUN_MULTIPLE", "REACH_SLACK", "cells_3d", "beam_frame",
           "run_buffer_size_3d", "scatter_runs_3d", "add_runs_3d", "crop_runs_3d", "ALL_TILTS"]
