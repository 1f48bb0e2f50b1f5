"""Ultrasound range model per sensor: the beam mixture of Probabilistic Robotics, section 6.3.

For a reading taken from a known pose in a known map, the expected range ``mu(half_angle)`` is
the first echo inside the cone: rays are cast at fixed fractions ``f_k = linspace(-1, 1, K)``
of the half-angle (the simulator's own ray pattern) against the map's segments, each ray
ends at its first surface (lost when it meets that surface past its specular threshold), and
the rays are combined by a soft minimum of temperature ``tau`` (m).  ``mu`` is therefore a
differentiable function of the opening angle.  The reading ``z`` then follows the mixture

* ``hit``: ``N(z; scale * mu + bias, sigma^2)`` (range scale = speed-of-sound error, bias),
* ``short``: ``lambda exp(-lambda z) / (1 - exp(-lambda mu'))`` on ``z < mu'``,
* ``max``: a spike at "no echo" (``+inf`` or ``z >= max_range``),
* ``rand``: uniform on ``[0, max_range]``,

with weights ``w`` (a softmax).  A Gaussian hit beyond ``max_range`` is a "no echo" too, and
anything below ``min_range`` is "too close" (``-inf``), so the likelihood is a mixed
discrete/continuous one and the simulator's clipping is part of the model.

Parameters are fitted by maximum likelihood with ``optimistix.minimise`` (BFGS) in an
unconstrained vector ``u = [logit(half / (pi/2)), log sigma, log scale, bias, log lambda,
z_hit, z_short, z_max]`` (``z_rand = 0``), every sensor of an array in one compiled call.
BFGS runs in coordinates ``v`` with ``u = start + T v``, ``T`` from the eigenvalues of the
Hessian at the start (:func:`_preconditioner`), so that its first steps are nearly Newton's
(in ``u`` itself, the bias's curvature is ~1e4 times the mixture logits' and BFGS can stop on
a short step with the weights still at their start).  A tiny ridge (``1e-4``) on the mixture logits and ``log lambda`` keeps unused components
from drifting to ``-inf``.  The vertical extent of objects is ignored (every surface is
assumed to span the sensor's height).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.scipy.special import log_ndtr
from jaxtyping import Array, Bool, Float

from ._result import FitResult, StepLimitedMinimiser, result_code, safe_inverse, step_limit

PARAM_NAMES = ("fov", "sigma", "scale", "bias", "lambda_short", "w_hit", "w_short", "w_max", "w_rand")
PARAM_UNITS = ("rad", "m", "", "m", "1/m", "", "", "", "")
_BIG = 1.0e3  # sentinel range (m) of a ray that meets nothing
_RIDGE = 1.0e-4
_HALF_MAX = math.pi / 2


class Segments(eqx.Module):
    """The known map as line segments (m).

    Attributes:
        a, b: ``(M, 2)`` float32 end points.
        cos_max: ``(M,)`` float32 cosine of each surface's specular threshold (0 = diffuse).
    """

    a: Float[Array, "M 2"]
    b: Float[Array, "M 2"]
    cos_max: Float[Array, " M"]


def segments_from_world(world) -> Segments:
    """The packed edges of a :class:`jaxfusion.sim.indoor.World` (with their specular
    thresholds)."""
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
    return Segments(a=f32(world.seg_a), b=f32(world.seg_b), cos_max=f32(np.clip(world.seg_cos_max, 0.0, 1.0)))


def segments_from_occupancy(occupied, origin, resolution: float) -> Segments:
    """Boundary edges of the occupied cells of a 2D mask, merged into maximal straight runs.

    Args:
        occupied: ``(H, W)`` bool, row ``i`` at ``y = origin[1] + i * resolution`` (m).
        origin: ``(2,)`` map corner of cell ``(0, 0)`` (m).
        resolution: cell size (m).
    """
    occ = np.asarray(occupied, bool)
    if occ.ndim != 2:
        raise ValueError(f"occupied must be a 2D mask, got shape {occ.shape}")
    res = float(resolution)
    ox, oy = (float(v) for v in origin)
    pad = np.pad(occ, 1)
    a, b = [], []
    # horizontal edges between rows i-1 and i (y = i): runs along x
    hor = pad[1:, 1:-1] != pad[:-1, 1:-1]  # (H + 1, W)
    for i in range(hor.shape[0]):  # a loop over grid lines, not cells
        row = np.concatenate([[False], hor[i], [False]]).astype(np.int8)
        d = np.diff(row)
        for s, e in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
            a.append((ox + s * res, oy + i * res))
            b.append((ox + e * res, oy + i * res))
    ver = pad[1:-1, 1:] != pad[1:-1, :-1]  # (H, W + 1)
    for j in range(ver.shape[1]):
        col = np.concatenate([[False], ver[:, j], [False]]).astype(np.int8)
        d = np.diff(col)
        for s, e in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
            a.append((ox + j * res, oy + s * res))
            b.append((ox + j * res, oy + e * res))
    if not a:
        raise ValueError("occupied has no occupied cell")
    return Segments(a=jnp.asarray(np.asarray(a, np.float32)), b=jnp.asarray(np.asarray(b, np.float32)),
                    cos_max=jnp.zeros(len(a), jnp.float32))


#: :func:`range_data` pads each sensor's readings to a multiple of this many (masked out)
PAD_READINGS = 64


def _bucket(n: int) -> int:
    """The smallest ``2^k`` or ``3 * 2^(k-1)`` that is at least ``n`` (at most a third more)."""
    n = max(int(n), 1)
    p = 1 << (n - 1).bit_length()
    return 3 * p // 4 if p >= 4 and 3 * p // 4 >= n else p


#: the fewest segment rows a ray-table fit is compiled for: the fit reads segments only where
#: its table points, so rows cost nothing per step, and every map of up to this many segments
#: (a room's walls, a camera reference's edges, a 0.05 m map of a small room) shares one
#: compiled fit for a given log size
MIN_TABLE_SEGMENTS = 512


def _padded_segments(seg: Segments, nbr) -> tuple[Segments, Array]:
    """``seg`` and its neighbour table padded to :func:`_bucket` rows, at least
    :data:`MIN_TABLE_SEGMENTS` (degenerate segments at the origin, no neighbours), for a fit that
    reads segments only where a ray table points: maps of similar size then share one compiled
    fit, at no cost per step."""
    m = int(seg.a.shape[0])
    extra = _bucket(max(m, MIN_TABLE_SEGMENTS)) - m
    if extra == 0:
        return seg, nbr
    z2 = jnp.zeros((extra, 2), seg.a.dtype)
    return (Segments(a=jnp.concatenate([seg.a, z2]), b=jnp.concatenate([seg.b, z2]),
                     cos_max=jnp.concatenate([seg.cos_max, jnp.zeros(extra, seg.cos_max.dtype)])),
            jnp.concatenate([nbr, jnp.full((extra, nbr.shape[1]), -1, nbr.dtype)]))


class RangeData(eqx.Module):
    """Readings of an array of ``S`` sensors, padded to ``N`` per sensor.

    Attributes:
        x, y, yaw: ``(S, N)`` float32 sensor poses in the map frame (m, m, rad).
        range: ``(S, N)`` float32 readings (m; ``+inf`` no echo, ``-inf`` too close).
        mask: ``(S, N)`` bool, True for a real reading (False for padding and NaN readings).
        min_range, max_range: the sensors' valid interval (m), host floats.
    """

    x: Float[Array, "S N"]
    y: Float[Array, "S N"]
    yaw: Float[Array, "S N"]
    range: Float[Array, "S N"]
    mask: Bool[Array, "S N"]
    min_range: float = eqx.field(static=True)
    max_range: float = eqx.field(static=True)

    @property
    def n_sensors(self) -> int:
        return int(self.range.shape[0])


def range_data(sensor, x, y, yaw, range_, *, min_range: float, max_range: float,
               n_sensors: int | None = None) -> RangeData:
    """Group flat readings by sensor into a padded :class:`RangeData`.

    Args:
        sensor: ``(K,)`` int sensor index of each reading (0 .. S-1).
        x, y, yaw: ``(K,)`` sensor poses (m, m, rad).
        range_: ``(K,)`` readings (m; ``+inf`` no echo, ``-inf`` too close, NaN ignored).
        min_range, max_range: valid interval (m), ``0 <= min_range < max_range``.
        n_sensors: number of sensors (default ``max(sensor) + 1``).

    Raises:
        ValueError: naming the argument, for mismatched shapes, negative indices, non-finite
            poses, or a bad range interval.
    """
    s = np.asarray(sensor)
    if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"sensor must be a 1D int array, got dtype {s.dtype} shape {s.shape}")
    arrs = {}
    for name, v in (("x", x), ("y", y), ("yaw", yaw), ("range", range_)):
        a = np.asarray(v, np.float64)
        if a.shape != s.shape:
            raise ValueError(f"{name} must have shape {s.shape}, got {a.shape}")
        if name != "range" and not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite")
        arrs[name] = a
    if s.size and s.min() < 0:
        raise ValueError(f"sensor indices must be >= 0, got {s.min()}")
    lo, hi = float(min_range), float(max_range)
    if not (0.0 <= lo < hi and math.isfinite(hi)):
        raise ValueError(f"need 0 <= min_range < max_range, got min_range={min_range!r}, max_range={max_range!r}")
    n_s = int(s.max()) + 1 if n_sensors is None else int(n_sensors)
    counts = np.bincount(s, minlength=n_s)[:n_s]
    n = max(int(counts.max()) if counts.size else 1, 1)
    n = -(-n // PAD_READINGS) * PAD_READINGS  # shared shapes: logs of similar length share compiled fits
    out = {k: np.zeros((n_s, n), np.float32) for k in arrs}
    mask = np.zeros((n_s, n), bool)
    for i in range(n_s):  # a loop over sensors
        sel = np.nonzero(s == i)[0]
        for k, a in arrs.items():
            out[k][i, :len(sel)] = a[sel]
        mask[i, :len(sel)] = ~np.isnan(arrs["range"][sel])
    out["range"] = np.where(mask, out["range"], np.float32(hi))
    j = lambda a: jnp.asarray(a)  # noqa: E731
    return RangeData(x=j(out["x"]), y=j(out["y"]), yaw=j(out["yaw"]), range=j(out["range"]),
                     mask=j(mask), min_range=lo, max_range=hi)


def range_data_from_simlog(log, *, true_poses: bool = True) -> RangeData:
    """The ultrasound readings of a :class:`jaxfusion.sim.indoor.SimLog` by sensor."""
    p = log.us_pose_true if true_poses else log.us_pose
    us = log.ultrasound
    return range_data(log.us_sensor, p[:, 0], p[:, 1], p[:, 2], log.us_range, min_range=us.min_range,
                      max_range=us.max_range, n_sensors=us.n)


class BeamMixture(eqx.Module):
    """Physical parameters of the beam mixture (float32 scalars, or ``(S,)`` for an array).

    Attributes:
        fov: effective full opening angle (rad).
        sigma: range noise of the hit Gaussian (m).
        scale, bias: reading = ``scale * expected + bias`` (-, m).
        lambda_short: rate of the short-reading exponential (1/m).
        w_hit, w_short, w_max, w_rand: mixture weights (sum 1).
    """

    fov: Float[Array, "..."]
    sigma: Float[Array, "..."]
    scale: Float[Array, "..."]
    bias: Float[Array, "..."]
    lambda_short: Float[Array, "..."]
    w_hit: Float[Array, "..."]
    w_short: Float[Array, "..."]
    w_max: Float[Array, "..."]
    w_rand: Float[Array, "..."]


def beam_mixture(*, fov=math.radians(30.0), sigma=0.05, scale=1.0, bias=0.0, lambda_short=1.0,
                 w_hit=0.7, w_short=0.1, w_max=0.1, w_rand=0.1) -> BeamMixture:
    """A :class:`BeamMixture` (weights renormalised), checking every value.

    Raises:
        ValueError: naming the argument, for ``fov`` outside (0, pi), a non-positive sigma,
            scale or rate, or a weight that is not positive.
    """
    vals = dict(fov=fov, sigma=sigma, scale=scale, bias=bias, lambda_short=lambda_short, w_hit=w_hit,
                w_short=w_short, w_max=w_max, w_rand=w_rand)
    arr = {k: np.asarray(v, np.float64) for k, v in vals.items()}
    for k, a in arr.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{k} must be finite, got {vals[k]!r}")
    if np.any((arr["fov"] <= 0) | (arr["fov"] >= math.pi)):
        raise ValueError(f"fov must lie in (0, pi) rad, got {fov!r}")
    for k in ("sigma", "scale", "lambda_short", "w_hit", "w_short", "w_max", "w_rand"):
        if np.any(arr[k] <= 0):
            raise ValueError(f"{k} must be > 0, got {vals[k]!r}")
    tot = arr["w_hit"] + arr["w_short"] + arr["w_max"] + arr["w_rand"]
    for k in ("w_hit", "w_short", "w_max", "w_rand"):
        arr[k] = arr[k] / tot
    return BeamMixture(**{k: jnp.asarray(a, jnp.float32) for k, a in arr.items()})


def pack(m: BeamMixture) -> Float[Array, "... 8"]:
    """Unconstrained vector ``u`` of a :class:`BeamMixture` (see the module docs)."""
    h = m.fov / 2 / _HALF_MAX
    lr = jnp.log(m.w_rand)
    return jnp.stack([jnp.log(h) - jnp.log1p(-h), jnp.log(m.sigma), jnp.log(m.scale), m.bias,
                      jnp.log(m.lambda_short), jnp.log(m.w_hit) - lr, jnp.log(m.w_short) - lr,
                      jnp.log(m.w_max) - lr], axis=-1)


def unpack(u: Float[Array, "... 8"]) -> BeamMixture:
    """:class:`BeamMixture` of an unconstrained vector ``u``."""
    half = _HALF_MAX * jax.nn.sigmoid(u[..., 0])
    z = jnp.concatenate([u[..., 5:8], jnp.zeros_like(u[..., :1])], axis=-1)
    w = jax.nn.softmax(z, axis=-1)
    return BeamMixture(fov=2 * half, sigma=jnp.exp(u[..., 1]), scale=jnp.exp(u[..., 2]), bias=u[..., 3],
                       lambda_short=jnp.exp(u[..., 4]), w_hit=w[..., 0], w_short=w[..., 1], w_max=w[..., 2],
                       w_rand=w[..., 3])


def as_vector(m: BeamMixture) -> Float[Array, "... 9"]:
    """Physical parameters in :data:`PARAM_NAMES` order."""
    return jnp.stack([getattr(m, n) for n in PARAM_NAMES], axis=-1)


def _first_surface(ang, x, y, seg: Segments):
    """Index of the first segment each ray meets and whether it meets one (no gradient).

    ``ang`` is ``(N, K)`` ray headings (rad) from ``(x, y)`` ``(N,)``."""
    dx, dy = jnp.cos(ang)[..., None], jnp.sin(ang)[..., None]  # (N, K, 1)
    m = seg.a.shape[0]
    bits = max(1, int(m - 1).bit_length())
    kmin = jnp.min(_surface_keys(dx, dy, x, y, seg.a, seg.b - seg.a, jnp.arange(m, dtype=jnp.int32), bits), axis=-1)
    return kmin & ((1 << bits) - 1), (kmin >> bits) < ((2**31 - 1) >> bits)


def _surface_keys(dx, dy, x, y, a, e, ids, bits: int):
    """``(N, K, M)`` int32 keys of rays ``(dx, dy)`` ``(N, K, 1)`` from ``(x, y)`` ``(N,)``
    against segments ``a + s e`` (``(M, 2)`` each, indices ``ids``): the range quantised to
    0.1 mm with the segment index in the low ``bits`` bits, the largest key where a ray misses,
    so one integer min-reduction finds both the nearest crossing and its segment (a variadic
    argmin does not vectorise on CPU)."""
    ex, ey = e[None, None, :, 0], e[None, None, :, 1]
    wx = (a[None, :, 0] - x[:, None])[:, None, :]  # (N, 1, M)
    wy = (a[None, :, 1] - y[:, None])[:, None, :]
    denom = dx * ey - dy * ex
    # the crossing tests without a division (t > 1e-6 and 0 <= s <= 1 with both numerators
    # multiplied by the sign of denom): one division, for the hits, instead of two everywhere
    ad = jnp.abs(denom)
    sg = jnp.where(denom < 0, -1.0, 1.0)
    tn = (wx * ey - wy * ex) * sg
    sn = (wx * dy - wy * dx) * sg
    hit = (ad > 1e-9) & (tn > 1e-6 * ad) & (sn >= 0.0) & (sn <= ad)
    t = tn / jnp.where(hit, ad, 1.0)
    q = jnp.floor(jnp.clip(t, 0.0, _BIG) * 1e4).astype(jnp.int32)
    limit = (2**31 - 1) >> bits
    return jnp.where(hit & (q < limit), q, limit) * (1 << bits) + ids[None, None, :]


def _crossing(ang, x, y, seg: Segments, idx, has, *, check_span: bool = False):
    """Range (m) along rays ``ang`` ``(N, K[, C])`` from ``(x, y)`` ``(N,)`` to segment ``idx``
    (same shape) where ``has``, with gradient (a double ``where`` around every division); ``_BIG`` where the ray
    misses it, is lost by specular reflection there, or (``check_span``) crosses its line off the
    segment."""
    idx = jnp.maximum(idx, 0)
    dx, dy = jnp.cos(ang), jnp.sin(ang)
    a, b = seg.a[idx], seg.b[idx]  # (N, K, 2)
    ex, ey = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    lead = (-1,) + (1,) * (idx.ndim - 1)  # x, y broadcast over the rays (and candidates)
    wx, wy = a[..., 0] - x.reshape(lead), a[..., 1] - y.reshape(lead)
    denom = dx * ey - dy * ex
    ok = has & (jnp.abs(denom) > 1e-9)
    safe = jnp.where(ok, denom, 1.0)
    t = (wx * ey - wy * ex) / safe
    if check_span:
        sp = jax.lax.stop_gradient((wx * dy - wy * dx) / safe)
        ok = ok & (sp >= -1e-6) & (sp <= 1.0 + 1e-6) & (jax.lax.stop_gradient(t) > 1e-6)
    # specular loss at the first surface: incidence against the surface normal
    elen = jnp.sqrt(jnp.square(ex) + jnp.square(ey))
    elen = jnp.where(elen > 0, elen, 1.0)
    cos_inc = jnp.abs(dx * (-ey / elen) + dy * (ex / elen))
    lost = jax.lax.stop_gradient(cos_inc < seg.cos_max[idx] - 1e-6)
    return jnp.where(ok & ~lost, t, _BIG)


def _soft_min(t_ray, n_rays: int, tau: float):
    if tau <= 0 or n_rays == 1:
        return jnp.min(t_ray, axis=-1)
    tau32 = jnp.float32(tau)
    return -tau32 * jax.nn.logsumexp(-t_ray / tau32, axis=-1)


def _fractions(n_rays: int):
    return jnp.linspace(-1.0, 1.0, n_rays, dtype=jnp.float32) if n_rays > 1 else jnp.zeros(1, jnp.float32)


def expected_range(half_angle, x, y, yaw, seg: Segments, *, n_rays: int = 15, tau: float = 0.002):
    """First echo (m) inside a cone of half-angle ``half_angle`` (rad), soft-min over rays.

    Pure and differentiable in ``half_angle``: which segment each ray meets first is found
    without gradient (piecewise constant in the angle), then the crossing with that segment
    is recomputed with gradient (a double ``where`` around every division), so the backward
    pass costs ``N x K``, not ``N x K x M``.

    Args:
        half_angle: scalar half opening angle (rad).
        x, y, yaw: ``(N,)`` sensor poses (m, m, rad).
        seg: the map's :class:`Segments`.
        n_rays: rays at fractions ``linspace(-1, 1, n_rays)`` of the half-angle (static).
        tau: soft-min temperature (m); 0 gives the hard minimum.

    Returns:
        ``(N,)`` float32 expected range (m); ``1e3`` where no ray meets a surface.
    """
    ang = yaw[:, None] + _fractions(n_rays)[None, :] * half_angle  # (N, K)
    first, has = jax.lax.stop_gradient(_first_surface(ang, x, y, seg))
    return _soft_min(_crossing(ang, x, y, seg, first, has), n_rays, tau)


#: the bearings a :class:`RayTable` casts: every TABLE_STEP_DEG degrees across +-90 deg of the axis
TABLE_STEP_DEG = 0.5


class RayTable(eqx.Module):
    """The first surface met by rays cast once at fixed bearings off each reading's axis.

    Attributes:
        first: ``(N, J)`` int32 index of the first segment along bearing ``j`` (-1: none).
        step: bearing step (rad); bearing ``j`` is ``-pi/2 + j * step`` off the axis.
    """

    first: Array
    step: float = eqx.field(static=True)


#: segments per step of the ray table's scan over the map (:func:`_first_surface_scan`)
TABLE_SEGMENT_BLOCK = 8


def _first_surface_scan(ang, x, y, seg: Segments, block: int = TABLE_SEGMENT_BLOCK):
    """:func:`_first_surface` as a ``lax.scan`` over blocks of ``block`` segments, the running
    minimum key ``(N, K)`` carried: the same crossing tests and the same key, but XLA's CPU
    no longer writes the ``N x K x M`` keys out before reducing them (it splits a long
    reduction off its producer), so the work stays in cache (0.75-1.0 of the CPU time on the
    bench map, alternated on the loaded machine).  The map is padded with degenerate segments
    (``a = b``), which no ray meets.  Where a ray grazes a cell corner the two programs' float
    rounding may pick the other edge (120 of 13.9 million bearings on the bench log)."""
    m = int(seg.a.shape[0])
    mp = -(-m // block) * block
    z2 = jnp.zeros((mp - m, 2), seg.a.dtype)
    a = jnp.concatenate([seg.a, z2])
    e = jnp.concatenate([seg.b, z2]) - a
    bits = max(1, int(mp - 1).bit_length())
    limit = (2**31 - 1) >> bits
    dx, dy = jnp.cos(ang)[..., None], jnp.sin(ang)[..., None]  # (N, K, 1)

    def body(kmin, blk):
        a_, e_, ids = blk
        return jnp.minimum(kmin, jnp.min(_surface_keys(dx, dy, x, y, a_, e_, ids, bits), axis=-1)), None

    nb = mp // block
    k0 = jnp.full(ang.shape, jnp.iinfo(jnp.int32).max, jnp.int32)
    kmin, _ = jax.lax.scan(body, k0, (a.reshape(nb, block, 2), e.reshape(nb, block, 2),
                                      jnp.arange(mp, dtype=jnp.int32).reshape(nb, block)))
    return kmin & ((1 << bits) - 1), (kmin >> bits) < limit


@eqx.filter_jit
def _table_chunk(x, y, yaw, seg: Segments, step: float, n_bearings: int):
    off = -_HALF_MAX + step * jnp.arange(n_bearings, dtype=jnp.float32)
    ang = yaw[:, None] + off[None, :]
    first, has = _first_surface_scan(ang, x, y, seg)
    return jnp.where(has, first, -1).astype(jnp.int32)


def ray_table(x, y, yaw, seg: Segments, *, step_deg: float = TABLE_STEP_DEG, chunk: int = 512) -> RayTable:
    """Cast the :class:`RayTable` of readings from ``(x, y, yaw)`` ``(N,)`` (m, m, rad): one
    ``N x J x M`` search, done once, in chunks of ``chunk`` readings (memory)."""
    step = math.radians(float(step_deg))
    n_b = int(round(math.pi / step)) + 1
    x, y, yaw = (jnp.asarray(np.asarray(v, np.float32)) for v in (x, y, yaw))
    n = int(x.shape[0])
    pad = (-n) % chunk
    padf = lambda a: jnp.concatenate([a, jnp.zeros(pad, jnp.float32)])  # noqa: E731
    xs, ys, yaws = padf(x), padf(y), padf(yaw)
    parts = [_table_chunk(xs[i:i + chunk], ys[i:i + chunk], yaws[i:i + chunk], seg, step, n_b)
             for i in range(0, n + pad, chunk)]  # a loop over chunks of readings (memory)
    first = jnp.concatenate(parts)[:n] if parts else jnp.zeros((0, n_b), jnp.int32)
    return RayTable(first=first, step=step)


def ray_table_of(data: RangeData, seg: Segments, *, step_deg: float = TABLE_STEP_DEG) -> RayTable:
    """The :class:`RayTable` of every (padded) reading of ``data``, in its ``(S, N)`` order
    flattened: one cast for all its sensors."""
    return ray_table(np.asarray(data.x).reshape(-1), np.asarray(data.y).reshape(-1), np.asarray(data.yaw).reshape(-1),
                     seg, step_deg=step_deg)


def segment_neighbours(seg: Segments, *, k: int = 4) -> Array:
    """``(M, w)`` int32: for each segment, up to ``k`` others that share an end point with it
    (-1 pads; ``w <= k`` is the most any segment has), found on the host.  On an occupancy map's staircase edge a riser's neighbours are
    the treads either side."""
    a, b = np.asarray(seg.a, np.float64), np.asarray(seg.b, np.float64)
    m = a.shape[0]
    ends = {}
    for i in range(m):  # a loop over segments (host, once per map)
        for p in (a[i], b[i]):
            ends.setdefault((round(float(p[0]), 5), round(float(p[1]), 5)), []).append(i)
    lists = []
    for i in range(m):
        nb = []
        for p in (a[i], b[i]):
            nb += [j for j in ends[(round(float(p[0]), 5), round(float(p[1]), 5))] if j != i and j not in nb]
        lists.append(nb[:k])
    # as wide as the map needs (a room outline's edges have 2 each): every column is a candidate
    # that expected_range_table evaluates per ray, and a column of -1 only costs
    width = max(1, max((len(nb) for nb in lists), default=1))
    out = np.full((m, width), -1, np.int32)
    for i, nb in enumerate(lists):
        out[i, :len(nb)] = nb
    return jnp.asarray(out)


def expected_range_table(half_angle, x, y, yaw, seg: Segments, first, step: float, neighbours, *,
                         n_rays: int = 15, tau: float = 0.002):
    """:func:`expected_range` with each ray's first surface looked up in a :class:`RayTable`
    (``first`` ``(N, J)``, bearing step ``step`` rad) instead of searched among all ``M``
    segments.  The candidates are the surfaces of the two table bearings either side of the
    ray and the segments that touch them (``neighbours`` from :func:`segment_neighbours`: on a
    staircase edge, the tread between two risers); the crossings with them are recomputed with
    gradient and the nearest one the ray really meets is kept.  It differs from
    :func:`expected_range` only where the ray's first surface is none of those (a surface that
    lies wholly between two table bearings and touches neither's: an object narrower than
    ``step`` x range).  Each call costs ``N x K x (2 + 2 k)``, not ``N x K x M``."""
    off = _fractions(n_rays)[None, :] * half_angle * jnp.ones_like(yaw)[:, None]  # (N, K)
    ang = yaw[:, None] + off
    n_b = first.shape[-1]
    j0 = jnp.clip(jnp.floor(jax.lax.stop_gradient((off + _HALF_MAX) / step)).astype(jnp.int32), 0, n_b - 2)
    c = jnp.stack([jnp.take_along_axis(first, j0, axis=-1), jnp.take_along_axis(first, j0 + 1, axis=-1)], -1)
    nb = jnp.where((c >= 0)[..., None], neighbours[jnp.maximum(c, 0)], -1)  # (N, K, 2, k)
    cand = jnp.concatenate([c, nb.reshape(c.shape[:-1] + (-1,))], axis=-1)  # (N, K, 2 + 2 k)
    angc = jnp.broadcast_to(ang[..., None], cand.shape)
    t = jnp.min(_crossing(angc, x, y, seg, cand, cand >= 0, check_span=True), axis=-1)
    return _soft_min(t, n_rays, tau)


def _table_mu_and_slope(half_angle, x, y, yaw, seg: Segments, first, step: float, neighbours, *,
                        n_rays: int = 15, tau: float = 0.002):
    """:func:`expected_range_table` and its derivative in ``half_angle``, written out: the same
    candidates and crossings (``mu`` to float rounding: 5e-7 m at 4 m, the two programs fuse
    differently), and ``d mu / d half`` from
    ``d t / d angle = t (dx ex + dy ey) / denom`` of each ray's nearest crossing (ties averaged,
    as JAX's rule for a minimum does) through the soft minimum's weights.  What
    ``jax.jvp`` of :func:`expected_range_table` gives, to float rounding (within 5e-5 of the
    largest slope), at 0.5-0.8 of its CPU time (the generic forward pass carries a tangent
    through every candidate's arithmetic)."""
    frac = _fractions(n_rays)
    off = frac[None, :] * half_angle * jnp.ones_like(yaw)[:, None]  # (N, K)
    ang = yaw[:, None] + off
    n_b = first.shape[-1]
    j0 = jnp.clip(jnp.floor((off + _HALF_MAX) / step).astype(jnp.int32), 0, n_b - 2)
    c = jnp.stack([jnp.take_along_axis(first, j0, axis=-1), jnp.take_along_axis(first, j0 + 1, axis=-1)], -1)
    nb = jnp.where((c >= 0)[..., None], neighbours[jnp.maximum(c, 0)], -1)  # (N, K, 2, k)
    cand = jnp.concatenate([c, nb.reshape(c.shape[:-1] + (-1,))], axis=-1)  # (N, K, 2 + 2 k)
    angc = jnp.broadcast_to(ang[..., None], cand.shape)
    t = _crossing(angc, x, y, seg, cand, cand >= 0, check_span=True)
    # the slope of each crossing in the ray's angle (0 where it is no crossing)
    idx = jnp.maximum(cand, 0)
    a, b = seg.a[idx], seg.b[idx]
    ex, ey = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    dx, dy = jnp.cos(angc), jnp.sin(angc)
    denom = dx * ey - dy * ex
    real = t < _BIG
    slope = jnp.where(real, t * (dx * ex + dy * ey) / jnp.where(real, denom, 1.0), 0.0)
    t_ray = jnp.min(t, axis=-1)  # (N, K)
    at = t == t_ray[..., None]
    s_ray = jnp.sum(jnp.where(at, slope, 0.0), axis=-1) / jnp.sum(at, axis=-1).astype(slope.dtype)
    ds = s_ray * frac[None, :]  # d t_ray / d half
    if tau <= 0 or n_rays == 1:
        mu = jnp.min(t_ray, axis=-1)
        at_k = t_ray == mu[:, None]
        return mu, jnp.sum(jnp.where(at_k, ds, 0.0), axis=-1) / jnp.sum(at_k, axis=-1).astype(ds.dtype)
    tau32 = jnp.float32(tau)
    lse = jax.nn.logsumexp(-t_ray / tau32, axis=-1)
    w = jnp.exp(-t_ray / tau32 - lse[:, None])
    return -tau32 * lse, jnp.sum(w * ds, axis=-1)


def log_likelihood(m: BeamMixture, mu, z, min_range: float, max_range: float):
    """Per-reading log-likelihood of readings ``z`` (m, ``(N,)``) with expected ranges ``mu``
    under one sensor's mixture ``m`` (scalar fields).  See the module docs."""
    zmin, zmax = jnp.float32(min_range), jnp.float32(max_range)
    no_echo = (z >= zmax) | jnp.isposinf(z)
    close = (z < zmin) | jnp.isneginf(z)
    zc = jnp.where(no_echo | close, 0.5 * (zmin + zmax), z)
    mu_p = jnp.maximum(m.scale * mu + m.bias, 1e-3)
    sig = m.sigma
    lam = m.lambda_short
    lw = jnp.log(jnp.stack([m.w_hit, m.w_short, m.w_max, m.w_rand]))
    # continuous readings
    l_hit = -0.5 * jnp.square((zc - mu_p) / sig) - jnp.log(sig) - 0.5 * jnp.log(2 * jnp.float32(math.pi))
    log_norm_short = jnp.log(-jnp.expm1(-lam * mu_p))  # log(1 - exp(-lambda mu'))
    l_short = jnp.where(zc < mu_p, jnp.log(lam) - lam * zc - log_norm_short, -jnp.inf)
    l_rand = -jnp.log(zmax)
    cont = jnp.logaddexp(jnp.logaddexp(lw[0] + l_hit, lw[1] + l_short), lw[3] + l_rand)
    # no echo: the spike plus the Gaussian's mass beyond max_range
    l_tail = log_ndtr((mu_p - zmax) / sig)
    ne = jnp.logaddexp(lw[2], lw[0] + l_tail)
    # too close: the masses below min_range
    zmin_s = jnp.maximum(zmin, 1e-6)
    l_hit_c = log_ndtr((zmin_s - mu_p) / sig)
    l_short_c = jnp.log(-jnp.expm1(-lam * jnp.minimum(zmin_s, mu_p))) - log_norm_short
    l_rand_c = jnp.log(zmin_s) - jnp.log(zmax)
    tc = jnp.logaddexp(jnp.logaddexp(lw[0] + l_hit_c, lw[1] + l_short_c), lw[3] + l_rand_c)
    return jnp.where(no_echo, ne, jnp.where(close, tc, cont))


def _mu_plain(half, xs, y, yaw, seg, tab, n_rays, tau, step):
    if tab is None:
        return expected_range(half, xs, y, yaw, seg, n_rays=n_rays, tau=tau)
    first, nbr = tab
    return expected_range_table(half, xs, y, yaw, seg, first, step, nbr, n_rays=n_rays, tau=tau)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8))
