"""Inverse-model parameters from empirical occupancy frequencies (Forouher et al.'s Fig. 3, fitted).

:func:`occupancy_table` rasterises every echo (``HIT``) of a log with a known map, bins the
cells of each cone by ``(d = r - R, theta)`` (distance past the reading, bearing from the
axis) and counts how many of them are occupied in the ground truth: the empirical
``p(occupied | d, theta)``, the picture Forouher et al. drew by hand.  :func:`fit_inverse_model` then
fits a model's parameters to those frequencies, taken as odds against the base rate
(:func:`target`: the probability a log-odds mapper with prior 0.5 must add), by weighted least squares
(``optimistix.least_squares``, Levenberg-Marquardt), each bin weighted by the square root of
its cell count:

* :class:`jaxfusion.ForouherGaussian`: ``amp_occ``, ``amp_free`` in (0, 0.5), ``sigma_theta``
  and ``sigma_theta_free`` in (0, :data:`ANGLE_BOUND` x the table's half opening angle) and
  ``free_scale`` in (0, :data:`FREE_SCALE_BOUND`), each through a scaled logistic, and
  ``sigma_r`` through a log.  The bounds are what makes this fit well posed: a Gaussian
  much wider than the cone is flat across it, so once the data show no fall-off with bearing
  (or with range on the clearing side) any larger width fits as well, and without a bound
  the width runs off (to 7.8 rad on the simulated SRF08 run) with an undefined standard error;
* :class:`jaxfusion.LeeSonarModel`: ``eps`` and the angular width ``W`` (rad, in (0, pi/2);
  ``a2 = (theta / W)^2``, the cone ends at ``W``);
* :class:`jaxfusion.TextbookModel`: ``p_occ`` in (0.5, 1), ``p_free`` in (0, 0.5), the
  thickness ``alpha`` (m) and the width ``W`` (the opening ``beta = 2 W``).

The marking band and the cone's edge are hard steps in the models; in the fit they are
softened with logistic steps of width ``resolution / 2`` (band) and 1 deg (edge) so that
band widths and ``W`` have gradients.  Outside the cone (``theta > W``) a model predicts the
prior 0.5.  A fitted ``W`` is used for mapping as the beam's half opening angle.

Standard errors are Gauss-Newton, ``s^2 (J^T J)^-1`` in the unconstrained parameters, taken to
physical units by the delta method through each transform.  A bounded parameter that ends
within :data:`PIN_FRACTION` of its interval from a bound is reported as pinned there
(:attr:`FitResult.at_bound`, :meth:`FitResult.notes`): the data only say it is at least (at
most) that value.  It is held at the bound for the covariance of the others, and its own
standard error is NaN, since a symmetric error bar means nothing at a bound.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from jaxfusion.codes import HIT
from jaxfusion.core.beams import Beams, classify_readings
from jaxfusion.core.grid import Grid
from jaxfusion.core.models import ForouherGaussian, LeeSonarModel, SensorModel, TextbookModel
from jaxfusion.core.raster2d import cone_window, gather_runs, rasterise, run_buffer

from ._result import FitResult, StepLimitedLeastSquares, delta_stderr, result_code, safe_inverse, step_limit

_SOFT_EDGE = math.radians(1.0)


class OccupancyTable(eqx.Module):
    """Empirical occupancy frequency of cone cells by ``(d, theta)`` bin.

    Attributes:
        d: ``(D,)`` bin centres of ``r - R`` (m).
        theta: ``(T,)`` bin centres of the bearing (rad).
        freq: ``(D, T)`` fraction of the bin's cells that are occupied in the ground truth.
        count: ``(D, T)`` number of cells (cell visits) in the bin.
        R: ``(D, T)`` mean reading of the bin's cells (m).
        base_rate: fraction of occupied cells among all binned cells (the map's base rate).
        half_angle: the cone's half opening angle used for the table (rad).
        resolution: grid resolution (m).
    """

    d: Float[Array, " D"]
    theta: Float[Array, " T"]
    freq: Float[Array, "D T"]
    count: Float[Array, "D T"]
    R: Float[Array, "D T"]
    base_rate: Float[Array, ""]
    half_angle: float = eqx.field(static=True)
    resolution: float = eqx.field(static=True)


@eqx.filter_jit
def _raster_cells(window, grid, beams: Beams, band):
    kind, R = classify_readings(beams.range, beams.min_range, beams.max_range)

    def one(x, y, yaw, fov, R, kind, rmax):
        ras = rasterise(window, grid, x, y, yaw, fov / 2, R, band, kind, rmax)
        return ras.r, ras.theta, ras.flat, ras.klass

    r, th, flat, klass = jax.vmap(one)(beams.x, beams.y, beams.yaw, beams.fov, R, kind, beams.max_range)
    return r, th, flat, klass, R, kind


@eqx.filter_jit
def _bin_device(window, grid, beams: Beams, sid, halves, flat_occ, flat_use, d_max, d_min: float, n_d: int,
                n_theta: int, n_sensors: int, chunk: int):
    """Every beam's cone cells binned by ``(sensor, d, theta)`` on the device: ``lax.map`` over
    chunks of ``chunk`` beams (padded with NaN readings, which bin nothing), each chunk's bins
    added with a scatter-add; returns ``(count, occupied, sum of R)`` per bin (int32, int32,
    float32).  The same arithmetic as the host's loop (float32 throughout), the sum of ``R``
    in float32 instead of float64."""
    n = beams.range.shape[0]
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    res = grid.resolution
    size = flat_occ.shape[0] - 1

    def padded(a, fill):
        return jnp.concatenate([a, jnp.full((pad,) + a.shape[1:], fill, a.dtype)]).reshape((n_chunks, chunk) + a.shape[1:])

    bs = Beams(**{f: padded(getattr(beams, f), jnp.nan if f == "range" else getattr(beams, f)[0])
                  for f in beams.__dataclass_fields__})
    sc_all = padded(sid, 0)
    n_bins = n_sensors * n_d * n_theta

    def one_chunk(xs):
        b, sc = xs
        kind, R = classify_readings(b.range, b.min_range, b.max_range)

        def one(x, y, yaw, fov, R, kind, rmax):
            ras = rasterise(window, grid, x, y, yaw, fov / 2, R, d_max, kind, rmax)
            return ras.r, ras.theta, ras.flat, ras.klass

        r, th, flat, klass = jax.vmap(one)(b.x, b.y, b.yaw, b.fov, R, kind, b.max_range)
        use = (klass > 0) & (kind == HIT)[:, None, None]
        d = r - R[:, None, None]
        i = jnp.floor((d - d_min) / res).astype(jnp.int32)
        j = jnp.minimum(jnp.floor(th / halves[sc][:, None, None] * n_theta).astype(jnp.int32), n_theta - 1)
        fl = jnp.minimum(flat, size)
        use &= (i >= 0) & (i < n_d) & (j >= 0) & flat_use[fl]
        idx = jnp.where(use, (sc[:, None, None] * n_d + i) * n_theta + j, n_bins)  # n_bins: dropped
        o = flat_occ[fl] & use
        cnt = jnp.zeros(n_bins, jnp.int32).at[idx].add(1, mode="drop")
        hit = jnp.zeros(n_bins, jnp.int32).at[idx].add(o.astype(jnp.int32), mode="drop")
        rs = jnp.zeros(n_bins, jnp.float32).at[idx].add(jnp.broadcast_to(R[:, None, None], d.shape), mode="drop")
        return cnt, hit, rs

    cnt, hit, rs = jax.lax.map(one_chunk, (bs, sc_all))
    return cnt.sum(0), hit.sum(0), rs.sum(0)


@eqx.filter_jit
def _bin_index(window, grid, beams: Beams, band, sc, halves, code, d_min, res, n_d: int, n_theta: int):
    """Each cone cell's bin of a chunk of ``B`` beams, computed where it is rasterised:
    ``(B, n_u, n_v)`` int32 ``(beam * n_d * n_theta + i * n_theta + j) * 2 + occupied`` for a
    binned cell, ``B * n_d * n_theta * 2`` (dropped) for the others.  ``code`` is the grid's
    run buffer (:func:`jaxfusion.core.raster2d.run_buffer`) of ``occupied * 2 + use`` (int8),
    read a run at a time (one slice per column instead of a gather per cell, which on XLA's CPU
    costs three times the rasterisation).  The host's arithmetic (float32, ``d_min`` and ``res``
    passed as values so that ``(d - d_min) / res`` is a division, as NumPy computes it), in one
    fused pass instead of four arrays taken to the host."""
    kind, R = classify_readings(beams.range, beams.min_range, beams.max_range)

    def one(x, y, yaw, fov, R, kind, rmax):
        ras = rasterise(window, grid, x, y, yaw, fov / 2, R, band, kind, rmax)
        return ras.r, ras.theta, ras.klass, gather_runs(code, window, ras.row, ras.start)

    r, th, klass, cd = jax.vmap(one)(beams.x, beams.y, beams.yaw, beams.fov, R, kind, beams.max_range)
    use = (klass > 0) & (kind == HIT)[:, None, None]
    d = r - R[:, None, None]
    i = jnp.floor((d - d_min) / res).astype(jnp.int32)
    j = jnp.minimum(jnp.floor(th / halves[sc][:, None, None] * n_theta).astype(jnp.int32), n_theta - 1)
    use &= (i >= 0) & (i < n_d) & (j >= 0) & ((cd & 1) > 0)
    n_b = beams.range.shape[0]
    local = (jnp.arange(n_b, dtype=jnp.int32)[:, None, None] * n_d + i) * n_theta + j
    return jnp.where(use, local * 2 + (cd >> 1).astype(jnp.int32), n_b * n_d * n_theta * 2), R


#: :func:`occupancy_tables`'s default binning ("indexed", "numpy" or "device")
BINNING = "indexed"


def occupancy_table(grid: Grid, occupied, beams: Beams, *, d_min: float = -1.0, d_max: float = 0.2,
                    n_theta: int = 6, chunk: int = 512, mask=None) -> OccupancyTable:
    """Bin the cone cells of every echo in ``beams`` and count the occupied ones.

    Args:
        grid: the 2D grid of ``occupied``.
        occupied: ``(H, W)`` bool ground-truth occupancy (e.g.
            ``jaxfusion.eval.metrics.ground_truth(world, grid).any``).
        beams: readings with known (true) sensor poses; all must share one opening angle.
            Only echoes (``HIT``) count.
        d_min, d_max: range of ``r - R`` binned (m), in cells of the grid's resolution.
        n_theta: bearing bins over ``[0, half_angle]``.
        chunk: beams rasterised at a time (memory).
        mask: optional ``(H, W)`` bool: only cells where it is True are binned (e.g. one half of
            a map, to fit there and score on the other half).

    Raises:
        ValueError: for a mask of the wrong shape, mixed opening angles, or no echo.
    """
    fov = np.asarray(beams.fov)
    if fov.size == 0 or np.ptp(fov) > 1e-6:
        raise ValueError("beams must be non-empty and share one opening angle (fov)")
    (table,) = occupancy_tables(grid, occupied, beams, np.zeros(fov.shape, np.int32), 1, d_min=d_min, d_max=d_max,
                                n_theta=n_theta, chunk=chunk, mask=mask)
    if table is None:
        raise ValueError("beams hold no echo (HIT) whose cone meets the grid")
    return table


def occupancy_tables(grid: Grid, occupied, beams: Beams, sensor, n_sensors: int, *, d_min: float = -1.0,
                     d_max: float = 0.2, n_theta: int = 6, chunk: int = 512, mask=None,
                     pooled_half: float | None = None, device: bool = False, binning: str | None = None) -> list:
    """:func:`occupancy_table` of each of ``n_sensors`` sensors in one pass over ``beams``:
    beam ``k`` is binned into sensor ``sensor[k]``'s table, its bearing in bins of its own
    half opening angle (the beams of one sensor share one opening angle; sensors may differ).
    One window, of the widest opening angle, rasterises every beam.

    ``binning`` (default ``"indexed"``): each chunk of beams rasterised and every cell's bin
    computed in one compiled pass (:func:`_bin_index`: one int32 per cell comes back instead of
    four arrays), the bins counted on the host by one ``bincount`` per chunk over (beam, bin,
    occupied), the per-beam counts then summed per sensor (float64, the mean reading from each
    beam's ``R`` times its counts).  ``"numpy"``: the reference, the same arithmetic as NumPy
    on the host.  ``"device"`` (or ``device=True``): one compiled ``lax.map`` over chunks with
    scatter-adds (a cell on a bin's edge may land in the next bin, float rounding, and the bins'
    mean reading is summed in float32).  On 2 shared CPU cores (the 10-minute 8-sonar bench
    log) the indexed binning took about a third of the NumPy loop's CPU (see
    ``benchmarks/bench_calib.py``), and the NumPy loop had taken 1.8-2.0 s against the device
    binning's 2.2-2.5 s (300 s of that log, interleaved, load 21).

    With ``pooled_half`` (rad), one more table at the end: every sensor's bins added up (each
    beam's bearing in units of its own half-angle), with bearing-bin centres at that half-angle
    (the all-sensor table; None when no sensor has an echo).

    Returns:
        ``n_sensors`` tables (and the pooled one); None for a sensor with no echo whose cone
        meets the grid.

    Raises:
        ValueError: for a mask of the wrong shape, a sensor index outside ``[0, n_sensors)``,
            mixed opening angles within a sensor, or no beam.
    """
    occ = np.asarray(occupied, bool)
    if occ.shape != tuple(grid.shape):
        raise ValueError(f"occupied must have the grid's shape {grid.shape}, got {occ.shape}")
    fov = np.asarray(beams.fov)
    sid = np.asarray(sensor)
    S = int(n_sensors)
    if fov.size == 0:
        raise ValueError("beams must be non-empty")
    if sid.shape != fov.shape or sid.min() < 0 or sid.max() >= S:
        raise ValueError(f"sensor must be ({fov.size},) indices in [0, {S}), got shape {sid.shape}")
    halves = np.zeros(S)
    for k in range(S):
        f = fov[sid == k]
        if f.size and np.ptp(f) > 1e-6:
            raise ValueError(f"the beams of sensor {k} must share one opening angle (fov)")
        halves[k] = float(f[0]) / 2 if f.size else math.nan
    if not d_min < 0 < d_max:
        raise ValueError(f"need d_min < 0 < d_max, got {d_min!r}, {d_max!r}")
    halves32 = halves.astype(np.float32)  # float32 bearings over float32 half-angles, as one table always did
    res = float(grid.resolution)
    rmax = float(np.max(np.asarray(beams.max_range)))
    window = cone_window(res, rmax, float(np.max(fov)), d_max)
    n_d = int(round((d_max - d_min) / res))
    flat_occ = np.concatenate([occ.reshape(-1), [False]])
    if mask is None:
        flat_use = np.ones(occ.size + 1, bool)
    else:
        m = np.asarray(mask, bool)
        if m.shape != occ.shape:
            raise ValueError(f"mask must have the grid's shape {grid.shape}, got {m.shape}")
        flat_use = np.concatenate([m.reshape(-1), [False]])
    n_bins = S * n_d * n_theta
    cnt = np.zeros(n_bins)
    hit = np.zeros(n_bins)
    rsum = np.zeros(n_bins)
    # only echoes are binned: the other readings (no echo, too close) are not rasterised at all
    kind, _ = classify_readings(beams.range, beams.min_range, beams.max_range)
    echo = np.nonzero(np.asarray(kind) == HIT)[0]
    if echo.size < beams.range.shape[0]:
        beams = jax.tree_util.tree_map(lambda a: a[echo], beams)
        sid = sid[echo]
    n = beams.range.shape[0]
    binning = ("device" if device else BINNING) if binning is None else binning
    if binning not in ("indexed", "numpy", "device"):
        raise ValueError(f"binning must be 'indexed', 'numpy' or 'device', got {binning!r}")
    device = binning == "device"
    if binning == "indexed" and n:
        nb = n_d * int(n_theta)
        per = np.zeros((S, nb, 2))
        rs_ = np.zeros((S, nb))
        halves_j, dmin_j, res_j = jnp.asarray(halves32), jnp.float32(d_min), jnp.float32(res)
        code = (flat_occ[:-1].astype(np.int8) * 2 + flat_use[:-1].astype(np.int8)).reshape(occ.shape)
        code_j = run_buffer(grid, window, jnp.asarray(code), jnp.int8(0))
        # every chunk ``chunk`` beams (the last padded with NaN readings, which bin nothing):
        # one compiled shape
        pad = (-n) % chunk
        padded = Beams(**{f: jnp.concatenate([getattr(beams, f), jnp.full((pad,), jnp.nan if f == "range" else
                                                                          getattr(beams, f)[0])])
                          for f in beams.__dataclass_fields__})
        sid_p = np.concatenate([sid, np.zeros(pad, sid.dtype)])
        for s in range(0, n, chunk):  # the host's loop over chunks of beams (memory)
            b = jax.tree_util.tree_map(lambda a: a[s:s + chunk], padded)
            sc = sid_p[s:s + chunk]
            idx, R = _bin_index(window, grid, b, jnp.float32(d_max), jnp.asarray(sc, jnp.int32), halves_j, code_j,
                                dmin_j, res_j, n_d, int(n_theta))
            B = sc.shape[0]
            c = np.bincount(np.asarray(idx).reshape(-1), minlength=B * nb * 2 + 1)[:B * nb * 2].reshape(B, nb, 2)
            onehot = (sc[None, :] == np.arange(S)[:, None]).astype(np.float64)  # (S, B)
            per += np.einsum("sb,bkc->skc", onehot, c)
            rs_ += np.einsum("sb,bk->sk", onehot * np.asarray(R, np.float64)[None, :], c.sum(-1))
        cnt, hit, rsum = per.sum(-1).reshape(-1), per[..., 1].reshape(-1), rs_.reshape(-1)
        n = 0  # nothing left for the NumPy loop
    if device and n:
        c, h, rs = _bin_device(window, grid, beams, jnp.asarray(sid, jnp.int32), jnp.asarray(halves32),
                               jnp.asarray(flat_occ), jnp.asarray(flat_use), jnp.float32(d_max), float(d_min),
                               n_d, int(n_theta), S, int(chunk))
        cnt, hit, rsum = (np.asarray(a, np.float64) for a in (c, h, rs))
        n = 0  # nothing left for the NumPy loop
    for s in range(0, n, chunk):  # the NumPy reference: the host's loop over chunks of beams
        b = jax.tree_util.tree_map(lambda a: a[s:s + chunk], beams)
        r, th, flat, klass, R, kind = (np.asarray(v) for v in _raster_cells(window, grid, b, jnp.float32(d_max)))
        sc = sid[s:s + chunk]
        use = (klass > 0) & (kind == HIT)[:, None, None]
        d = r - R[:, None, None]
        i = np.floor((d - d_min) / res).astype(np.int64)
        j = np.minimum(np.floor(th / halves32[sc][:, None, None] * n_theta).astype(np.int64), n_theta - 1)
        use &= (i >= 0) & (i < n_d) & (j >= 0) & flat_use[np.minimum(flat, occ.size)]
        idx = ((sc[:, None, None] * n_d + i) * n_theta + j)[use]
        o = flat_occ[np.minimum(flat[use], occ.size)]
        cnt += np.bincount(idx, minlength=n_bins)
        hit += np.bincount(idx, weights=o.astype(np.float64), minlength=n_bins)
        rsum += np.bincount(idx, weights=np.broadcast_to(R[:, None, None], d.shape)[use], minlength=n_bins)
    cnt, hit, rsum = (a.reshape(S, n_d, n_theta) for a in (cnt, hit, rsum))
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
    out = []
    rows = [(cnt[k], hit[k], rsum[k], float(halves[k])) for k in range(S)]
    if pooled_half is not None:
        rows.append((cnt.sum(0), hit.sum(0), rsum.sum(0), float(pooled_half)))
    for c, h, rs, half in rows:
        if c.sum() == 0:
            out.append(None)
            continue
        safe = np.maximum(c, 1.0)
        out.append(OccupancyTable(d=f32(d_min + (np.arange(n_d) + 0.5) * res),
                                  theta=f32((np.arange(n_theta) + 0.5) * half / n_theta), freq=f32(h / safe),
                                  count=f32(c), R=f32(np.where(c > 0, rs / safe, 1.0)),
                                  base_rate=f32(h.sum() / c.sum()), half_angle=half, resolution=res))
    return out


# ------------------------------------------------------------------------------------------
# parameterisations: unconstrained vector <-> (model, W)

_SIG = jax.nn.sigmoid
_W_MAX = math.pi / 2
#: upper bound of a Forouher angular width, in units of the table's half opening angle
ANGLE_BOUND = 2.0
#: upper bound of Forouher's ``free_scale`` (clearing width as a multiple of the reading)
FREE_SCALE_BOUND = 4.0
#: a fitted value within this fraction of its bounded interval from a bound is "at the bound": out there
#: the logistic's slope is under a fifth of its peak, and on the simulated SRF08 run widths stalled at 97-99 %
PIN_FRACTION = 0.05
_START_FRACTION = 0.02


class _Spec(NamedTuple):
    """How one model type is fitted: parameter names, units, ``(lower, upper)`` bounds (an
    infinite upper bound means a log transform on ``(0, inf)``, a finite one
    ``lower + (upper - lower) * sigmoid(u)``), a setter ``build(model, values, half) -> (model, W)``,
    and whether the fit moves the cone's half-angle ``W``."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    bounds: tuple[tuple[float, float], ...]
    build: Callable
    uses_width: bool


