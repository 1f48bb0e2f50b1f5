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
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxfusion import _validate as V
from jaxfusion.codes import CLEARING, IRRELEVANT, MARKING
from jaxfusion.core.grid import Grid
from jaxfusion.core.raster2d import beam_limits, bearing, bearing_narrow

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
        u_start: the first slice (a *segment* of a window holds slices ``u_start`` to
            ``u_start + n_u - 1``, see :func:`cone_segments_3d`); 0 for a whole window.
        pad_v: run-buffer padding shared by all segments of a window (0: ``n_v``).
    """

    resolution: float = eqx.field(static=True)
    reach: float = eqx.field(static=True)
    max_half_h: float = eqx.field(static=True)
    max_half_v: float = eqx.field(static=True)
    max_tilt: float = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_w: int = eqx.field(static=True)
    n_v: int = eqx.field(static=True)
    u_start: int = eqx.field(static=True, default=0)
    pad_v: int = eqx.field(static=True, default=0)

    @property
    def pad(self) -> int:
        """Run-buffer padding (cells each side of a line): the full window's ``n_v``."""
        return self.pad_v or self.n_v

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


def _size_np(half_h: float, half_v: float, max_tilt: float):
    """Largest run span along ``v`` and column span along ``w`` (per unit distance along
    ``u``) over all beam headings and elevations within ``max_tilt`` of their dominant axis,
    sampled densely (both are Lipschitz in the angles; the caller adds margins)."""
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
                   max_band: float = 0.0, max_tilt: float | None = None) -> ConeWindow3D:
    """Size the static 3D window for beams up to ``max_range`` (m), opening angles up to
    ``max_fov`` across and ``max_fov_v`` vertically (rad), a marking band up to ``max_band``
    (m), at ``resolution`` (m).

    Args:
        max_tilt: the largest angle (rad) between a beam axis and the grid axis closest to it;
            ``None`` (default) covers every orientation (``acos(1/sqrt(3))`` = 54.7 deg).  A
            down-looking sonar scanned +-30 deg across track needs ``radians(30)``, which makes
            the window several times smaller.  Beams tilted further are refused by the
            public update functions.

    Raises:
        ValueError: for a non-positive resolution or range, a negative band, an opening angle
            outside (0, pi), a tilt outside [0, 54.7 deg], or angles so wide that the cone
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
    n_w = int(math.floor(rho * span_w * _SLACK)) + _MARGIN
    n_u = int(math.ceil(rc)) + 2
    return ConeWindow3D(resolution=res, reach=reach, max_half_h=fh / 2, max_half_v=fv / 2,
                        max_tilt=tilt, n_u=n_u, n_w=n_w, n_v=n_v)


def cone_segments_3d(window: ConeWindow3D, segments: int = 6) -> tuple[ConeWindow3D, ...]:
    """Split ``window`` along its dominant axis into ``segments`` windows whose cross-section
    grows with their distance from the sensor (the cone widens linearly).

    Segment ``s`` holds slices ``u_start`` to ``u_start + n_u - 1`` of ``window``; its
    ``n_w`` and ``n_v`` are sized as :func:`cone_window_3d` sizes the whole window but for the
    segment's farthest slice, so together they hold every cell the whole window holds that a
    beam can touch.  All share ``window``'s run-buffer padding (``pad_v``).  A beam whose cells
    all lie within ``rho`` cells of the sensor needs only the segments with
    ``u_start < rho + 1`` (:func:`segments_needed_3d`), so the same set doubles as a set of
    windows of growing reach.  Short windows get fewer segments (at least 4 slices each).
    """
    k = int(segments)
    if k < 1:
        raise ValueError(f"segments must be >= 1, got {segments!r}")
    full = window
    k = max(1, min(k, full.n_u // 4))  # at least 4 slices a segment (compile time vs gain)
    if k == 1:
        return (ConeWindow3D(resolution=full.resolution, reach=full.reach, max_half_h=full.max_half_h,
                             max_half_v=full.max_half_v, max_tilt=full.max_tilt, n_u=full.n_u, n_w=full.n_w,
                             n_v=full.n_v, u_start=0, pad_v=full.pad),)
    rc = full.reach / full.resolution
    span_v, span_w = _size_np(full.max_half_h, full.max_half_v, full.max_tilt)

    def dims(u0, u1):  # slices u0 .. u1 - 1: centres at most u1 - 0.5 cells away along u
        rho = min(u1 - 0.5, rc + 1.0)
        n_v = min(int(math.floor(rho * span_v * _SLACK)) + _MARGIN, full.n_v)
        n_w = min(int(math.floor(rho * span_w * _SLACK)) + _MARGIN, full.n_w)
        return n_w, n_v

    # boundaries at n (i / k)^(2/3): finer near the sensor than equal lengths, as beams of every
    # reach use the first segments (measured on the benchmark's ranges: fewer cells on average)
    n = full.n_u
    cuts = sorted({0, n} | {int(round(n * (i / k) ** (1.0 / 1.5))) for i in range(1, k)})
    out = []
    for u0, u1 in zip(cuts[:-1], cuts[1:]):
        n_w, n_v = dims(u0, u1)
        out.append(ConeWindow3D(resolution=full.resolution, reach=min((u1 + 0.5) * full.resolution, full.reach),
                                max_half_h=full.max_half_h, max_half_v=full.max_half_v, max_tilt=full.max_tilt,
                                n_u=u1 - u0, n_w=n_w, n_v=n_v, u_start=u0, pad_v=full.pad))
    return tuple(out)


def segments_needed_3d(segments: tuple[ConeWindow3D, ...], reach_m):
    """How many leading segments of a :func:`cone_segments_3d` set hold every cell of beams
    that touch cells up to ``reach_m`` (m) from the sensor (traced, elementwise; at least 1)."""
    res = segments[0].resolution
    starts = jnp.asarray([s.u_start for s in segments[1:]], jnp.float32)
    # a cell of slice k lies more than k - 0.5 cells from the sensor along u; 0.5 cells of slack
    rho = jnp.asarray(reach_m, jnp.float32)[..., None] / res + 1.0
    starts = starts.reshape((1,) * (rho.ndim - 1) + starts.shape)
    return 1 + jnp.sum(starts < rho, axis=-1).astype(jnp.int32)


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


def _pick(vals, i):
    """``vals[i]`` for a traced axis index ``i`` over a tuple of three arrays."""
    return jnp.where(i == 0, vals[0], jnp.where(i == 1, vals[1], vals[2]))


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


def columns_3d(window: ConeWindow3D, grid: Grid, x, y, z, yaw, pitch, half_h, half_v) -> Columns3D:
    """Per-beam stage of :func:`rasterise_3d` (scalars in, ``(n_u, n_w)`` out; ``vmap`` it)."""
    D, H, W = grid.shape
    n_u, n_w, n_v = window.n_u, window.n_w, window.n_v
    res = jnp.float32(grid.resolution)
    g = ((x - grid.origin[0]) / res, (y - grid.origin[1]) / res, (z - grid.origin[2]) / res)
    a, h, b = beam_frame(yaw, pitch)
    M = _quadric(a, h, b, jnp.tan(half_h), jnp.tan(half_v))
    absa = [jnp.abs(c) for c in a]
    u = jnp.where((absa[0] >= absa[1]) & (absa[0] >= absa[2]), 0, jnp.where(absa[1] >= absa[2], 1, 2))
    o1 = jnp.where(u == 0, 1, 0)
    o2 = jnp.where(u == 2, 1, 2)
    m11 = _pick([M[i][i] for i in range(3)], o1)
    m22 = _pick([M[i][i] for i in range(3)], o2)
    v = jnp.where(m11 >= m22, o1, o2)
    w = jnp.where(m11 >= m22, o2, o1)

    def P(vec, i):
        return _pick(vec, i)

    def PM(i, j):
        row = [P(M[r], j) for r in range(3)]
        return P(row, i)

    s = jnp.where(P(a, u) >= 0, 1.0, -1.0)
    avv, avw, aww = PM(v, v), PM(v, w), PM(w, w)
    muv, muw, muu = PM(u, v), PM(u, w), PM(u, u)
    det = jnp.maximum(avv * aww - avw * avw, 1e-30)
    qv, qw = s * muv, s * muw
    cw1 = -((-avw / det) * qv + (avv / det) * qw)
    k1 = qv * ((aww / det) * qv - (avw / det) * qw) + qw * (-(avw / det) * qv + (avv / det) * qw) - muu
    k1 = jnp.maximum(k1, 0.0)
    hw1 = jnp.sqrt(k1 * avv / det)  # half extent of the section along w at unit distance

    gu, gv, gw = P(g, u), P(g, v), P(g, w)
    kk = window.u_start + jnp.arange(n_u, dtype=jnp.int32)
    si = jnp.where(s > 0, 1, -1).astype(jnp.int32)
    iu = jnp.floor(gu).astype(jnp.int32) + si * kk  # (n_u,)
    rho = s * (iu.astype(jnp.float32) + 0.5 - gu)  # distance along the beam's u direction
    rho_pos = jnp.maximum(rho, 0.0)
    wlo = rho_pos * (cw1 - hw1)
    iw0 = jnp.ceil(gw + wlo - 0.5).astype(jnp.int32) - 1
    iw = iw0[:, None] + jnp.arange(n_w, dtype=jnp.int32)[None, :]  # (n_u, n_w)
    dw = iw.astype(jnp.float32) + 0.5 - gw
    rr = rho[:, None]
    # v interval of the column's line inside the quadric cone: avv t^2 + 2 B t + C <= 0
    B = avw * dw + rr * qv
    C = aww * dw * dw + 2.0 * rr * qw * dw + rr * rr * muu
    disc = B * B - avv * C
    vlo = (-B - jnp.sqrt(jnp.maximum(disc, 0.0))) / avv
    iv0 = jnp.ceil(gv + vlo - 0.5).astype(jnp.int32) - 1
    n_p = window.pad
    iv0 = jnp.clip(iv0, -2 * n_p - 2, 2**20)  # far-off columns: keep the arithmetic bounded
    dv0 = iv0.astype(jnp.float32) + 0.5 - gv
    du = jnp.broadcast_to(rr * s, dw.shape)
    # the offset of the first cell in (x, y, z) order
    comp = [jnp.where(u == i, du, jnp.where(v == i, dv0, dw)) for i in range(3)]
    along0 = comp[0] * a[0] + comp[1] * a[1] + comp[2] * a[2]
    h0 = comp[0] * h[0] + comp[1] * h[1]
    b0 = comp[0] * b[0] + comp[1] * b[1] + comp[2] * b[2]

    # run-buffer addresses
    base_y, base_z, dump = _run_offsets(grid, window)
    iu_b = jnp.broadcast_to(iu[:, None], iw.shape)
    idx = [jnp.where(u == i, iu_b, jnp.where(v == i, iv0, iw)) for i in range(3)]  # first cell
    ix, iy, iz = idx
    size = (W, H, D)
    line_len = jnp.where(v == 0, W, jnp.where(v == 1, H, D))
    first = _pick(idx, v)
    ok_u = (_pick(idx, u) >= 0) & (_pick(idx, u) < _pick(size, u))
    ok_w = (_pick(idx, w) >= 0) & (_pick(idx, w) < _pick(size, w))
    ok = ok_u & ok_w & (first >= -n_p) & (first <= line_len + n_p - n_v)
    off_x = (iz * H + iy) * (W + 2 * n_p) + ix + n_p
    off_y = base_y + (iz * W + ix) * (H + 2 * n_p) + iy + n_p
    off_z = base_z + (iy * W + ix) * (D + 2 * n_p) + iz + n_p
    start = jnp.where(v == 0, off_x, jnp.where(v == 1, off_y, off_z))
    start = jnp.where(ok, start, dump).astype(jnp.int32)
    step = (_pick(a, v), _pick(h, v), _pick(b, v))
    return Columns3D(along0=along0, h0=h0, b0=b0, step_a=step[0], step_h=step[1], step_b=step[2],
                     iu=iu_b, iw=iw, iv0=iv0, perm=jnp.stack([u, v, w]).astype(jnp.int32), start=start)


def cells_3d(window: ConeWindow3D, res, col: Columns3D, half_h, half_v, R, band, kind, max_range):
    """Per-cell stage: ``(r, a2, theta, cone)`` of one beam's ``(n_u, n_w, n_v)`` cells (no
    grid indices, the cheap path an update needs)."""
    t = jnp.arange(window.n_v, dtype=jnp.float32)[None, None, :]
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
    D, H, W = grid.shape
    col = columns_3d(window, grid, x, y, z, yaw, pitch, half_h, half_v)
    r, a2, theta, cone = cells_3d(window, jnp.float32(grid.resolution), col, half_h, half_v, R, band,
                                  kind, max_range)
    u, v = col.perm[0], col.perm[1]
    t = jnp.arange(window.n_v, dtype=jnp.int32)[None, None, :]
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


def crop_runs_3d(grid: Grid, window: ConeWindow3D, buffer) -> Float[Array, "D H W"]:
    """Fold a flat run buffer back onto the ``(D, H, W)`` grid (sum of its three layouts;
    :func:`jaxfusion.core.raster2d.crop_runs` in 3D)."""
    D, H, W = grid.shape
    n = window.pad
    base_y, base_z, dump = _run_offsets(grid, window)
    bx = buffer[:base_y].reshape(D, H, W + 2 * n)[:, :, n:n + W]
    by = buffer[base_y:base_z].reshape(D, W, H + 2 * n)[:, :, n:n + H]
    bz = buffer[base_z:dump].reshape(H, W, D + 2 * n)[:, :, n:n + D]
    return bx + jnp.swapaxes(by, 1, 2) + jnp.transpose(bz, (2, 0, 1))


def scatter_runs_3d(grid: Grid, window: ConeWindow3D, start, values) -> Float[Array, "D H W"]:
    """Sum run values into a ``(D, H, W)`` grid: one slice scatter-add of ``n_v`` cells per run.

    Args:
        start: ``(..., n_u, n_w)`` run-buffer offsets from :func:`rasterise_3d`.
        values: ``(..., n_u, n_w, n_v)`` float32 per-cell values (0 where not updated).
    """
    buf = jnp.zeros((run_buffer_size_3d(grid, window),), jnp.float32)
    return crop_runs_3d(grid, window, add_runs_3d(buf, window, start, values))


__all__ = ["ConeWindow3D", "cone_window_3d", "cone_segments_3d", "segments_needed_3d", "Raster3D", "Columns3D",
           "rasterise_3d", "columns_3d", "cells_3d", "beam_frame", "run_buffer_size_3d", "scatter_runs_3d",
           "add_runs_3d", "crop_runs_3d", "ALL_TILTS"]
