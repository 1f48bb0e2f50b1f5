"""A forward sensor model and the maximum-likelihood map it implies, after Thrun, "Learning
Occupancy Grid Maps with Forward Sensor Models" (Autonomous Robots 15, 2003).

The inverse models of :mod:`jaxfusion.core.models` update every cell of a cone on its own, so a
wide cone that meets a near surface with one edge paints an arc at that range across the whole
opening (Forouher et al., section IV-B: the panes come out too wide) and clears, with its other
readings, cells that another reading needs (Thrun's Fig. 1).  A forward model instead asks how
likely each *reading* is under a whole map, and the map is the one that makes all readings
jointly most likely.

**Fan.**  A reading's cone is sampled as ``n_rays`` bearings evenly over the opening angle,
each with ``n_samples`` points at ranges ``r_k = (k + 1/2) step`` (static shapes).  A point
reads the cell it falls in; a cell met again by the same ray or by the neighbouring ray at the
same range is masked, so each cell counts about once per range step.

**Detection.**  An occupied cell at sample ``k`` of bearing ``b`` returns an echo with
probability ``p_c * det(b, c)``, ``det = p_detect * sigmoid((cos(inc) - cos(max_incidence)) /
incidence_width)`` (``p_detect`` head-on, 0 past the specular threshold; ``max_incidence`` is
settable).  ``p_detect < 1`` (default 0.2) matters for the map's shape: with the first echo of a
whole cone, one occupied cell at the right range explains a reading completely, so under a prior
towards free the maximum-likelihood pane is a dotted line (one cell per reading's nearest
ring); with ``p_detect = 0.3`` each further occupied cell at that range still raises the
likelihood (``1 - 0.7^n``) and the runs close up (scenario 1, seed 0, ultrasound only: pane
detection 0.70 at ``p_detect = 1``, 0.79 at 0.7, 0.87 at 0.5, 0.91 at 0.3, 0.94 at 0.2).  ``cos^2(inc) = d^T J d / lambda_max(J)`` where
``d`` is the bearing and ``J`` the cell's structure tensor (Gaussian-smoothed outer products of
the occupancy gradient, :func:`structure_tensor`): a straight surface gives its normal,
a corner, a blob or no structure gives ``cos = 1`` (diffuse).  Under ``orientation="map"``
``J`` comes from the map (the starting map, then the map of the previous round, see
:func:`fit_forward_map`) and is held fixed within a round.

**Latent normals** (``orientation="latent"``, an option; ``"map"`` is the default).  A map's structure tensor is a poor
normal for the maps this fit makes and starts from: the inverse model paints arcs and the
maximum-likelihood pane is a broken line, so on ``side_approach`` (seed 0) the tensor misread
the pane's normal by a median 20-60 deg per cell, and nearly every reading that passed a pane
cell and read longer (each of them past the true 50 deg limit) was scored as within it, which
cleared the pane.  So each touched cell's normal angle ``theta`` is an unknown of the fit beside
its occupancy (Thrun's paper and the issue name this option), started from the tensor's main
eigenvector (:func:`orientation_from_tensor`), with ``cos^2(inc) = (1 + cos 2(phi - theta)) / 2``
(:func:`latent_detection`, smooth, either side of a surface) and a weak von Mises prior around
the start; a cell then stays occupied where one set of readings echoes from it and others,
past its specular limit, pass it silently.  One joint L-BFGS over occupancy and angles (their
scales and curvatures far apart, the angles' sharp at the specular edge) never converged in
300 steps; the fit alternates instead (block coordinate ascent, :func:`fit_forward_map`):
the occupancy under fixed normals, then every normal on its own, exactly scored at a grid
of angles, since a reading's likelihood is affine in any one sample's detection term.  A latent
normal can hide a free cell from every reading that looks through it (turned past their
specular limit), which makes the readings look silent about it; the fit therefore leaves a cell
to the prior (below) only where the readings are silent under its fitted normal and under the
normal's prior centre alike.

**Ray-casting order** (``fan="first"``, the default).  The sonar reports the first echo of the
whole cone (the simulator's, and the SRF08's, rule: the minimum over the fan), so the fan is
swept outward range by range: ``q_k = 1 - prod_b (1 - p_bk det_bk)`` is the chance that some
bearing echoes at range ``k`` and ``P(first at k) = q_k prod_{j<k} (1 - q_j)``; ``P(none) =
prod_k (1 - q_k)``.  ``fan="mixture"`` instead treats the reading as caused along one bearing
drawn uniformly, ``P_b(first at k) = d_bk prod_{j<k}(1 - d_bj)``, averaged over bearings (the
reading Thrun's paper gives for a narrow beam); it clears less, because one free bearing
explains a long reading.

**Range mixture** (Probabilistic Robotics 6.3, the components of :mod:`calib`'s beam
mixture): given the first echo at ``r_k`` the reading ``z`` is ``w_hit N(z; r_k, sigma)``
(its mass beyond ``max_range`` is a "no echo", below ``min_range`` a "too close") +
``w_short`` a truncated exponential on ``[0, r_k)`` + ``w_max`` the "no echo" spike +
``w_rand`` uniform on ``[0, max_range]``; given no echo at all, ``1 - w_rand`` goes to "no
echo" and ``w_rand`` stays uniform.  ``log p(z | map)`` is the log-sum-exp over ``k`` and the
no-echo case.  Ignored readings (NaN) carry no weight.

**Cut fans.**  :func:`fit_forward_map` ends each hit reading's fan ``cut_sigmas`` hit sigmas
past the reading (:func:`length_classes`): the cells beyond change its likelihood only through
the short-reading term, and they are scored as empty there.  On the benchmark's log this
drops a third of the fan's samples; readings are grouped by fan length (static shapes) and
the NaN padding of a replay is left out.  The first-echo fan's reverse pass is written out
(:func:`_first_echo_ll`), one product per sample and the scatter back to the cells.

**Optimiser.**  The negative sum log-likelihood over per-cell logits plus a weak Gaussian prior
``prior_weight / 2 (l - logit(prior))^2`` per cell (it keeps the problem bounded: cells no
reading constrains stay near the prior, and saturated cells cannot run off to infinite logits),
minimised by ``optimistix.LBFGS``: the unknowns are the ~10^4 cells some cone touches (a static
mask), too many for dense BFGS (a 10^4 x 10^4 inverse Hessian), while L-BFGS needs only the
gradient (one reverse pass, scattered back over the fan's cells) and a short history.  It starts
from the inverse-model map, whose walls are already where the readings say.  Cells no cone
touches are left out of the unknowns; in fused mode the camera's occupied cells are fixed
evidence (logit ``camera_logit``) and left out too.

**Cells the readings leave to the prior.**  A first-echo sensor tells nothing about a cell
that is never the nearest surface of a cone and that no cone looks through before its echo
(the inside of a concave corner; a pane's end seen only past the cones' nearest points): its
:func:`data_influence` is (nearly) zero and the prior alone decides it, which is why the fitted
panes of the glass-pane scenarios came out short at their stands and at the wall.  The fit
marks such cells ``prior_decided`` (the readings' first-order gain for moving the cell from the
prior to ``p = 0.5`` is below the prior's penalty for the move); left free they are not
``known``, and :func:`forward_map` can give them an inverse-model map's state instead
(``fallback_occupied``), in every such cell or (``fallback_reach``, the inverse model's range
band) only within that band of a surface the readings decided (:func:`fallback_cells`): the
readings cannot tell the inverse model's arc past a pane's free end from the pane's own last
cells, and the band keeps the arc from extending structure that no reading confirmed.

:func:`fit_forward_map` returns a :class:`ForwardFit` with the map, the result code, the steps
and the final log-likelihood.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.scipy.special import log_ndtr
from jaxtyping import Array, Bool, Float, Int

from jaxfusion.codes import HIT, IGNORED, NO_ECHO, TOO_CLOSE
from jaxfusion.core.beams import Beams, classify_readings
from jaxfusion.core.grid import Grid
from jaxfusion.indoor import defaults as D

FANS = ("first", "mixture")
_EPS = 1.0e-6


class ForwardModel(eqx.Module):
    """Forward ultrasound model: the range mixture, the incidence term and the fan sampling.

    Attributes:
        sigma: standard deviation of the hit Gaussian (m).
        lambda_short: rate of the short-reading exponential (1/m).
        w_hit, w_short, w_max, w_rand: mixture weights (sum 1).
        max_incidence: incidence angle (rad) past which an occupied cell no longer echoes.
        incidence_width: softness of that edge, in units of ``cos(incidence)``.
        p_detect: probability that an occupied cell met head-on echoes one bearing (below 1,
            several occupied cells at one range explain a reading better than one).
        n_rays: bearings per cone (static).
        n_samples: samples per bearing (static).
        step: spacing of the samples along a bearing (m, static).
        fan: ``"first"`` or ``"mixture"`` (static, see the module docs).
    """

    sigma: Float[Array, ""]
    lambda_short: Float[Array, ""]
    w_hit: Float[Array, ""]
    w_short: Float[Array, ""]
    w_max: Float[Array, ""]
    w_rand: Float[Array, ""]
    max_incidence: Float[Array, ""]
    incidence_width: Float[Array, ""]
    p_detect: Float[Array, ""]
    n_rays: int = eqx.field(static=True, default=15)
    n_samples: int = eqx.field(static=True, default=100)
    step: float = eqx.field(static=True, default=0.03)
    fan: str = eqx.field(static=True, default="first")


def forward_model(*, sigma: float = 0.03, lambda_short: float = 1.0, w_hit: float = 0.8, w_short: float = 0.05,
                  w_max: float = 0.1, w_rand: float = 0.05, max_incidence: float = math.radians(50.0),
                  incidence_width: float = 0.05, p_detect: float = 0.2, n_rays: int = 15, max_range: float = 3.0, step: float = 0.03,
                  fan: str = "first") -> ForwardModel:
    """A :class:`ForwardModel` (weights renormalised, ``n_samples = ceil(max_range / step)``).

    Raises:
        ValueError: naming the argument, for a non-positive sigma, rate, weight, width, step or
            range, a ray count below 1, an incidence outside (0, pi/2] or an unknown fan.
    """
    for name, v in (("sigma", sigma), ("lambda_short", lambda_short), ("w_hit", w_hit), ("w_short", w_short),
                    ("w_max", w_max), ("w_rand", w_rand), ("incidence_width", incidence_width),
                    ("max_range", max_range), ("step", step)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if not (0 < max_incidence <= math.pi / 2):
        raise ValueError(f"max_incidence must lie in (0, pi/2] rad, got {max_incidence!r}")
    if isinstance(n_rays, bool) or int(n_rays) != n_rays or n_rays < 1:
        raise ValueError(f"n_rays must be an int >= 1, got {n_rays!r}")
    if not 0 < p_detect <= 1:
        raise ValueError(f"p_detect must lie in (0, 1], got {p_detect!r}")
    if fan not in FANS:
        raise ValueError(f"fan must be one of {FANS}, got {fan!r}")
    tot = w_hit + w_short + w_max + w_rand
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return ForwardModel(sigma=f(sigma), lambda_short=f(lambda_short), w_hit=f(w_hit / tot), w_short=f(w_short / tot),
                        w_max=f(w_max / tot), w_rand=f(w_rand / tot), max_incidence=f(max_incidence),
                        incidence_width=f(incidence_width), p_detect=f(p_detect), n_rays=int(n_rays),
                        n_samples=int(math.ceil(max_range / step - 1e-9)), step=float(step), fan=fan)


# ----------------------------------------------------------------------------------------------
# geometry: the fan's cells


class Fan(eqx.Module):
    """The cells one reading's fan samples (leading batch axes allowed).

    Attributes:
        cell: ``(R, K)`` int32 flat cell index (0 where invalid).
        valid: ``(R, K)`` bool, in bounds and not a repeat of a cell already counted.
        dx, dy: ``(R,)`` float32 unit bearing of each ray.
        r: ``(K,)`` float32 sample ranges (m).
    """

    cell: Int[Array, "R K"]
    valid: Bool[Array, "R K"]
    dx: Float[Array, " R"]
    dy: Float[Array, " R"]
    r: Float[Array, " K"]


def fan_cells(model: ForwardModel, grid: Grid, x, y, yaw, fov) -> Fan:
    """The fan of one reading from ``(x, y)`` (m) along ``yaw`` (rad) with opening ``fov`` (rad)."""
    n_r, n_k = model.n_rays, model.n_samples
    dt = jnp.result_type(x)
    frac = jnp.linspace(-0.5, 0.5, n_r, dtype=dt) if n_r > 1 else jnp.zeros(1, dt)
    ang = yaw + frac * fov
    dx, dy = jnp.cos(ang), jnp.sin(ang)
    r = (jnp.arange(n_k, dtype=dt) + 0.5) * model.step
    px = x + dx[:, None] * r[None, :]
    py = y + dy[:, None] * r[None, :]
    origin = grid.origin.astype(dt)
    ix = jnp.floor((px - origin[0]) / grid.resolution).astype(jnp.int32)
    iy = jnp.floor((py - origin[1]) / grid.resolution).astype(jnp.int32)
    h, w = grid.shape
    inb = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    cell = jnp.where(inb, iy * w + ix, -1)
    # a repeat of the previous sample on the same ray, or of the previous ray at the same range
    rep_k = jnp.concatenate([jnp.zeros((n_r, 1), bool), cell[:, 1:] == cell[:, :-1]], axis=1)
    rep_b = jnp.concatenate([jnp.zeros((1, n_k), bool), cell[1:, :] == cell[:-1, :]], axis=0)
    valid = inb & ~rep_k & ~rep_b
    return Fan(cell=jnp.where(valid, cell, 0), valid=valid, dx=dx, dy=dy, r=r)


def structure_tensor(prob: Float[Array, "H W"], sigma_cells: float = 1.5) -> Float[Array, "3 H W"]:
    """Gaussian-smoothed ``(Jxx, Jxy, Jyy)`` of the occupancy field's gradient (central
    differences; ``sigma_cells`` the smoothing in cells).  See the module docs."""
    p = jnp.asarray(prob, jnp.float32)
    pp = jnp.pad(p, 1, mode="edge")
    gx = 0.5 * (pp[1:-1, 2:] - pp[1:-1, :-2])
    gy = 0.5 * (pp[2:, 1:-1] - pp[:-2, 1:-1])
    rad = max(1, int(math.ceil(3 * sigma_cells)))
    t = jnp.arange(-rad, rad + 1, dtype=jnp.float32)
    g = jnp.exp(-0.5 * (t / sigma_cells) ** 2)
    g = g / g.sum()

    def smooth(a):
        a = jax.vmap(lambda row: jnp.convolve(row, g, mode="same"))(a)
        return jax.vmap(lambda col: jnp.convolve(col, g, mode="same"), in_axes=1, out_axes=1)(a)

    return jnp.stack([smooth(gx * gx), smooth(gx * gy), smooth(gy * gy)])


def incidence_cos(tensor: Float[Array, "3 N"], dx, dy):
    """``cos(incidence)`` of bearing ``(dx, dy)`` on cells of structure tensor ``(Jxx, Jxy, Jyy)``
    (broadcasting); 1 where the tensor is (nearly) zero."""
    jxx, jxy, jyy = tensor[0], tensor[1], tensor[2]
    tr = jxx + jyy
    disc = jnp.sqrt(jnp.square(0.5 * (jxx - jyy)) + jnp.square(jxy))
    lmax = 0.5 * tr + disc
    ok = lmax > 1e-6
    q = dx * dx * jxx + 2 * dx * dy * jxy + dy * dy * jyy
    c2 = jnp.where(ok, q / jnp.where(ok, lmax, 1.0), 1.0)
    return jnp.sqrt(jnp.clip(c2, 0.0, 1.0) + 1e-12)


def detection(model: ForwardModel, cos_inc):
    """Probability that an occupied cell seen at ``cos(incidence)`` echoes."""
    return model.p_detect * jax.nn.sigmoid((cos_inc - jnp.cos(model.max_incidence)) / model.incidence_width)


# ----------------------------------------------------------------------------------------------
# the likelihood of one reading


def _log_range(model: ForwardModel, r, z, kind, min_range, max_range):
    """``log p(z | first echo at r)`` for ranges ``r`` (any shape) and one reading."""
    sig, lam = model.sigma, model.lambda_short
    lw = jnp.log(jnp.stack([model.w_hit, model.w_short, model.w_max, model.w_rand]))
    zc = jnp.where(kind == HIT, z, 0.5 * (min_range + max_range))
    l_hit = -0.5 * jnp.square((zc - r) / sig) - jnp.log(sig) - 0.5 * math.log(2 * math.pi)
    rr = jnp.maximum(r, 1e-3)
    log_norm = jnp.log(-jnp.expm1(-lam * rr))
    l_short = jnp.where(zc < rr, jnp.log(lam) - lam * zc - log_norm, -jnp.inf)
    l_rand = -jnp.log(max_range)
    cont = jnp.logaddexp(jnp.logaddexp(lw[0] + l_hit, lw[1] + l_short), lw[3] + l_rand)
    ne = jnp.logaddexp(lw[2], lw[0] + log_ndtr((r - max_range) / sig))
    zmin = jnp.maximum(min_range, 1e-6)
    l_close = jnp.log(-jnp.expm1(-lam * jnp.minimum(zmin, rr))) - log_norm
    tc = jnp.logaddexp(jnp.logaddexp(lw[0] + log_ndtr((zmin - r) / sig), lw[1] + l_close),
                       lw[3] + jnp.log(zmin) - jnp.log(max_range))
    return jnp.where(kind == NO_ECHO, ne, jnp.where(kind == TOO_CLOSE, tc, cont))


def _log_none(model: ForwardModel, z, kind, min_range, max_range):
    """``log p(z | no echo anywhere in the fan)``."""
    lr = jnp.log(model.w_rand)
    zmin = jnp.maximum(min_range, 1e-6)
    return jnp.where(kind == NO_ECHO, jnp.log1p(-model.w_rand),
                     jnp.where(kind == TOO_CLOSE, lr + jnp.log(zmin) - jnp.log(max_range), lr - jnp.log(max_range)))


def _log1m_exp(s):
    """``log(1 - exp(s))`` for ``s <= 0``, finite (and with finite gradients) at ``s = 0``."""
    s = jnp.minimum(s, -1e-7)
    return jnp.where(s > -0.693, jnp.log(-jnp.expm1(s)), jnp.log1p(-jnp.exp(s)))


def reading_log_likelihood(model: ForwardModel, grid: Grid, logits: Float[Array, " N"],
                           tensor: Float[Array, "3 N"], x, y, yaw, fov, range_, min_range, max_range):
    """``log p(reading | map)`` of one reading (nats; 0 for an ignored reading).

    Args:
        model: the :class:`ForwardModel`.
        grid: the map's 2D grid (``N = H * W`` cells, row-major).
        logits: ``(N,)`` occupancy logits.
        tensor: ``(3, N)`` structure tensor (:func:`structure_tensor`, flattened).
        x, y, yaw, fov: the sensor pose (m, m, rad) and opening (rad), scalars.
        range_, min_range, max_range: the reading and the sensor's interval (m).
    """
    pre = prepare_reading(model, grid, tensor, x, y, yaw, fov, range_, min_range, max_range)
    return prepared_log_likelihood(model, logits, pre)


class Prepared(eqx.Module):
    """What one reading's likelihood needs that does not change with the logits (leading batch
    axes allowed): its fan's cells, their detection terms under fixed normals, and the range
    mixture at every sample.

    Attributes:
        cell: ``(R, K)`` int32 flat cell index (0 where invalid).
        det: ``(R, K)`` float detection probability of an occupied cell (0 where invalid).
        log_range: ``(K,)`` ``log p(z | first echo at r_k)``.
        log_none: ``()`` ``log p(z | no echo)``.
        used: ``()`` bool, the reading is not ignored.
        valid: ``(R, K)`` bool, the sample counts (:class:`Fan`).
        c2, s2: ``(R,)`` ``cos 2 phi``, ``sin 2 phi`` of each ray's bearing ``phi`` (for the
            latent orientations, :func:`latent_detection`).
    """

    cell: Int[Array, "R K"]
    det: Float[Array, "R K"]
    log_range: Float[Array, " K"]
    log_none: Float[Array, ""]
    used: Bool[Array, ""]
    valid: Bool[Array, "R K"]
    c2: Float[Array, " R"]
    s2: Float[Array, " R"]


def prepare_reading(model: ForwardModel, grid: Grid, tensor: Float[Array, "3 N"], x, y, yaw, fov, range_,
                    min_range, max_range) -> Prepared:
    """The logit-independent part of :func:`reading_log_likelihood` (same arguments)."""
    kind, z = classify_readings(range_, min_range, max_range)
    z = z.astype(jnp.result_type(x))
    fan = fan_cells(model, grid, x, y, yaw, fov)
    cos_inc = incidence_cos(tensor[:, fan.cell], fan.dx[:, None], fan.dy[:, None])
    det = jnp.where(fan.valid, detection(model, cos_inc), 0.0)
    c2 = fan.dx * fan.dx - fan.dy * fan.dy
    s2 = 2.0 * fan.dx * fan.dy
    return Prepared(cell=fan.cell, det=det, log_range=_log_range(model, fan.r, z, kind, min_range, max_range),
                    log_none=_log_none(model, z, kind, min_range, max_range), used=kind != IGNORED,
                    valid=fan.valid, c2=c2, s2=s2)


def orientation_from_tensor(tensor: Float[Array, "3 N"]) -> Float[Array, " N"]:
    """The angle (rad, in ``(-pi/2, pi/2]``) of each cell's dominant normal, the structure
    tensor's main eigenvector (0 where the tensor is zero): the latent orientations' start."""
    jxx, jxy, jyy = tensor[0], tensor[1], tensor[2]
    return 0.5 * jnp.arctan2(2.0 * jxy, jxx - jyy)


def latent_detection(model: ForwardModel, pre: Prepared, cos2t, sin2t):
    """:func:`detection` of every sample of a :class:`Prepared` reading under per-cell surface
    orientations, given as ``cos 2 theta``, ``sin 2 theta`` of the normal's angle ``theta`` gathered at
    ``pre.cell`` (``(R, K)``): ``cos^2(inc) = (1 + cos 2(phi - theta)) / 2`` for the ray's
    bearing ``phi``, smooth in ``theta``, and the same from either side of the surface."""
    cc = 0.5 * (1.0 + cos2t * pre.c2[:, None] + sin2t * pre.s2[:, None])
    cos_inc = jnp.sqrt(jnp.clip(cc, 0.0, 1.0) + 1e-12)
    return jnp.where(pre.valid, detection(model, cos_inc), 0.0)


def _first_core(s, lr, ln):
    """The first-echo log-likelihood from ``s_k = log(1 - q_k)`` of each range ring."""
    before = jnp.cumsum(s) - s
    lk = _log1m_exp(s) + before + lr
    return jnp.logaddexp(jax.nn.logsumexp(lk), jnp.sum(s) + ln)


@jax.custom_vjp
def _first_echo_ll(pe, det, lr, ln):
    """``log p(z | map)`` of the ``"first"`` fan from the occupancy ``pe`` (``(R, K)``, gathered)
    of its cells.  Its reverse pass is written out: the ``(R, K)`` part of the gradient is one
    product per cell, ``ds_k / dpe = -det / (1 - pe det)``; autodiff of the same formula kept
    four ``(R, K)`` intermediates and ran at a third of the speed."""
    d = jnp.minimum(pe * det, 1.0 - _EPS)
    return _first_core(jnp.sum(jnp.log1p(-d), axis=0), lr, ln)


def _first_echo_fwd(pe, det, lr, ln):
    d = pe * det
    dc = jnp.minimum(d, 1.0 - _EPS)
    s = jnp.sum(jnp.log1p(-dc), axis=0)
    return _first_core(s, lr, ln), (pe, det, dc, d < 1.0 - _EPS, s, lr, ln)


def _first_echo_bwd(res, g):
    pe, det, dc, free, s, lr, ln = res
    _, vjp = jax.vjp(_first_core, s, lr, ln)
    g_s, g_lr, g_ln = vjp(g)
    w = jnp.where(free, -g_s[None, :] / (1.0 - dc), 0.0)
    return w * det, w * pe, g_lr, g_ln


_first_echo_ll.defvjp(_first_echo_fwd, _first_echo_bwd)


def prepared_log_likelihood(model: ForwardModel, logits: Float[Array, " N"], pre: Prepared, orient=None):
    """``log p(reading | map)`` from a :class:`Prepared` reading (0 for an ignored one).

    ``orient``: None (the detection terms ``pre.det`` of the fixed normals), or ``(cos 2 theta,
    sin 2 theta)``, each ``(N,)``, of per-cell normal angles ``theta`` (the latent
    orientations, :func:`latent_detection`)."""
    lr, ln = pre.log_range, pre.log_none
    det = pre.det if orient is None else latent_detection(model, pre, orient[0][pre.cell], orient[1][pre.cell])
    if model.fan == "first":
        # the sigmoid on the N cells (once, outside any vmap over readings), then the gather
        ll = _first_echo_ll(jax.nn.sigmoid(logits)[pre.cell], det, lr, ln)
        return jnp.where(pre.used, ll, 0.0)
    d = jnp.clip(jax.nn.sigmoid(logits[pre.cell]) * det, 0.0, 1.0 - _EPS)  # (R, K)
    log_free = jnp.log1p(-d)  # (R, K)
    before = jnp.cumsum(log_free, axis=1) - log_free
    lk = jnp.log(jnp.maximum(d, 1e-30)) + before + lr[None, :]
    lk = jnp.where(d > 0, lk, -jnp.inf)
    per_ray = jnp.logaddexp(jax.nn.logsumexp(lk, axis=1), jnp.sum(log_free, axis=1) + ln)
    ll = jax.nn.logsumexp(per_ray) - math.log(model.n_rays)
    return jnp.where(pre.used, ll, 0.0)


def _ll_of_occupancy(model: ForwardModel, pe, det, pre: Prepared):
    """``log p(reading | map)`` from the gathered occupancy ``pe`` (``(R, K)``) of its fan's cells."""
    if model.fan == "first":
        return _first_echo_ll(pe, det, pre.log_range, pre.log_none)
    d = jnp.clip(pe * det, 0.0, 1.0 - _EPS)
    log_free = jnp.log1p(-d)
    before = jnp.cumsum(log_free, axis=1) - log_free
    lk = jnp.where(d > 0, jnp.log(jnp.maximum(d, 1e-30)) + before + pre.log_range[None, :], -jnp.inf)
    per_ray = jnp.logaddexp(jax.nn.logsumexp(lk, axis=1), jnp.sum(log_free, axis=1) + pre.log_none)
    return jax.nn.logsumexp(per_ray) - math.log(model.n_rays)