def _to_u(spec: _Spec, values) -> Float[Array, " P"]:
    """Unconstrained start from physical ``values`` (host floats).  Bounded values are moved
    inside ``[lower + f (upper - lower), upper - f (upper - lower)]`` with ``f`` = 2 %: a start
    at or beyond a bound has no gradient through the logistic, and a start is only a start.

    Raises:
        ValueError: naming the parameter when a log-transformed value is not positive.
    """
    u = []
    for n, v, (lo, hi) in zip(spec.names, values, spec.bounds):
        v = float(v)
        if math.isinf(hi):
            if not v > 0:
                raise ValueError(f"model.{n} must be > 0 to start a fit, got {v!r}")
            u.append(math.log(v))
        else:
            f = min(max((v - lo) / (hi - lo), _START_FRACTION), 1 - _START_FRACTION)
            u.append(math.log(f) - math.log1p(-f))
    return jnp.asarray(u, jnp.float32)


def _values(spec: _Spec, u) -> Float[Array, " P"]:
    """Physical values of the unconstrained ``u`` ``(P,)`` (differentiable, elementwise)."""
    out = []
    for i, (lo, hi) in enumerate(spec.bounds):
        out.append(jnp.exp(u[i]) if math.isinf(hi) else lo + (hi - lo) * _SIG(u[i]))
    return jnp.stack(out)