def _mu_fwd(half, xs, y, yaw, seg, tab, n_rays, tau, step):
    return _mu_plain(half, xs, y, yaw, seg, tab, n_rays, tau, step)


@_mu_fwd.defjvp
def _mu_fwd_jvp(n_rays, tau, step, primals, tangents):
    # ``mu`` depends on the parameters only through the scalar half-angle: its derivative
    # d mu / d half is one forward-mode pass with a unit tangent, and the tangent out is that
    # vector times the half-angle's tangent.  Reverse mode (BFGS's gradient) then only
    # transposes a product instead of storing and replaying the ray casts (N x K x C).  The
    # poses and the map are data: their tangents are not propagated.
    # With a ray table the derivative is written out (:func:`_table_mu_and_slope`).
    half, xs, y, yaw, seg, tab = primals
    if tab is not None and ANALYTIC_SLOPE:
        mu, dmu = _table_mu_and_slope(half, xs, y, yaw, seg, tab[0], step, tab[1], n_rays=n_rays, tau=tau)
    else:
        mu, dmu = jax.jvp(lambda h: _mu_plain(h, xs, y, yaw, seg, tab, n_rays, tau, step), (half,),
                          (jnp.ones_like(half),))
    return mu, dmu * tangents[0]


#: the table path's d mu / d half from :func:`_table_mu_and_slope` (False: ``jax.jvp``)
ANALYTIC_SLOPE = True