def data_influence(model: ForwardModel, grid: Grid, logits: Float[Array, " N"], tensor: Float[Array, "3 N"],
                   beams: Beams, orient=None) -> Float[Array, " N"]:
    """Per cell, ``sum_r |d log p(z_r | map) / d p_c|`` over the readings ``r`` of a flat batch:
    how many nats the readings' log-likelihood moves per unit of the cell's occupancy
    probability ``p_c`` at the map ``logits`` (``(N,)``; ``orient`` as in
    :func:`prepared_log_likelihood`).

    A first-echo sensor tells nothing about a cell that is never the nearest surface of a cone
    and that no cone looks through before its echo: the inside of a concave corner (a pane's
    foot at a wall, its end at a stand) and a pane's end seen only past the cones' nearest
    points.  Such cells have (nearly) zero influence, and :func:`fit_forward_map` marks them
    ``prior_decided``.  Taken in ``p`` rather than in the logit, so that a cell the fit drove to
    0 or 1 still shows the readings that hold it there."""
    pres = prepare(model, grid, tensor, beams)
    p = jax.nn.sigmoid(logits)

    def one(pre):
        det = pre.det if orient is None else latent_detection(model, pre, orient[0][pre.cell], orient[1][pre.cell])
        g = jax.grad(lambda pe: _ll_of_occupancy(model, pe, det, pre))(p[pre.cell])
        return jnp.where(pre.valid & pre.used, jnp.abs(g), 0.0)

    g = jax.vmap(one)(pres)
    return jnp.zeros(logits.shape[0], g.dtype).at[pres.cell.reshape(-1)].add(g.reshape(-1))