def _at_bound(spec: _Spec, values) -> Int[Array, " P"]:
    """``-1`` / ``+1`` where a bounded value lies within :data:`PIN_FRACTION` of its lower /
    upper bound, else 0 (log-transformed values are never flagged)."""
    flags = []
    for i, (lo, hi) in enumerate(spec.bounds):
        if math.isinf(hi):
            flags.append(jnp.int8(0))
            continue
        f = (values[i] - lo) / (hi - lo)
        flags.append(jnp.where(f > 1 - PIN_FRACTION, 1, jnp.where(f < PIN_FRACTION, -1, 0)).astype(jnp.int8))
    return jnp.stack(flags)


_FOROUHER = ("amp_occ", "amp_free", "sigma_r", "sigma_theta", "sigma_theta_free", "free_scale")


def _forouher_build(m, v, half):
    return eqx.tree_at(lambda q: tuple(getattr(q, n) for n in _FOROUHER), m, tuple(v[i] for i in range(6))), \
        jnp.float32(half)


def _lee_build(m, v, half):
    return eqx.tree_at(lambda q: q.eps, m, v[0]), v[1]


def _textbook_build(m, v, half):
    return eqx.tree_at(lambda q: (q.p_occ, q.p_free, q.alpha), m, (v[0], v[1], v[2])), v[3]