def _mu(half, xs, y, yaw, seg, n_rays, tau, table):
    """Expected ranges at half-angle ``half``: differentiable in ``half`` only (forward mode)."""
    tab, step = (None, 0.0) if table is None else ((table[0], table[2]), float(table[1]))
    return _mu_fwd(half, xs, y, yaw, seg, tab, n_rays, tau, step)


def _mu_taylor(half, xs, y, yaw, seg, n_rays, tau, table):
    """``mu``, ``d mu / d half`` and ``d2 mu / d half2`` at ``half`` (nested forward mode)."""
    tab, step = (None, 0.0) if table is None else ((table[0], table[2]), float(table[1]))
    f = lambda h: _mu_plain(h, xs, y, yaw, seg, tab, n_rays, tau, step)  # noqa: E731
    (mu, d1), (_, d2) = jax.jvp(lambda h: jax.jvp(f, (h,), (jnp.ones_like(h),)), (half,), (jnp.ones_like(half),))
    return mu, d1, d2


def _nll_of_mu(m, mu, z, mask, min_range, max_range):
    return -jnp.sum(jnp.where(mask, log_likelihood(m, mu, z, min_range, max_range), 0.0))


def _nll_sum(u, xs, y, yaw, z, mask, seg, min_range, max_range, n_rays, tau, table=None):
    m = unpack(u)
    mu = _mu(m.fov / 2, xs, y, yaw, seg, n_rays, tau, table)
    return _nll_of_mu(m, mu, z, mask, min_range, max_range)


