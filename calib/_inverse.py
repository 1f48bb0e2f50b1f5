"""Inverse-model parameters from empirical occupancy frequencies (seed 000's Fig. 3, fitted).

:func:`occupancy_table` rasterises every echo (``HIT``) of a log with a known map, bins the
cells of each cone by ``(d = r - R, theta)`` (distance past the reading, bearing from the
axis) and counts how many of them are occupied in the ground truth: the empirical
``p(occupied | d, theta)``, the picture seed 000 drew by hand.  :func:`fit_inverse_model` then
fits a model's parameters to those frequencies, taken as odds against the base rate
(:func:`target`: the probability a log-odds mapper with prior 0.5 must add), by weighted least squares
(``optimistix.least_squares``, Levenberg-Marquardt), each bin weighted by the square root of
its cell count:

* :class:`jaxfusion.ForouherGaussian`: ``amp_occ``, ``amp_free`` (in (0, 0.5) through a
  logistic), ``sigma_r``, ``sigma_theta``, ``sigma_theta_free``, ``free_scale`` (logs);
* :class:`jaxfusion.LeeSonarModel`: ``eps`` and the angular width ``W`` (rad, in (0, pi/2);
  ``a2 = (theta / W)^2``, the cone ends at ``W``);
* :class:`jaxfusion.TextbookModel`: ``p_occ`` in (0.5, 1), ``p_free`` in (0, 0.5), the
  thickness ``alpha`` (m) and the width ``W`` (the opening ``beta = 2 W``).

The marking band and the cone's edge are hard steps in the models; in the fit they are
softened with logistic steps of width ``resolution / 2`` (band) and 1 deg (edge) so that
band widths and ``W`` have gradients.  Outside the cone (``theta > W``) a model predicts the
prior 0.5.  A fitted ``W`` is used for mapping as the beam's half opening angle.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from jaxfusion._beams import HIT, Beams, classify_readings
from jaxfusion._grid import Grid
from jaxfusion._models import ForouherGaussian, LeeSonarModel, SensorModel, TextbookModel
from jaxfusion._raster import cone_window, rasterise

from ._result import FitResult, result_code, safe_inverse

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


def occupancy_table(grid: Grid, occupied, beams: Beams, *, d_min: float = -1.0, d_max: float = 0.2,
                    n_theta: int = 6, chunk: int = 512) -> OccupancyTable:
    """Bin the cone cells of every echo in ``beams`` and count the occupied ones.

    Args:
        grid: the 2D grid of ``occupied``.
        occupied: ``(H, W)`` bool ground-truth occupancy (e.g.
            ``jaxfusion._metrics.ground_truth(world, grid).any``).
        beams: readings with known (true) sensor poses; all must share one opening angle.
            Only echoes (``HIT``) count.
        d_min, d_max: range of ``r - R`` binned (m), in cells of the grid's resolution.
        n_theta: bearing bins over ``[0, half_angle]``.
        chunk: beams rasterised at a time (memory).

    Raises:
        ValueError: for a mask of the wrong shape, mixed opening angles, or no echo.
    """
    occ = np.asarray(occupied, bool)
    if occ.shape != tuple(grid.shape):
        raise ValueError(f"occupied must have the grid's shape {grid.shape}, got {occ.shape}")
    fov = np.asarray(beams.fov)
    if fov.size == 0 or np.ptp(fov) > 1e-6:
        raise ValueError("beams must be non-empty and share one opening angle (fov)")
    if not d_min < 0 < d_max:
        raise ValueError(f"need d_min < 0 < d_max, got {d_min!r}, {d_max!r}")
    half = float(fov[0]) / 2
    res = float(grid.resolution)
    rmax = float(np.max(np.asarray(beams.max_range)))
    window = cone_window(res, rmax, float(fov[0]), d_max)
    n_d = int(round((d_max - d_min) / res))
    flat_occ = np.concatenate([occ.reshape(-1), [False]])
    cnt = np.zeros((n_d, n_theta))
    hit = np.zeros((n_d, n_theta))
    rsum = np.zeros((n_d, n_theta))
    n = beams.range.shape[0]
    for s in range(0, n, chunk):  # a loop over chunks of beams (memory)
        b = jax.tree_util.tree_map(lambda a: a[s:s + chunk], beams)
        r, th, flat, klass, R, kind = (np.asarray(v) for v in _raster_cells(window, grid, b, jnp.float32(d_max)))
        use = (klass > 0) & (kind == HIT)[:, None, None]
        d = r - R[:, None, None]
        i = np.floor((d - d_min) / res).astype(np.int64)
        j = np.minimum(np.floor(th / half * n_theta).astype(np.int64), n_theta - 1)
        use &= (i >= 0) & (i < n_d) & (j >= 0)
        idx = (i * n_theta + j)[use]
        o = flat_occ[np.minimum(flat[use], occ.size)]
        cnt += np.bincount(idx, minlength=n_d * n_theta).reshape(n_d, n_theta)
        hit += np.bincount(idx, weights=o.astype(np.float64), minlength=n_d * n_theta).reshape(n_d, n_theta)
        rsum += np.bincount(idx, weights=np.broadcast_to(R[:, None, None], d.shape)[use],
                            minlength=n_d * n_theta).reshape(n_d, n_theta)
    if cnt.sum() == 0:
        raise ValueError("beams hold no echo (HIT) whose cone meets the grid")
    safe = np.maximum(cnt, 1.0)
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
    return OccupancyTable(d=f32(d_min + (np.arange(n_d) + 0.5) * res),
                          theta=f32((np.arange(n_theta) + 0.5) * half / n_theta), freq=f32(hit / safe),
                          count=f32(cnt), R=f32(np.where(cnt > 0, rsum / safe, 1.0)),
                          base_rate=f32(hit.sum() / cnt.sum()), half_angle=half,
                          resolution=res)


# ------------------------------------------------------------------------------------------
# parameterisations: unconstrained vector <-> (model, W)

_SIG = jax.nn.sigmoid
_W_MAX = math.pi / 2


def _w_to_u(half):
    h = jnp.float32(half / _W_MAX)
    return jnp.log(h) - jnp.log1p(-h)


def _forouher_spec(m: ForouherGaussian, half):
    names = ("amp_occ", "amp_free", "sigma_r", "sigma_theta", "sigma_theta_free", "free_scale")
    units = ("", "", "m", "rad", "rad", "")

    def to_u(mm):
        lg = lambda p: jnp.log(2 * p) - jnp.log1p(-2 * p)  # noqa: E731  (0, 0.5) -> R
        return jnp.stack([lg(mm.amp_occ), lg(mm.amp_free), jnp.log(mm.sigma_r), jnp.log(mm.sigma_theta),
                          jnp.log(mm.sigma_theta_free), jnp.log(mm.free_scale)])

    def from_u(u):
        model = eqx.tree_at(lambda q: (q.amp_occ, q.amp_free, q.sigma_r, q.sigma_theta, q.sigma_theta_free,
                                       q.free_scale), m,
                            (0.5 * _SIG(u[0]), 0.5 * _SIG(u[1]), jnp.exp(u[2]), jnp.exp(u[3]), jnp.exp(u[4]),
                             jnp.exp(u[5])))
        return model, jnp.float32(half), jnp.stack([model.amp_occ, model.amp_free, model.sigma_r,
                                                    model.sigma_theta, model.sigma_theta_free, model.free_scale])
    return names, units, to_u(m), from_u, False


def _lee_spec(m: LeeSonarModel, half):
    def from_u(u):
        model = eqx.tree_at(lambda q: q.eps, m, jnp.exp(u[0]))
        w = _W_MAX * _SIG(u[1])
        return model, w, jnp.stack([model.eps, w])
    return ("eps", "W"), ("m", "rad"), jnp.stack([jnp.log(m.eps), _w_to_u(half)]), from_u, True


def _textbook_spec(m: TextbookModel, half):
    def from_u(u):
        model = eqx.tree_at(lambda q: (q.p_occ, q.p_free, q.alpha), m,
                            (0.5 + 0.5 * _SIG(u[0]), 0.5 * _SIG(u[1]), jnp.exp(u[2])))
        w = _W_MAX * _SIG(u[3])
        return model, w, jnp.stack([model.p_occ, model.p_free, model.alpha, w])
    lg = lambda p: jnp.log(p) - jnp.log1p(-p)  # noqa: E731
    u0 = jnp.stack([lg(2 * m.p_occ - 1), lg(2 * m.p_free), jnp.log(m.alpha), _w_to_u(half)])
    return ("p_occ", "p_free", "alpha", "W"), ("", "", "m", "rad"), u0, from_u, True


def _spec(model: SensorModel, half):
    if isinstance(model, ForouherGaussian):
        return _forouher_spec(model, half)
    if isinstance(model, LeeSonarModel):
        return _lee_spec(model, half)
    if isinstance(model, TextbookModel):
        return _textbook_spec(model, half)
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


@eqx.filter_jit
def _fit(u0, table: OccupancyTable, from_u, uses_width, rtol, atol, max_steps):
    w = jnp.sqrt(table.count / jnp.maximum(jnp.mean(table.count), 1.0))
    goal = target(table)

    def resid(u, _):
        model, width, _ = from_u(u)
        return (w * (predicted(model, width, table, uses_width) - goal)).reshape(-1)

    sol = optx.least_squares(resid, optx.LevenbergMarquardt(rtol=rtol, atol=atol), u0, max_steps=max_steps,
                             throw=False)
    u = sol.value
    r = resid(u, None)
    jac = jax.jacfwd(resid)(u, None)
    n_eff = jnp.sum(table.count > 0)
    dof = jnp.maximum(n_eff - u.shape[0], 1).astype(jnp.float32)
    s2 = jnp.sum(jnp.square(r)) / dof
    cov_u = safe_inverse(jac.T @ jac) * s2
    phys = lambda v: from_u(v)[2]  # noqa: E731
    jp = jax.jacfwd(phys)(u)
    var = jnp.einsum("ij,jk,ik->i", jp, jnp.where(jnp.isfinite(cov_u), cov_u, 0.0), jp)
    bad = jnp.einsum("ij,j->i", jnp.abs(jp), (~jnp.isfinite(jnp.diagonal(cov_u))).astype(jnp.float32)) > 0
    se = jnp.where(bad, jnp.nan, jnp.sqrt(jnp.maximum(var, 0.0)))
    return (u, phys(u), se, result_code(sol), jnp.asarray(sol.stats["num_steps"], jnp.int32),
            0.5 * jnp.sum(jnp.square(r)), n_eff.astype(jnp.int32))


class InverseFit(eqx.Module):
    """A fitted inverse model.

    Attributes:
        model: the model with the fitted parameters.
        width: the fitted half opening angle ``W`` (rad) for Lee and textbook models, the
            table's half-angle for Forouher's (not fitted).
        fit: the :class:`FitResult`.
    """

    model: SensorModel
    width: Float[Array, ""]
    fit: FitResult


def fit_inverse_model(table: OccupancyTable, model: SensorModel, *, rounds: int = 2, rtol: float = 1e-5,
                      atol: float = 1e-6, max_steps: int = 100) -> InverseFit:
    """Fit ``model``'s parameters to ``table`` by Levenberg-Marquardt (see the module docs).

    ``model`` is the starting point; its output limits (``p_min``, ``p_max``) and
    ``band_sigmas`` stay fixed.  ``rounds`` restarts from the previous optimum (the band moves
    with the parameters).  Never raises for a failed fit: see ``fit.result``.

    Raises:
        ValueError: for an unsupported model type or ``rounds < 1``.
    """
    if not isinstance(table, OccupancyTable):
        raise ValueError(f"table must be an OccupancyTable, got {type(table).__name__}")
    if int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds!r}")
    names, units, u, from_u, uses_width = _spec(model, table.half_angle)
    steps_total = 0
    for _ in range(int(rounds)):  # a few restarts
        u, p, se, code, steps, loss, n = _fit(u, table, from_u, uses_width, float(rtol), float(atol), int(max_steps))
        steps_total = steps_total + steps
    fitted, width, _ = from_u(u)
    fr = FitResult(names=names, units=units, params=p, stderr=se, result=code, steps=steps_total, loss=loss, n=n)
    return InverseFit(model=fitted, width=jnp.asarray(width, jnp.float32), fit=fr)


__all__ = ["OccupancyTable", "occupancy_table", "target", "predicted", "InverseFit", "fit_inverse_model"]