def _forouher_spec(half: float) -> _Spec:
    wmax = ANGLE_BOUND * half
    return _Spec(_FOROUHER, ("", "", "m", "rad", "rad", ""),
                 ((0.0, 0.5), (0.0, 0.5), (0.0, math.inf), (0.0, wmax), (0.0, wmax), (0.0, FREE_SCALE_BOUND)),
                 _forouher_build, False)


def _lee_spec(half: float) -> _Spec:
    return _Spec(("eps", "W"), ("m", "rad"), ((0.0, math.inf), (0.0, _W_MAX)), _lee_build, True)


def _textbook_spec(half: float) -> _Spec:
    return _Spec(("p_occ", "p_free", "alpha", "W"), ("", "", "m", "rad"),
                 ((0.5, 1.0), (0.0, 0.5), (0.0, math.inf), (0.0, _W_MAX)), _textbook_build, True)


def _spec(model: SensorModel, half: float) -> tuple[_Spec, Float[Array, " P"]]:
    """The model's :class:`_Spec` and the unconstrained start from ``model`` (and ``half``)."""
    if isinstance(model, ForouherGaussian):
        spec = _forouher_spec(half)
        return spec, _to_u(spec, [float(getattr(model, n)) for n in _FOROUHER])
    if isinstance(model, LeeSonarModel):
        spec = _lee_spec(half)
        return spec, _to_u(spec, [float(model.eps), half])
    if isinstance(model, TextbookModel):
        spec = _textbook_spec(half)
        return spec, _to_u(spec, [float(model.p_occ), float(model.p_free), float(model.alpha), half])
    raise ValueError(f"model must be a ForouherGaussian, LeeSonarModel or TextbookModel, got {type(model).__name__}")