_GRID_FOV_DEG = (8.0, 12.0, 16.0, 20.0, 25.0, 30.0, 35.0, 40.0, 50.0, 60.0, 75.0, 90.0, 110.0, 130.0)
def _grid_start(u_init, xs, y, yaw, z, mask, seg, min_range, max_range, n_rays, tau, table=None):
    """A data-driven start: for each opening angle of a coarse grid, the robust bias
    (median of ``z - mu``) and noise (1.4826 MAD) of the echoes, scale 1; the grid point of
    lowest likelihood wins.  Mixture weights and ``lambda`` come from ``u_init``."""
    echo = mask & (z >= min_range) & (z < max_range)

    def at(fov):
        mu = jax.lax.stop_gradient(_mu(fov / 2, xs, y, yaw, seg, n_rays, tau, table))
        use = echo & (mu < max_range)
        r = jnp.where(use, z - mu, jnp.nan)
        b = jnp.nanmedian(r)
        sd = 1.4826 * jnp.nanmedian(jnp.abs(r - b))
        b = jnp.where(jnp.isfinite(b), b, 0.0)
        sd = jnp.clip(jnp.where(jnp.isfinite(sd), sd, 0.05), 0.003, 1.0)
        h = fov / 2 / _HALF_MAX
        u = u_init.at[0].set(jnp.log(h) - jnp.log1p(-h)).at[1].set(jnp.log(sd)).at[2].set(0.0).at[3].set(b)
        return u, _nll_of_mu(unpack(u), mu, z, mask, min_range, max_range)  # the same mu, not cast again

    fovs = jnp.radians(jnp.asarray(_GRID_FOV_DEG, jnp.float32))
    us, nll = jax.lax.map(at, fovs)
    nll = jnp.where(jnp.isfinite(nll), nll, jnp.inf)
    return us[jnp.argmin(nll)]