def prepare(model: ForwardModel, grid: Grid, tensor: Float[Array, "3 N"], beams: Beams) -> Prepared:
    """:func:`prepare_reading` of a flat ``(B,)`` batch (vmapped)."""
    f = lambda b: prepare_reading(model, grid, tensor, b.x, b.y, b.yaw, b.fov, b.range,  # noqa: E731
                                  b.min_range, b.max_range)
    return jax.vmap(f)(beams)


def log_likelihoods(model: ForwardModel, grid: Grid, logits: Float[Array, " N"], tensor: Float[Array, "3 N"],
                    beams: Beams) -> Float[Array, " B"]:
    """Per-reading :func:`reading_log_likelihood` of a flat ``(B,)`` batch of beams (vmapped)."""
    f = lambda b: reading_log_likelihood(model, grid, logits, tensor, b.x, b.y, b.yaw, b.fov,  # noqa: E731
                                         b.range, b.min_range, b.max_range)
    return jax.vmap(f)(beams)


log_likelihoods_jit = eqx.filter_jit(log_likelihoods)


# ----------------------------------------------------------------------------------------------
# the maximum-likelihood map


def touched_cells(model: ForwardModel, grid: Grid, beams: Beams) -> np.ndarray:
    """``(H, W)`` bool: the cells some fan of ``beams`` samples (non-ignored readings), on the host."""
    return np.asarray(_touched(model, grid, beams)).reshape(grid.shape)