def target(table: OccupancyTable, prior: float = 0.5) -> Float[Array, "D T"]:
    """The frequencies as the probability a mapper with ``prior`` should add: the odds of
    ``freq`` against the table's base rate, ``sigmoid(logit(freq) - logit(base) + logit(prior))``
    (frequencies clipped to [1e-3, 1 - 1e-3]).

    A thin wall fills one cell of each radial column, so even at the echo most cells are
    free: the raw frequency stays far below 0.5 while being several times the base rate.
    A log-odds mapper starting from ``prior`` reaches the right posterior only if each
    reading adds ``logit(p(m | z)) - logit(p(m))``; this is that ``p``."""
    lg = lambda p: jnp.log(p) - jnp.log1p(-p)  # noqa: E731
    f = jnp.clip(table.freq, 1e-3, 1 - 1e-3)
    b = jnp.clip(table.base_rate, 1e-3, 1 - 1e-3)
    return jax.nn.sigmoid(lg(f) - lg(b) + lg(jnp.float32(prior)))


def predicted(model: SensorModel, width, table: OccupancyTable, uses_width: bool):
    """The model's occupancy probability at each bin of ``table`` (soft band and edge)."""
    d = table.d[:, None]
    th = table.theta[None, :]
    R = table.R
    r = jnp.maximum(R + d, 0.0)
    res = table.resolution
    a2 = jnp.square(th / width) * jnp.ones_like(R)
    th_b = th * jnp.ones_like(R)
    band = model.band(R, res)
    m_soft = _SIG((d + band) / (0.5 * res))
    one = jnp.ones_like(R)
    p_mark = model.prob(r, a2, th_b, R, one, jnp.ones_like(R, bool), res)
    p_clear = model.prob(r, a2, th_b, R, one, jnp.zeros_like(R, bool), res)
    p = m_soft * p_mark + (1 - m_soft) * p_clear
    if uses_width:
        p = 0.5 + (p - 0.5) * _SIG((width - th_b) / _SOFT_EDGE)
    return p