def _nll_hessian(u, xs, y, yaw, z, mask, seg, min_range, max_range, n_rays, tau, table=None):
    """The Hessian ``(8, 8)`` of the summed NLL at ``u``: ``mu`` enters only through the
    half-angle, so its second-order Taylor expansion there (one nested forward pass) gives the
    same first and second derivatives as casting the rays under 8 x 8 directions."""
    h0 = unpack(u).fov / 2
    mu0, d1, d2 = _mu_taylor(h0, xs, y, yaw, seg, n_rays, tau, table)

    def nll_quadratic(v):
        m = unpack(v)
        dh = m.fov / 2 - h0
        return _nll_of_mu(m, mu0 + d1 * dh + 0.5 * d2 * jnp.square(dh), z, mask, min_range, max_range)

    hess = jax.hessian(nll_quadratic)(u)
    return 0.5 * (hess + hess.T)


#: the smallest curvature a preconditioned direction is given, relative to the largest
_PRECOND_FLOOR = 1.0e-4


def _preconditioner(hess):
    """``T`` ``(8, 8)`` with ``T^T |H| T = I`` (``|H|``: the eigenvalues' magnitudes, floored at
    :data:`_PRECOND_FLOOR` of the largest): BFGS in ``v`` (``u = start + T v``) starts from
    an identity that is the objective's own curvature at the start instead of the unit one
    (the bias's curvature, ``w_hit / sigma^2``, is ~1e4 times the mixture logits').  The
    identity where the Hessian is not finite."""
    lam, q = jnp.linalg.eigh(jnp.where(jnp.isfinite(hess), hess, 0.0))
    mag = jnp.abs(lam)
    mag = jnp.maximum(mag, _PRECOND_FLOOR * jnp.max(mag) + 1e-12)
    t = q * jax.lax.rsqrt(mag)[None, :]
    ok = jnp.all(jnp.isfinite(hess)) & jnp.all(jnp.isfinite(t)) & (jnp.max(jnp.abs(lam)) > 0)
    return jnp.where(ok, t, jnp.eye(hess.shape[0], dtype=hess.dtype))