@eqx.filter_jit
def _touched(model, grid, beams):
    kind, _ = classify_readings(beams.range, beams.min_range, beams.max_range)
    fans = jax.vmap(lambda b: fan_cells(model, grid, b.x, b.y, b.yaw, b.fov))(beams)
    use = fans.valid & (kind != IGNORED)[:, None, None]
    n = grid.shape[0] * grid.shape[1]
    return jnp.zeros(n, bool).at[jnp.where(use, fans.cell, n)].set(True, mode="drop")


def _bucket(n: int, unit: int) -> int:
    """``n`` rounded up to a static size from a short ladder: a multiple of ``unit``, and past
    four units one of 4-8 times a power of two units (at most a quarter wasted), so logs of
    different lengths share compilations."""
    u = max(1, -(-int(n) // unit))
    if u > 4:
        e = u.bit_length() - 3
        u = -(-u // (1 << e)) << e
    return u * unit


def length_classes(model: ForwardModel, beams: Beams, *, cut_sigmas: float | None = 5.0, n_classes: int = 5,
                   pad: int = 32) -> tuple:
    """The readings of ``beams`` that carry weight, split by how far along its fan each needs
    samples (host NumPy; the fit's static shapes).

    A reading ``z`` (a hit) depends on the cells up to ``z + cut_sigmas * sigma + step``: past it
    the hit Gaussian is below ``exp(-cut_sigmas^2 / 2)``, and what is left, the short-reading
    term of an echo beyond ``z``, is dropped: the fan past the cut is scored as if it were
    empty (the no-echo case), which is what the prior holds those cells at unless some
    other reading looks there.  A "too close" reading needs the fan up to its ``min_range``
    plus the same margin; a "no echo" reading needs its whole fan.  Ignored readings (NaN) are
    left out.  The lengths are rounded up to multiples of ``ceil(n_samples / n_classes)`` and
    each class is padded with ignored readings to a size from a ladder of multiples of ``pad``
    (:func:`_bucket`), so that logs of other lengths reuse the compiled fit.

    Returns:
        a tuple of ``(model, beams)`` pairs: ``model`` with its ``n_samples`` cut to the
        class's length, ``beams`` the class's readings.  ``cut_sigmas=None`` keeps every
        fan whole (one class).
    """
    kind, z = (np.asarray(a) for a in classify_readings(beams.range, beams.min_range, beams.max_range))
    keep = kind != IGNORED
    n = model.n_samples
    if cut_sigmas is None:
        length = np.full(kind.shape, n)
    else:
        need = np.ceil((z + float(cut_sigmas) * float(model.sigma) + model.step) / model.step)
        size = max(1, int(math.ceil(n / n_classes)))
        length = np.where(kind == NO_ECHO, n, np.minimum(np.ceil(need / size) * size, n)).astype(int)
    out = []
    for L in np.unique(length[keep]):
        idx = np.nonzero(keep & (length == L))[0]
        total = _bucket(len(idx), pad)
        take = np.concatenate([idx, np.full(total - len(idx), idx[0])])
        b = jax.tree_util.tree_map(lambda a: np.asarray(a)[take], beams)
        rng = np.asarray(b.range, np.float32).copy()
        rng[len(idx):] = np.nan
        b = eqx.tree_at(lambda t: t.range, b, rng)
        out.append((dataclasses.replace(model, n_samples=int(L)), b))
    return tuple(out)


class ForwardFit(eqx.Module):
    """The result of :func:`fit_forward_map`.

    Attributes:
        logits: ``(H, W)`` float32 occupancy logits of the maximum-likelihood map.
        prob: ``(H, W)`` float32 occupancy probability.
        occupied: ``(H, W)`` bool, ``prob > threshold``.
        known: ``(H, W)`` bool, cells some cone touched (or fixed by the camera).
        result: per round, the optimistix result code (0 = successful).
        steps: per round, the L-BFGS steps taken.
        log_likelihood: sum log-likelihood of all readings (nats) at the start and after each
            round (each under the normals that round used).
        log_posterior: per round, ``(before, after)``: what L-BFGS maximises, the readings'
            sum log-likelihood minus the prior's penalty (nats), under that round's normals.  It
            rises in every round that succeeds; the likelihood alone may fall where few
            readings face many cells the prior pulls back (the prior is the price of a
            bounded problem).
        seconds: wall time of the solve rounds (s; the first call of a shape compiles too).
        normal: ``(H, W)`` float32 angle (rad) of each cell's surface normal the fit ended with
            (the latent orientations, or the structure tensor's under ``orientation="map"``).
        influence: ``(H, W)`` float32 :func:`data_influence` of the fitted map under the last
            round's normals (nats per unit of occupancy probability); under latent normals the
            larger of that under the fitted normals and under their prior's centre (a cell
            whose fitted normal hides it from the readings that look through it is not left
            to the prior by them).
        prior_decided: ``(H, W)`` bool, touched cells (camera cells excepted) where the readings
            are too weak to move the cell against the prior: moving it from the prior to
            ``p = 0.5`` would gain, to first order, less log-likelihood (``influence * |0.5 -
            prior|``) than the prior's penalty for the move (``prior_weight / 2 *
            logit(prior)^2``).  A first-echo sensor leaves such cells in concave corners and at
            pane ends seen only past the cones' nearest points (see :func:`data_influence`).
            Those that end free are not ``known``: the readings never said they are free.
    """

    logits: Float[Array, "H W"]
    prob: Float[Array, "H W"]
    occupied: Bool[Array, "H W"]
    known: Bool[Array, "H W"]
    result: tuple
    steps: tuple
    log_likelihood: tuple
    log_posterior: tuple
    seconds: float
    normal: Float[Array, "H W"]
    influence: Float[Array, "H W"]
    prior_decided: Bool[Array, "H W"]
    normal_moves: tuple = ()


def _objective(x, args):
    models, base, cells, pres, prior_logit, prior_weight = args
    logits = base.at[cells].set(x)
    prior = 0.5 * prior_weight * jnp.sum(jnp.square(x - prior_logit))
    return -(_prepared_ll(models, pres, logits) - prior)


def _prepared_ll(models, pres, logits):
    return sum(jnp.sum(jax.vmap(prepared_log_likelihood, in_axes=(None, None, 0))(m, logits, pre))
               for m, pre in zip(models, pres))


@eqx.filter_jit
def _prepare_classes(classes, grid, tensor):
    """Every class's :func:`prepare` under the normals of ``tensor``."""
    return tuple(prepare(m, grid, tensor, b) for m, b in classes)


@eqx.filter_jit
def _latent_prepared(models, pres, theta):
    """``pres`` with their detection terms under per-cell normal angles ``theta`` (``(N + 1,)``)."""
    c2, s2 = jnp.cos(2.0 * theta), jnp.sin(2.0 * theta)
    return tuple(eqx.tree_at(lambda q: q.det, pre, jax.vmap(lambda q, m=m: latent_detection(m, q, c2[q.cell],
                                                                                              s2[q.cell]))(pre))
                 for m, pre in zip(models, pres))


@eqx.filter_jit
def _solve(models, pres, base, cells, x0, prior_logit, prior_weight, rtol, atol, max_steps):
    # the fans and their detection terms are fixed within a solve: prepared once, not per step
    args = (models, base, cells, pres, prior_logit, prior_weight)
    solver = optx.LBFGS(rtol=rtol, atol=atol)
    sol = optx.minimise(_objective, solver, x0, args=args, max_steps=max_steps, throw=False)
    return (sol.value, sol.result._value, sol.stats["num_steps"], -_objective(x0, args),
            -_objective(sol.value, args))


#: :func:`_prepared_ll` jitted, for the host's checks of a round's normal moves
_total_ll = eqx.filter_jit(_prepared_ll)


@eqx.filter_jit
def _influence(classes, grid, logits, tensor):
    return sum(data_influence(m, grid, logits, tensor, b) for m, b in classes)


def normal_tensor(theta: Float[Array, " N"]) -> Float[Array, "3 N"]:
    """The rank-one structure tensor ``n n^T`` of normals at angles ``theta``: under it
    :func:`incidence_cos` is ``|cos(phi - theta)|``, the latent orientations' incidence
    (:func:`latent_detection`), so a fit with fixed latent normals is a fixed-normal fit."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * c, c * s, s * s])


@eqx.filter_jit
def _detection_gradients(models, pres, logits):
    """Per class, every fan sample's ``d log p(z) / d det`` at the map ``logits`` (prepared
    readings ``pres``), with its detection term, cell, ray's ``cos 2 phi``, ``sin 2 phi``, the
    cell's occupancy and whether it counts (all ``(B, R, K)``)."""
    p = jax.nn.sigmoid(logits)
    out = []
    for m, pres_m in zip(models, pres):

        def one(pre, m=m):
            pe = p[pre.cell]
            g = jax.grad(lambda d: _ll_of_occupancy(m, pe, d, pre))(pre.det)
            shape = pre.cell.shape
            return (g, pre.det, pre.cell, jnp.broadcast_to(pre.c2[:, None], shape),
                    jnp.broadcast_to(pre.s2[:, None], shape), pe, pre.valid & pre.used)

        out.append(jax.vmap(one)(pres_m))
    return out


@eqx.filter_jit
def _normal_gains(model, g, det, cell, c2, s2, theta, theta0, cand, orient_weight):
    """Per cell, the posterior's gain for moving its normal alone to each candidate angle: the
    grid ``cand`` (``(A,)``) and its prior's centre ``theta0`` (``(N,)``), as ``(A + 1, N)``.

    A reading's likelihood is affine in one sample's detection term (each ring's ``1 - q`` is a
    product of ``1 - p det`` over its bearings, and ``P(first at k)`` is affine in every one of
    them), so moving one sample's term by ``D`` moves its log-likelihood by exactly
    ``log(1 + g D)`` with ``g = d log p(z) / d det``; summed over the cell's samples (exact
    for a cell met once per reading) plus the von Mises prior's change."""
    n = theta.shape[0]

    def gain(c2t, s2t):
        cc = 0.5 * (1.0 + c2t * c2 + s2t * s2)
        d_new = detection(model, jnp.sqrt(jnp.clip(cc, 0.0, 1.0) + 1e-12))
        v = jnp.log(jnp.maximum(1.0 + g * (d_new - det), 1e-12))
        return jnp.zeros(n, v.dtype).at[cell].add(v)

    s_grid = jax.vmap(lambda a: gain(jnp.cos(2.0 * a), jnp.sin(2.0 * a)))(cand)  # (A, N)
    s_home = gain(jnp.cos(2.0 * theta0)[cell], jnp.sin(2.0 * theta0)[cell])  # (N,)
    vm = lambda t, t0: 0.25 * orient_weight * jnp.cos(2.0 * (t - t0))  # noqa: E731  (minus the prior)
    g_grid = s_grid + vm(cand[:, None], theta0[None, :]) - vm(theta, theta0)[None, :]
    g_home = s_home + 0.25 * orient_weight - vm(theta, theta0)
    return jnp.concatenate([g_grid, g_home[None, :]], axis=0)


def _normal_step(model, models, pres, logits, theta, theta0, tcell_mask, orient_weight, *, n_angles: int,
                 p_min: float, tol: float):
    """One block update of the latent normals at fixed occupancy: every touched cell's normal
    moved on its own to the best of ``n_angles`` angles over ``[0, pi)`` (or back to its prior's
    centre) by :func:`_normal_gains`, where that gains more than ``tol`` nats.  Only the
    samples of cells above ``p_min`` occupancy enter (a freer cell's normal moves its
    readings by less than ``p_min * p_detect`` per sample).  Returns ``(new theta, predicted
    gain per cell)`` (host NumPy, ``(N + 1,)``; the gains are 0 where a normal stays)."""
    n = theta.shape[0]
    parts = _detection_gradients(models, pres, logits)
    cols = [[] for _ in range(5)]
    for g, det, cell, c2, s2, pe, use in parts:
        g, pe, use = np.asarray(g), np.asarray(pe), np.asarray(use)
        keep = np.nonzero((use & (pe > p_min) & (g != 0)).reshape(-1))[0]
        for col, a in zip(cols, (g, det, cell, c2, s2)):
            col.append(np.asarray(a).reshape(-1)[keep])
    g, det, cell, c2, s2 = (np.concatenate(c) for c in cols)
    # a cell whose samples could not gain ``tol`` whatever its normal is left out of the sweep
    # (exactly: it would not move): a sample's gain is at most ``log(1 + g D) <= g D`` for the
    # largest change ``D`` its detection term can make (to 0 or to p_detect), and the prior's
    # gain at most its distance from its centre
    p_det = float(model.p_detect)
    room = np.maximum(g * (p_det - det), -g * det).clip(min=0.0)
    bound = np.bincount(cell, room, minlength=n) + 0.25 * orient_weight * (1.0 - np.cos(2.0 * (theta - theta0)))
    keep = (bound > tol)[cell]
    g, det, cell, c2, s2 = (a[keep] for a in (g, det, cell, c2, s2))
    pad = _bucket(max(1, g.size), 4096) - g.size
    g, det, c2, s2 = (np.concatenate([a, np.zeros(pad, np.float32)]) for a in (g, det, c2, s2))
    cell = np.concatenate([cell, np.full(pad, n - 1, np.int32)]).astype(np.int32)
    cand = (np.arange(n_angles, dtype=np.float32) + 0.5) * np.float32(math.pi / n_angles) - np.float32(math.pi / 2)
    gains = np.asarray(_normal_gains(model, jnp.asarray(g), jnp.asarray(det), jnp.asarray(cell), jnp.asarray(c2),
                                     jnp.asarray(s2), jnp.asarray(theta), jnp.asarray(theta0), jnp.asarray(cand),
                                     jnp.float32(orient_weight)))
    best = np.argmax(gains, axis=0)
    gain = gains[best, np.arange(n)]
    move = tcell_mask & (gain > tol)
    new = np.where(best < n_angles, cand[np.minimum(best, n_angles - 1)], theta0)
    return np.where(move, new, theta).astype(np.float32), np.where(move, gain, 0.0)


ORIENTATIONS = ("latent", "map")


def fit_forward_map(model: ForwardModel, grid: Grid, beams: Beams, init_logits, *, fixed=None,
                    prior: float = 0.05, prior_weight: float = 0.01, camera_logit: float = 6.0,
                    rounds: int = 2, threshold: float = 0.5, rtol: float = 1e-6, atol: float = 1e-3,
                    max_steps: int = 300, init_gain: float = 3.5, init_clip: float = 8.0,
                    normal_sigma: float = 1.5, cut_sigmas: float | None = 5.0,
                    orientation: str = "map", orientation_weight: float = 0.01, latent_rounds: int = 8,
                    n_angles: int = 36, normal_p_min: float = 0.02, normal_tol: float = 1e-3,
                    latent_rtol: float = 1e-3) -> ForwardFit:
    """The maximum-likelihood map of ``beams`` under ``model`` (see the module docs).

    Args:
        model: the :class:`ForwardModel`.
        grid: the 2D map grid.
        beams: a flat ``(B,)`` batch of every reading of the log (ignored ones allowed).
        init_logits: ``(H, W)`` the starting map's logits (the inverse-model map).  They are
            scaled by ``init_gain`` and clipped to ``+/- init_clip``; cells at exactly 0 (never
            updated) start at the prior.  The gain matters: the inverse model's free cells sit
            at ``p ~ 0.1``, and a fan of ~10^3 cells at 0.1 would never let an echo through,
            so every reading would sit on the uniform floor where the gradient vanishes.
        fixed: ``(H, W)`` bool cells held occupied as fixed evidence (the camera's occupied
            cells in fused mode), or None.
        prior: occupancy probability of the weak prior (and of cells no cone touches).
        prior_weight: weight of the prior per cell, against one reading's log-likelihood.
        camera_logit: the logit the fixed cells hold.
        rounds: solve rounds; the structure tensor (surface normals) is re-estimated from the
            map before each (the first from ``init_logits``).
        threshold: occupancy probability above which a cell is occupied.
        normal_sigma: smoothing of the structure tensor (cells, :func:`structure_tensor`).
        cut_sigmas: each fan ends this many hit sigmas past its reading (see
            :func:`length_classes`; None: whole fans).
        rtol, atol, max_steps: L-BFGS stopping settings (optimistix's Cauchy test, on the
            negative log-posterior summed over the readings, in nats, and on the logits).
        orientation: ``"map"`` (default): the normals are the structure tensor's of the map,
            re-estimated before each round and held fixed within it; ``"latent"``: every
            touched cell's surface normal is an unknown of the fit beside its occupancy,
            started from the structure tensor of ``init_logits`` and found by block coordinate
            ascent: L-BFGS on the occupancy under fixed normals (the fixed-normal fit under the
            normals' rank-one tensor, :func:`normal_tensor`), then every cell's normal on its
            own over ``n_angles`` angles (:func:`_normal_gains`: a reading's likelihood is
            affine in one sample's detection term, so ``log(1 + g D)`` is a move's exact gain
            alone), the moves kept where together they raise the posterior; rounds end when
            one, or its normal step alone, raises the posterior by less than ``latent_rtol``
            of it (or after ``latent_rounds``).  ``rounds`` applies to ``"map"`` only.
        orientation_weight: weight of the latent normals' prior around their start (a von
            Mises density of period pi, ``w / 4 (1 - cos 2 (theta - theta_0))``, about ``w / 2
            dtheta^2`` near it), which keeps the normals of cells no reading tells apart bounded.
        latent_rounds, latent_rtol: the latent ascent's round limit and stopping test.
        n_angles: the latent normals' candidate angles over ``[0, pi)`` (and each cell's start).
        normal_p_min: the latent normal step reads only the samples of cells above this
            occupancy (a freer cell's normal moves a reading by less than ``p_min * p_detect``).
        normal_tol: the least gain (nats) for which a latent normal moves.

    Raises:
        ValueError: naming the argument, for maps not of the grid's shape, a prior outside
            (0, 1), a negative weight or a round count below 1.
    """
    h, w = grid.shape
    init = np.asarray(init_logits, np.float32)
    if init.shape != (h, w):
        raise ValueError(f"init_logits must have shape {(h, w)}, got {init.shape}")
    fx = np.zeros((h, w), bool) if fixed is None else np.asarray(fixed, bool)
    if fx.shape != (h, w):
        raise ValueError(f"fixed must have shape {(h, w)}, got {fx.shape}")
    if not 0 < prior < 1:
        raise ValueError(f"prior must lie in (0, 1), got {prior!r}")
    if prior_weight < 0:
        raise ValueError(f"prior_weight must be >= 0, got {prior_weight!r}")
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds!r}")
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    prior_logit = math.log(prior / (1 - prior))
    classes = length_classes(model, beams, cut_sigmas=cut_sigmas)
    if not classes:
        raise ValueError("beams holds no reading that carries weight (every range is NaN)")
    touched = np.zeros((h, w), bool)
    for m, b in classes:
        touched |= touched_cells(m, grid, b)
    free_cells = np.nonzero((touched & ~fx).reshape(-1))[0].astype(np.int32)
    li = init.reshape(-1)[free_cells]
    x0 = np.where(li == 0, prior_logit, np.clip(init_gain * li, -init_clip, init_clip)).astype(np.float32)
    # the unknowns padded to a ladder size (stable shapes across logs): the padding points at a
    # spare cell ``h * w`` that no fan reads and sits at the prior, where its gradient is 0
    n_pad = _bucket(free_cells.size, 1024) - free_cells.size
    free_cells = np.concatenate([free_cells, np.full(n_pad, h * w, np.int32)])
    x0 = np.concatenate([x0, np.full(n_pad, prior_logit, np.float32)])
    base = np.full(h * w + 1, prior_logit, np.float32)
    base[:-1][fx.reshape(-1)] = camera_logit
    base_j, cells_j = jnp.asarray(base), jnp.asarray(free_cells)
    x = jnp.asarray(x0)
    logits = base_j.at[cells_j].set(x)
    tensor = structure_tensor(jax.nn.sigmoid(logits[:-1].reshape(h, w)), normal_sigma).reshape(3, -1)
    latent = orientation == "latent"
    results, steps, posts, seconds, changes, lls = [], [], [], 0.0, [], []
    args = (jnp.float32(prior_logit), jnp.float32(prior_weight), rtol, atol, max_steps)
    models = tuple(m for m, _ in classes)
    # the readings' log-likelihood is the solver's posterior plus the occupancy prior's penalty
    penalty_of = lambda v: float(0.5 * prior_weight * np.sum(np.square(np.asarray(v, np.float64) - prior_logit)))  # noqa: E731

    def solve(x, pres):
        x1, res, n, before, after = _solve(models, pres, base_j, cells_j, x, *args)
        x1.block_until_ready()
        if not lls:
            lls.append(float(before) + penalty_of(x))
        results.append(int(res))
        steps.append(int(n))
        return x1, float(before), float(after), float(after) + penalty_of(x1)

    if not latent:
        used_tensor = tensor
        for _ in range(rounds):
            used_tensor = tensor
            t0 = time.perf_counter()
            x, before, after, ll = solve(x, _prepare_classes(classes, grid, tensor))
            seconds += time.perf_counter() - t0
            posts.append((before, after))
            lls.append(ll)
            logits = base_j.at[cells_j].set(x)
            tensor = structure_tensor(jax.nn.sigmoid(logits[:-1].reshape(h, w)), normal_sigma).reshape(3, -1)
        normal = orientation_from_tensor(tensor)
    else:
        # block coordinate ascent: the occupancy by L-BFGS under fixed normals (the fixed-normal
        # fit, under the normals' rank-one tensor), then every cell's normal on its own
        # (_normal_step), until a normal step gains less than normal_stop
        theta0 = np.concatenate([np.asarray(orientation_from_tensor(tensor)), np.zeros(1, np.float32)])
        theta = theta0.copy()
        tmask = np.concatenate([touched.reshape(-1), [False]])
        vm = lambda t: float(0.25 * orientation_weight * np.sum(1.0 - np.cos(2.0 * (t - theta0))))  # noqa: E731
        pres = _prepare_classes(classes, grid, tensor)  # the fans, once
        used = _latent_prepared(models, pres, jnp.asarray(theta))
        last_post = -math.inf
        for _ in range(latent_rounds):
            t0 = time.perf_counter()
            x, before, after, ll = solve(x, used)
            if last_post == -math.inf:
                last_post = before - vm(theta)
            posts.append((before - vm(theta), after - vm(theta)))
            logits = base_j.at[cells_j].set(x)
            new, gain = _normal_step(model, models, used, logits, theta, theta0, tmask, orientation_weight,
                                     n_angles=n_angles, p_min=normal_p_min, tol=normal_tol)
            moved = new != theta
            step_gain = 0.0
            if moved.any():
                # the cells' moves were each judged alone: keep them if together they raise the
                # posterior, else only the larger half of the gains, and so on
                post0 = ll - vm(theta)
                for _halving in range(6):
                    trial = _latent_prepared(models, pres, jnp.asarray(new))
                    ll1 = float(_total_ll(models, trial, logits))
                    step_gain = ll1 - vm(new) - post0
                    if step_gain > 0:
                        break
                    moved &= gain > np.median(gain[moved])
                    new = np.where(moved, new, theta)
                else:
                    moved[:] = False
                if moved.any():
                    theta, used, ll = new, trial, ll1
                else:
                    step_gain = 0.0
            seconds += time.perf_counter() - t0
            changes.append(int(moved.sum()))
            lls.append(ll)
            post = ll - vm(theta) - penalty_of(x)
            # a round (the occupancy solve and the normal step) that raises the posterior by
            # less than latent_rtol of it ends the ascent, and so does a normal step that
            # gains less than that: the normals have settled, and the occupancy is the
            # optimum under the normals before that step (another solve would start there)
            if (not moved.any() or post - last_post <= latent_rtol * abs(post)
                    or step_gain <= latent_rtol * abs(post)):
                break
            last_post = post
        normal = jnp.asarray(theta)[:-1]
        used_tensor = normal_tensor(normal)
    L = logits[:-1].reshape(h, w)
    prob = jax.nn.sigmoid(L)
    influence = _influence(classes, grid, logits, used_tensor)
    if latent:
        # a latent normal can hide a cell from every reading that looks through it (turn it
        # past their specular limit), and the readings then seem to leave it to the prior; but
        # under its normal's prior centre they say it is free.  The fit chose that normal, the
        # geometry did not hide the cell: it is left to the prior only where the readings are
        # silent under both normals
        influence = jnp.maximum(influence, _influence(classes, grid, logits, normal_tensor(jnp.asarray(theta0)[:-1])))
    influence = np.asarray(influence)[:-1].reshape(h, w)
    # the readings' first-order gain for moving a cell from the prior to p = 0.5, against the
    # prior's penalty for the same move
    penalty = 0.5 * prior_weight * prior_logit ** 2
    decided = touched & ~fx & (influence * abs(0.5 - prior) < penalty)
    occupied = np.asarray(prob > threshold) & (touched | fx)
    known = (touched | fx) & ~(decided & ~occupied)
    return ForwardFit(logits=L, prob=prob, occupied=jnp.asarray(occupied), known=jnp.asarray(known),
                      result=tuple(results), steps=tuple(steps), log_likelihood=tuple(lls),
                      log_posterior=tuple(posts), seconds=seconds, normal=normal.reshape(h, w),
                      influence=jnp.asarray(influence, jnp.float32), prior_decided=jnp.asarray(decided),
                      normal_moves=tuple(changes))


def flat_beams(beams: Beams) -> Beams:
    """A stacked ``(T, B)`` :class:`Beams` (a replay's observations) as one flat ``(T * B,)`` batch."""
    return jax.tree_util.tree_map(lambda a: jnp.reshape(a, (-1,)), beams)


__all__ = ["FANS", "ForwardModel", "forward_model", "Fan", "fan_cells", "structure_tensor", "incidence_cos",
           "detection", "orientation_from_tensor", "latent_detection", "ORIENTATIONS",
           "reading_log_likelihood", "Prepared", "prepare_reading", "prepared_log_likelihood", "prepare",
           "log_likelihoods", "log_likelihoods_jit", "touched_cells", "data_influence",
           "ForwardFit", "fit_forward_map", "flat_beams"]


def within_reach(mask, reach_cells: float) -> np.ndarray:
    """``(H, W)`` bool: the cells whose centre lies within ``reach_cells`` cells (Euclidean,
    centre to centre) of a cell of ``mask`` (host NumPy; ``mask`` itself included).  One pass
    per row offset (a row's cells within the disc's half-width there, by a running sum), so the
    cost grows as ``reach_cells * H * W``.

    Raises:
        ValueError: for a negative or non-finite ``reach_cells``.
    """
    m = np.asarray(mask, bool)
    if not (math.isfinite(reach_cells) and reach_cells >= 0):
        raise ValueError(f"reach_cells must be a finite number >= 0, got {reach_cells!r}")
    h, w = m.shape
    r2 = float(reach_cells) * float(reach_cells) + 1e-9
    k = min(int(math.floor(math.sqrt(r2))), h - 1)  # a row offset of h or more meets no row
    out = np.zeros_like(m)
    for dy in range(-k, k + 1):
        half = min(int(math.floor(math.sqrt(r2 - dy * dy))), w - 1)
        # rows of mask shifted by dy (rows moved in from beyond the map are empty)
        rows = np.zeros_like(m)
        if dy >= 0:
            rows[dy:] = m[:h - dy]
        else:
            rows[:h + dy] = m[-dy:]
        # any cell of the row within [x - half, x + half]
        cs = np.concatenate([np.zeros((h, 1), np.int32), np.cumsum(rows, axis=1, dtype=np.int32)], axis=1)
        x = np.arange(w)
        out |= (cs[:, np.minimum(x + half + 1, w)] - cs[:, np.maximum(x - half, 0)]) > 0
    return out


def fallback_cells(fit: ForwardFit, resolution: float, reach: float | None) -> np.ndarray:
    """``(H, W)`` bool: the ``prior_decided`` cells of ``fit`` that may take an inverse-model
    map's state (:func:`forward_map`'s ``fallback_occupied``).

    ``reach`` None: every one.  A number (m): only those within ``reach`` of a surface the
    readings did decide (a cell occupied in ``fit`` and not ``prior_decided``, the camera's fixed
    cells included).  A first-echo sensor leaves to the prior both a decided surface's hidden
    part (a concave corner's inside, a pane's cells beside the cells its echoes hold) and the
    inverse model's arc beyond a surface's end (scenario 2's free pane end, seen only at the
    echo's range, where the arc past the end and the pane's own last cells are worth the same
    ~0.02 nats a cell to the readings): the readings cannot tell them apart.  The inverse model
    marks a surface within its range band of where the readings put it, so within that band
    (``SensorModel.max_band``) its occupied cells are taken as the decided surface's, and farther
    ones, which would extend structure no reading confirmed, stay at the prior (free, not known).

    Raises:
        ValueError: for a negative ``reach`` or a non-positive ``resolution``.
    """
    dec = np.asarray(fit.prior_decided, bool)
    if reach is None:
        return dec
    if not (math.isfinite(reach) and reach >= 0):
        raise ValueError(f"fallback_reach must be None or a finite number >= 0 (m), got {reach!r}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be > 0, got {resolution!r}")
    decided = np.asarray(fit.occupied, bool) & ~dec
    return dec & within_reach(decided, reach / resolution)


def _fallback_mask(fallback_occupied, shape: tuple) -> np.ndarray:
    fb = np.asarray(fallback_occupied, bool)
    if fb.shape != shape:
        raise ValueError(f"fallback_occupied must have shape {shape}, got {fb.shape}")
    return fb


def with_fallback(fit: ForwardFit, fallback_occupied, resolution: float, reach: float | None) -> ForwardFit:
    """``fit`` with its :func:`fallback_cells` given the state of ``fallback_occupied`` (``(H,
    W)`` bool, an inverse-model map); those of them that come out occupied become ``known``.
    What :func:`forward_map` does after the fit."""
    fb = _fallback_mask(fallback_occupied, tuple(np.shape(fit.occupied)))
    dec = fallback_cells(fit, resolution, reach)
    occ = np.where(dec, fb, np.asarray(fit.occupied))
    return eqx.tree_at(lambda f: (f.occupied, f.known), fit,
                       (jnp.asarray(occ), jnp.asarray(np.asarray(fit.known) | (dec & occ))))


#: the fallbacks of a forward map's prior-decided cells: ``"auto"`` (:func:`fallback_for`),
#: ``"band"`` (the inverse map's state within its range band of a decided surface), ``"inverse"``
#: (its state in every such cell), ``"prior"`` (none: free, not known)
FALLBACKS = D.FORWARD_FALLBACKS


def fallback_for(fallback: str, camera_occupied=None) -> str:
    """The fallback a forward map uses: ``fallback`` itself, or for ``"auto"`` the default of
    the map's kind (:mod:`jaxfusion.indoor.defaults`): ``"band"`` where camera cells are held
    fixed (``camera_occupied`` given with an occupied cell), ``"inverse"`` otherwise.

    Raises:
        ValueError: for a ``fallback`` not in :data:`FALLBACKS`.
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    if fallback != "auto":
        return fallback
    fused = camera_occupied is not None and bool(np.any(np.asarray(camera_occupied)))
    return D.FORWARD_FALLBACK_FUSED if fused else D.FORWARD_FALLBACK_ULTRASOUND


def resolve_fallback(fallback: str, camera_occupied, fallback_occupied, inverse_model, max_range: float,
                     resolution: float) -> tuple[str, object, float | None]:
    """What :func:`forward_map` gets for a fallback setting: ``(name, fallback_occupied,
    fallback_reach)``.

    Args:
        fallback: a setting of :data:`FALLBACKS` (``"auto"`` resolved by :func:`fallback_for`).
        camera_occupied: the fit's fixed camera cells, or None (ultrasound only).
        fallback_occupied: the inverse-model map the cells left to the prior would take, or None.
        inverse_model: the ultrasound inverse model whose range band the ``"band"`` fallback
            reaches (``SensorModel.max_band(max_range, resolution)``).
        max_range, resolution: the readings' largest max range and the grid's cell (m).

    Returns:
        ``("prior", None, None)`` under ``"prior"`` or without a ``fallback_occupied``;
        ``("inverse", fallback_occupied, None)``; ``("band", fallback_occupied, reach)``.

    Raises:
        ValueError: for a ``fallback`` not in :data:`FALLBACKS`, or ``"band"`` without an
            ``inverse_model``.
    """
    fb = fallback_for(fallback, camera_occupied)
    if fb == "prior" or fallback_occupied is None:
        return "prior", None, None
    if fb == "inverse":
        return fb, fallback_occupied, None
    if inverse_model is None:
        raise ValueError("the band fallback needs inverse_model (the ultrasound inverse model, whose range band it "
                         "reaches)")
    return fb, fallback_occupied, float(inverse_model.max_band(float(max_range), float(resolution)))


def forward_map(grid: Grid, beams: Beams, us_prob, *, camera_occupied=None, model: ForwardModel | None = None,
                fallback_occupied=None, fallback_reach: float | None = None, **fit_kw) -> ForwardFit:
    """:func:`fit_forward_map` from an inverse-model ultrasound layer: the usual entry point.

    Args:
        grid: the 2D map grid.
        beams: every reading of the log, any stacked shape (flattened here).
        us_prob: ``(H, W)`` the inverse model's ultrasound occupancy probability (the start).
        camera_occupied: ``(H, W)`` bool camera-occupied cells, held fixed (fused mode), or None
            (ultrasound only).  The returned ``occupied`` and ``known`` include them.
        model: the :class:`ForwardModel`; None builds :func:`forward_model` with the beams'
            largest ``max_range``.
        fallback_occupied: ``(H, W)`` bool, an inverse-model map's occupied cells (the
            pipeline's), or None.  Given, every ``prior_decided`` cell (one the readings leave
            to the prior, :class:`ForwardFit`) takes its state from it: the forward map where
            the readings decide, the inverse model where they cannot (concave corners, pane ends
            past the cones' nearest points, which the inverse model's arcs paint).  The cells it
            makes occupied are ``known``.  None: they stay at the prior (free, and not known).
        fallback_reach: None (default): every ``prior_decided`` cell takes the fallback's state;
            a distance (m, the inverse model's range band, ``SensorModel.max_band``): only
            those within it of a surface the readings decided (:func:`fallback_cells`); the
            rest stay at the prior, free and not known.
        fit_kw: passed to :func:`fit_forward_map`.

    Raises:
        ValueError: for a ``fallback_occupied`` not of the grid's shape, a negative
            ``fallback_reach``, a ``fallback_reach`` without ``fallback_occupied`` (and see
            :func:`fit_forward_map`).
    """
    flat = flat_beams(beams)
    if model is None:
        model = forward_model(max_range=float(np.nanmax(np.asarray(flat.max_range))))
    p = np.clip(np.asarray(us_prob, np.float64), 1e-6, 1 - 1e-6)
    init = np.log(p / (1 - p)).astype(np.float32)
    fb = None
    if fallback_reach is not None and not (math.isfinite(fallback_reach) and fallback_reach >= 0):
        raise ValueError(f"fallback_reach must be None or a finite number >= 0 (m), got {fallback_reach!r}")
    if fallback_occupied is not None:
        fb = _fallback_mask(fallback_occupied, tuple(grid.shape))  # before the fit, not after it
    elif fallback_reach is not None:
        raise ValueError(f"fallback_reach needs fallback_occupied (the inverse-model map it draws from), got "
                         f"fallback_reach={fallback_reach!r} and fallback_occupied=None")
    fit = fit_forward_map(model, grid, flat, init, fixed=camera_occupied, **fit_kw)
    if fb is not None:
        fit = with_fallback(fit, fb, float(grid.resolution), fallback_reach)
    if camera_occupied is not None:
        cam = jnp.asarray(camera_occupied, bool)
        fit = eqx.tree_at(lambda f: (f.occupied, f.known), fit, (fit.occupied | cam, fit.known | cam))
    return fit


__all__ += ["within_reach", "fallback_cells", "with_fallback", "FALLBACKS", "fallback_for", "resolve_fallback",
            "forward_map"]