def _fit_core(u0, frozen, start: SensorModel, table: OccupancyTable, spec: _Spec, rtol, atol, max_steps):
    w = jnp.sqrt(table.count / jnp.maximum(jnp.mean(table.count), 1.0))
    goal = target(table)

    def model_of(u):
        u = jnp.where(frozen, u0, u)  # parameters pinned in an earlier round stay at their bound
        return spec.build(start, _values(spec, u), table.half_angle)

    def resid(u, _):
        model, width = model_of(u)
        return (w * (predicted(model, width, table, spec.uses_width) - goal)).reshape(-1)

    # the step limit an array (one compiled fit for every --max-steps)
    sol = optx.least_squares(resid, StepLimitedLeastSquares(optx.LevenbergMarquardt(rtol=rtol, atol=atol), max_steps),
                             u0, max_steps=None, throw=False)
    u = jnp.where(frozen, u0, sol.value)
    vals = _values(spec, u)
    pinned = _at_bound(spec, vals)
    free = pinned == 0
    r = resid(u, None)
    # Gauss-Newton covariance of the parameters inside their bounds, with those at a bound held
    # there (their columns are ~0 through the flat logistic and would make J^T J singular).
    jac = jax.jacfwd(resid)(u, None) * free[None, :].astype(jnp.float32)
    n_eff = jnp.sum(table.count > 0)
    dof = jnp.maximum(n_eff - jnp.sum(free), 1).astype(jnp.float32)
    s2 = jnp.sum(jnp.square(r)) / dof
    jtj = jac.T @ jac
    scale = jnp.maximum(jnp.max(jnp.diagonal(jtj)), 1e-12)
    cov_u = safe_inverse(jtj + jnp.diag((~free).astype(jnp.float32) * scale)) * s2
    # delta method through the transform (elementwise: dp/du is diagonal)
    dp = jnp.diagonal(jax.jacfwd(lambda v: _values(spec, v))(u))
    se = delta_stderr(cov_u, dp)
    se = jnp.where(free, se, jnp.nan)
    return (u, vals, se, pinned, result_code(sol), jnp.asarray(sol.stats["num_steps"], jnp.int32),
            0.5 * jnp.sum(jnp.square(r)), n_eff.astype(jnp.int32))