#: BFGS in preconditioned coordinates (:func:`_preconditioner`); False: in ``u`` itself
PRECONDITION = True


def _fit_one(u0, xs, y, yaw, z, mask, seg, *, min_range, max_range, n_rays, tau, rtol, atol, max_steps,
             starts, table=None, precondition=True):
    n = jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)
    ridge_w = jnp.asarray([0, 0, 0, 0, 1, 1, 1, 1], jnp.float32) * _RIDGE
    hess_of = lambda u: _nll_hessian(u, xs, y, yaw, z, mask, seg, min_range, max_range, n_rays, tau, table)  # noqa: E731

    def objective(u, centre):
        nll = _nll_sum(u, xs, y, yaw, z, mask, seg, min_range, max_range, n_rays, tau, table) / n
        return nll + jnp.sum(ridge_w * jnp.square(u - centre))

    def solve(start, hess0):
        if precondition:
            t = _preconditioner(hess0 / n + jnp.diag(2 * ridge_w))
        else:
            t = jnp.eye(start.shape[0], dtype=start.dtype)
        fn = lambda v, c: objective(c + t @ v, c)  # noqa: E731
        # the step limit an array (one compiled fit for every --max-steps)
        sol = optx.minimise(fn, StepLimitedMinimiser(optx.BFGS(rtol=rtol, atol=atol), max_steps), jnp.zeros_like(start),
                            args=start, max_steps=None, throw=False)
        u = start + t @ sol.value
        return u, result_code(sol), jnp.asarray(sol.stats["num_steps"], jnp.int32), objective(u, start)

    cand = []
    if starts in ("init", "both"):
        cand.append(u0)
    if starts in ("grid", "both"):
        cand.append(_grid_start(u0, xs, y, yaw, z, mask, seg, min_range, max_range, n_rays, tau, table))
    cand = jnp.stack(cand)

    def solve_all(pts, hs):
        us, codes, steps, losses = jax.vmap(solve)(pts, hs)
        # keep the successful start of lowest objective (a failure only when every start failed)
        rank = jnp.where((codes == 0) & jnp.isfinite(losses), losses, jnp.inf)
        best = jnp.where(jnp.any(jnp.isfinite(rank)), jnp.argmin(rank),
                         jnp.argmin(jnp.where(jnp.isfinite(losses), losses, jnp.inf)))
        return jnp.broadcast_to(us[best], pts.shape), codes[best], jnp.sum(steps), losses[best]

    # The Hessian is needed twice, at the starts (the preconditioner) and at the optimum (the
    # standard errors): one traced copy in a 2-step scan, the solve under a cond on the step,
    # compiles in ~15 s less CPU than two copies.
    def stage(carry, k):
        pts = carry[0]
        hs = jax.vmap(hess_of)(pts)
        out = jax.lax.cond(k == 0, lambda c: solve_all(pts, hs), lambda c: c, carry)
        return out, hs[0]

    init = (cand, jnp.int32(0), jnp.int32(0), jnp.float32(0))
    (pts, code, steps, loss), hs = jax.lax.scan(stage, init, jnp.arange(2))
    u, hess = pts[0], hs[1]
    cov_u = safe_inverse(hess)
    # physical parameters and the Jacobian of the (non-diagonal) map u -> physical, for the delta method
    phys = lambda v: as_vector(unpack(v))  # noqa: E731
    jac = jax.jacfwd(phys)(u)  # (9, 8)
    var = jnp.einsum("ij,jk,ik->i", jac, jnp.where(jnp.isfinite(cov_u), cov_u, 0.0), jac)
    bad = jnp.einsum("ij,j->i", jnp.abs(jac), (~jnp.isfinite(jnp.diagonal(cov_u))).astype(jnp.float32)) > 0
    se = jnp.where(bad | (var < 0), jnp.nan, jnp.sqrt(jnp.maximum(var, 0.0)))
    return phys(u), se, code, steps, loss, jnp.sum(mask).astype(jnp.int32)