_fit = eqx.filter_jit(_fit_core)


@eqx.filter_jit
def _fit_many(u0, frozen, start: SensorModel, tables: OccupancyTable, spec: _Spec, rtol, atol, max_steps):
    """:func:`_fit_core` of ``S`` tables stacked along a leading axis, under ``vmap``."""
    return jax.vmap(lambda u, f, t: _fit_core(u, f, start, t, spec, rtol, atol, max_steps))(u0, frozen, tables)


class InverseFit(eqx.Module):
    """A fitted inverse model.

    Attributes:
        model: the model with the fitted parameters.
        width: the fitted half opening angle ``W`` (rad) for Lee and textbook models, the
            table's half-angle for Forouher's (not fitted).
        fit: the :class:`FitResult`, with the parameters' ``bounds`` and ``at_bound`` flags.
    """

    model: SensorModel
    width: Float[Array, ""]
    fit: FitResult


def fit_inverse_model(table: OccupancyTable, model: SensorModel, *, rounds: int = 2, rtol: float = 1e-5,
                      atol: float = 1e-6, max_steps: int = 100) -> InverseFit:
    """Fit ``model``'s parameters to ``table`` by Levenberg-Marquardt (see the module docs).

    ``model`` is the starting point; its output limits (``p_min``, ``p_max``) and
    ``band_sigmas`` stay fixed.  A bounded starting value within 2 % of its interval from a
    bound (or beyond it) is moved to 2 % inside, where the logistic still has a gradient.
    ``rounds`` restarts from the previous optimum (the band moves with the parameters);
    each restart holds the parameters that the previous round left at a bound there (a value
    creeping towards a bound through a flattening logistic would otherwise use up the step
    limit), and while the last round ran out of steps and pinned a further parameter, one
    more round is run (at most one per parameter).
    Never raises for a failed fit: see ``fit.result``; parameters that end at a bound are
    listed by ``fit.notes()``.

    Raises:
        ValueError: for an unsupported model type, ``rounds < 1``, or a non-positive start
            for a log-transformed parameter (``sigma_r``, ``eps``, ``alpha``).
    """
    if not isinstance(table, OccupancyTable):
        raise ValueError(f"table must be an OccupancyTable, got {type(table).__name__}")
    if int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds!r}")
    spec, u = _spec(model, table.half_angle)
    steps_total = 0
    frozen = np.zeros(len(spec.names), bool)
    for k in range(int(rounds) + len(spec.names)):  # restarts, then one per newly pinned parameter
        u, p, se, pinned, code, steps, loss, n = _fit(u, jnp.asarray(frozen), model, table, spec, float(rtol),
                                                      float(atol), step_limit(max_steps))
        steps_total = steps_total + steps
        now = np.asarray(pinned) != 0
        if k + 1 >= int(rounds) and (int(code) == 0 or np.array_equal(now, frozen)):
            break
        frozen = now
    fitted, width = spec.build(model, p, table.half_angle)
    fr = FitResult(names=spec.names, units=spec.units, params=p, stderr=se, result=code, steps=steps_total,
                   loss=loss, n=n, bounds=spec.bounds, at_bound=pinned)
    return InverseFit(model=fitted, width=jnp.asarray(width, jnp.float32), fit=fr)


def fit_inverse_models(tables, model: SensorModel, *, rounds: int = 2, rtol: float = 1e-5, atol: float = 1e-6,
                       max_steps: int = 100) -> list:
    """:func:`fit_inverse_model` of several tables at once (one per sensor, say), all under one
    ``vmap``: one compilation and one solver loop for every table, however their opening angles
    differ.  The tables must share their ``d`` bins, bearing-bin count and resolution.

    A Forouher model is fitted with each table's bearings in units of its own half opening
    angle (its widths' bounds are multiples of it), and the widths and their standard errors
    scaled back to rad: the same least-squares problem as :func:`fit_inverse_model` solves, to
    float rounding.  The rounds are :func:`fit_inverse_model`'s, per table: a table that has
    finished keeps its result while the others run on.

    Returns:
        one :class:`InverseFit` per table, in order.

    Raises:
        ValueError: as :func:`fit_inverse_model`, and for no table or tables with other bins.
    """
    tables = list(tables)
    if not tables or not all(isinstance(t, OccupancyTable) for t in tables):
        raise ValueError("tables must be a non-empty list of OccupancyTable")
    if int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds!r}")
    t0 = tables[0]
    for t in tables[1:]:
        if t.freq.shape != t0.freq.shape or t.resolution != t0.resolution or not np.allclose(t.d, t0.d):
            raise ValueError("tables must share their d bins, bearing-bin count and resolution")
    forouher = isinstance(model, ForouherGaussian)
    halves = [float(t.half_angle) for t in tables]
    u0s, norm = [], []
    for t, h in zip(tables, halves):
        spec_t, u = _spec(model, h)
        if forouher:  # widths in units of the half-angle: the spec at half 1, the start scaled
            vals = [float(getattr(model, n)) / (h if n in _ANGLES else 1.0) for n in _FOROUHER]
            spec_t = _forouher_spec(1.0)
            u = _to_u(spec_t, vals)
        u0s.append(u)
        theta = t.theta / h if forouher else t.theta
        norm.append(OccupancyTable(d=t.d, theta=theta, freq=t.freq, count=t.count, R=t.R, base_rate=t.base_rate,
                                   half_angle=1.0, resolution=t.resolution))
    spec = _forouher_spec(1.0) if forouher else _spec(model, 1.0)[0]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *norm)
    S, P = len(tables), len(spec.names)
    u = jnp.stack(u0s)
    frozen = np.zeros((S, P), bool)
    done = np.zeros(S, bool)
    steps_total = np.zeros(S, np.int64)
    kept = [None] * S
    for k in range(int(rounds) + P):
        out = _fit_many(u, jnp.asarray(frozen), model, stacked, spec, float(rtol), float(atol), step_limit(max_steps))
        out = [np.asarray(a) for a in out]
        steps_total += np.where(done, 0, out[5])
        now = out[3] != 0
        for i in range(S):
            if done[i]:
                continue
            kept[i] = tuple(a[i] for a in out)
            if k + 1 >= int(rounds) and (int(out[4][i]) == 0 or np.array_equal(now[i], frozen[i])):
                done[i] = True
        if done.all():
            break
        frozen = np.where(done[:, None], frozen, now)
        u = jnp.where(jnp.asarray(done)[:, None], u, jnp.asarray(out[0]))
    fits = []
    for i, h in enumerate(halves):
        _, p, se, pinned, code, _, loss, n = kept[i]
        spec_i = _spec(model, h)[0]
        if forouher:
            scale = np.array([h if nm in _ANGLES else 1.0 for nm in _FOROUHER], np.float32)
            p, se = p * scale, se * scale
        fitted, width = spec_i.build(model, jnp.asarray(p), h)
        fr = FitResult(names=spec_i.names, units=spec_i.units, params=jnp.asarray(p), stderr=jnp.asarray(se),
                       result=jnp.asarray(code), steps=jnp.asarray(steps_total[i], jnp.int32), loss=jnp.asarray(loss),
                       n=jnp.asarray(n), bounds=spec_i.bounds, at_bound=jnp.asarray(pinned))
        fits.append(InverseFit(model=fitted, width=jnp.asarray(width, jnp.float32), fit=fr))
    return fits


_ANGLES = ("sigma_theta", "sigma_theta_free")


__all__ = ["occupancy_tables", "fit_inverse_models",
           "OccupancyTable", "occupancy_table", "target", "predicted", "InverseFit", "fit_inverse_model", "ANGLE_BOUND",
           "FREE_SCALE_BOUND", "PIN_FRACTION"]