@eqx.filter_jit
def _fit_batch(u0, data: RangeData, seg: Segments, n_rays: int, tau: float, rtol: float, atol: float,
               max_steps: int, starts: str, first=None, step: float = 0.0, nbr=None, loop: str = "map",
               precondition: bool = True):
    if first is None:
        fn = lambda u, x, y, yaw, z, mk: _fit_one(  # noqa: E731
            u, x, y, yaw, z, mk, seg, min_range=data.min_range, max_range=data.max_range, n_rays=n_rays, tau=tau,
            rtol=rtol, atol=atol, max_steps=max_steps, starts=starts, precondition=precondition)
        return _over_sensors(loop, fn, u0, data.x, data.y, data.yaw, data.range, data.mask)
    fn = lambda u, x, y, yaw, z, mk, fs: _fit_one(  # noqa: E731
        u, x, y, yaw, z, mk, seg, min_range=data.min_range, max_range=data.max_range, n_rays=n_rays, tau=tau,
        rtol=rtol, atol=atol, max_steps=max_steps, starts=starts, table=(fs, step, nbr),
        precondition=precondition)
    return _over_sensors(loop, fn, u0, data.x, data.y, data.yaw, data.range, data.mask, first)


#: "map": one sensor's fit after another (each BFGS stops at its own step count); "vmap": all at once
SENSOR_LOOP = "map"


def _over_sensors(loop, fn, *args):
    # under vmap every sensor's BFGS runs as many steps as the slowest one's (the batched while
    # loop only masks the converged ones): 20-25 % more evaluations on the 8-sonar logs
    if loop == "vmap":
        return jax.vmap(fn)(*args)
    return jax.lax.map(lambda a: fn(*a), args)


def fit_range_model(data: RangeData, segments: Segments, *, init: BeamMixture | None = None,
                    n_rays: int = 15, tau: float = 0.002, rtol: float = 1e-3, atol: float = 1e-3,
                    max_steps: int = 200, starts: str | None = None, table_step_deg: float | None = None,
                    table: RayTable | None = None) -> FitResult:
    """Fit the beam mixture of every sensor of ``data`` by maximum likelihood (BFGS, ``vmap``).

    Args:
        data: readings by sensor (:func:`range_data`), poses known (the map frame).
        segments: the known map (:func:`segments_from_world`, :func:`segments_from_occupancy`).
        init: starting point (scalar fields, or ``(S,)`` per sensor); default
            :func:`beam_mixture` ``()`` (30 deg, 5 cm).
        starts: ``"init"`` (BFGS from ``init`` only), ``"grid"`` (from a data-driven start: a
            coarse grid of opening angles with the robust bias and noise of each, the best by
            likelihood) or ``"both"`` (both starts, the successful one of lower objective
            kept); default ``"grid"`` without ``init`` and ``"both"`` with one.
        n_rays: rays per cone in the expected range (static).
        tau: soft-min temperature (m).
        rtol, atol: BFGS tolerances on the preconditioned vector (units in which the mean NLL's
            curvature at the start is 1, so a standard error is about ``1 / sqrt(n)`` for ``n``
            readings: ``1e-3`` is 0.07 of one at 4,800) and on the mean NLL.
        max_steps: BFGS step limit; reaching it is reported as a result code.
        table: a :class:`RayTable` already cast for ``data`` (:func:`ray_table_of`), used instead of
            casting one for ``table_step_deg``.
        table_step_deg: None searches every segment for every ray at every step; a bearing step
            (deg) casts a :class:`RayTable` per reading once and looks the first surfaces up in it
            (:func:`expected_range_table`): for maps of many segments (an occupancy map's cell
            edges) each step then costs ``N x K`` instead of ``N x K x M``.

    Returns:
        A :class:`FitResult` (``steps`` summed over the starts) with ``(S, 9)`` parameters in :data:`PARAM_NAMES` order (``fov`` in
        rad, ``sigma`` and ``bias`` in m), standard errors from the inverse Hessian of the
        summed negative log-likelihood, and per-sensor result codes.  Never raises for a fit
        that fails: see :attr:`FitResult.result`.

    Raises:
        ValueError: for a bad argument (before any fit runs).
    """
    if not isinstance(data, RangeData):
        raise ValueError(f"data must be a RangeData, got {type(data).__name__}")
    if not isinstance(segments, Segments):
        raise ValueError(f"segments must be Segments, got {type(segments).__name__}")
    if isinstance(n_rays, bool) or not isinstance(n_rays, int) or n_rays < 1:
        raise ValueError(f"n_rays must be a positive int, got {n_rays!r}")
    if not (float(tau) >= 0 and math.isfinite(float(tau))):
        raise ValueError(f"tau must be >= 0, got {tau!r}")
    if starts is None:
        starts = "grid" if init is None else "both"
    if starts not in ("init", "grid", "both"):
        raise ValueError(f"starts must be 'init', 'grid' or 'both', got {starts!r}")
    init = beam_mixture() if init is None else init
    u0 = jnp.broadcast_to(pack(init), (data.n_sensors, 8)).astype(jnp.float32)
    if not bool(jnp.all(jnp.isfinite(u0))):
        raise ValueError("init must hold finite parameters with fov in (0, pi) and positive sigma, scale, weights")
    if table is not None:
        if not isinstance(table, RayTable) or tuple(table.first.shape[:1]) != (int(np.prod(data.range.shape)),):
            raise ValueError(f"table must be the RayTable of data's {int(np.prod(data.range.shape))} padded readings "
                             f"(ray_table_of(data, segments)), got {type(table).__name__}")
    elif table_step_deg is not None:
        if not (float(table_step_deg) > 0 and math.isfinite(float(table_step_deg))):
            raise ValueError(f"table_step_deg must be > 0, got {table_step_deg!r}")
        table = ray_table_of(data, segments, step_deg=float(table_step_deg))
    first, step, nbr = None, 0.0, None
    if table is not None:
        s_, n_ = data.range.shape
        first, step = table.first.reshape(s_, n_, -1), table.step
        segments, nbr = _padded_segments(segments, segment_neighbours(segments))
    p, se, code, steps, loss, n = _fit_batch(u0, data, segments, int(n_rays), float(tau), float(rtol),
                                             float(atol), step_limit(max_steps), starts, first, step, nbr, SENSOR_LOOP,
                                             bool(PRECONDITION))
    return FitResult(names=PARAM_NAMES, units=PARAM_UNITS, params=p, stderr=se, result=code, steps=steps,
                     loss=loss, n=n)


__all__ = ["PARAM_NAMES", "Segments", "segments_from_world", "segments_from_occupancy", "RangeData",
           "range_data", "range_data_from_simlog", "BeamMixture", "beam_mixture", "pack", "unpack",
           "expected_range", "log_likelihood", "fit_range_model", "RayTable", "ray_table", "expected_range_table",
           "TABLE_STEP_DEG", "segment_neighbours", "ray_table_of"]

