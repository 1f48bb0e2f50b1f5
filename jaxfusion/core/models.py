"""Inverse sensor models p(m | z): the occupancy probability of a cell given one reading.

Every model is an ``equinox.Module`` whose parameters are array fields, so the same object
maps (``prob``) and is differentiated by calibration.  A model sees a rasterised cell through
its range ``r`` (m), its squared normalised bearing ``a2 = (theta / half_angle) ** 2`` (for
an elliptical beam ``(theta_h / half_h) ** 2 + (theta_v / half_v) ** 2``), the bearing ``theta``
(rad), the reading ``R`` (m), the beam's confidence in [0, 1] and the grid resolution (m).
It also says how wide the marking band around ``R`` is (:meth:`band`), which the rasteriser
uses to split cells into marking and clearing.

Probabilities leave every model inside ``[p_min, p_max]`` (a parameter, default
``[0.02, 0.98]``) so that log-odds are always finite.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxfusion import _validate as V


def _f32(v):
    return jnp.asarray(v, jnp.float32)


class SensorModel(eqx.Module):
    """Interface: ``prob(r, a2, theta, R, confidence, marking, resolution)`` and ``band(R, resolution)``."""

    def band(self, R, resolution):  # pragma: no cover - interface
        raise NotImplementedError

    def max_band(self, max_range: float, resolution: float) -> float:
        """Largest band over ``R <= max_range`` (host float), for sizing windows; of a
        per-sensor model (leaves stacked ``(S,)``), the largest over its sensors."""
        n = n_stacked(self)
        R = jnp.full((n,) if n else (), max_range, jnp.float32)
        return float(np.max(np.asarray(self.band(R, resolution))))

    def prob(self, r, a2, theta, R, confidence, marking, resolution):  # pragma: no cover
        raise NotImplementedError


class ForouherGaussian(SensorModel):
    """The project's two-Gaussian inverse model of the SRF08, after Forouher et al.'s Fig. 3.

    The paper shows its SRF08 model only as a picture (Fig. 3: "two multidimensional Gaussian
    distributions, one for the marking and one for the clearing area") and gives no formula
    and no numbers.  The form below and its seven numbers (``amp_occ``, ``amp_free``,
    ``sigma_r``, ``sigma_theta``, ``sigma_theta_free``, ``free_scale``, ``band_sigmas``; and
    the output limits ``p_min``, ``p_max``) are the project's:

    * marking cells: ``p = 0.5 + c * amp_occ * exp(-(r - R)^2 / (2 sigma_r^2)) * exp(-theta^2 / (2 sigma_theta^2))``
    * clearing cells: ``p = 0.5 - c * amp_free * exp(-r^2 / (2 (free_scale R)^2)) * exp(-theta^2 / (2 sigma_theta_free^2))``

    then clipped to ``[p_min, p_max]``, with ``c`` the beam's confidence in ``[0, 1]`` (1 for a
    plain reading), so a low-confidence reading moves the cells less far from 0.5.  The
    clearing Gaussian is centred on the sensor and spreads with the reading, so free space is
    surest near the sensor and on the axis and fades toward the echo and the cone's edge.  The
    band is ``band_sigmas * sigma_r``.  The defaults were chosen for a 35 degree cone.

    Attributes:
        amp_occ, amp_free: peak deviation from 0.5 (both in (0, 0.5)).
        sigma_r: radial width of the marking Gaussian (m).
        sigma_theta, sigma_theta_free: angular widths (rad).
        free_scale: clearing Gaussian width as a fraction of ``R``.
        band_sigmas: marking band half-width in units of ``sigma_r``.
        p_min, p_max: output limits.
    """

    amp_occ: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.35), converter=_f32)
    amp_free: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.3), converter=_f32)
    sigma_r: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.04), converter=_f32)
    sigma_theta: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.2), converter=_f32)
    sigma_theta_free: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.25), converter=_f32)
    free_scale: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.8), converter=_f32)
    band_sigmas: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(2.0), converter=_f32)
    p_min: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.02), converter=_f32)
    p_max: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.98), converter=_f32)

    def band(self, R, resolution):
        return jnp.broadcast_to(self.band_sigmas * self.sigma_r, jnp.shape(R))

    def prob(self, r, a2, theta, R, confidence, marking, resolution):
        # one exp per cell: the product of the radial and angular Gaussians is the exp of the
        # sum of their exponents, and each cell needs only its own class's bump (4x fewer
        # exps than evaluating both bumps and both factors; the per-cell exp dominated the update)
        width = jnp.maximum(self.free_scale * R, 1e-3)
        k_r = jnp.where(marking, 0.5 / jnp.square(self.sigma_r), 0.5 / jnp.square(width))
        k_t = jnp.where(marking, 0.5 / jnp.square(self.sigma_theta), 0.5 / jnp.square(self.sigma_theta_free))
        dr = jnp.where(marking, r - R, r)
        amp = jnp.where(marking, self.amp_occ, -self.amp_free)
        p = 0.5 + amp * jnp.exp(-(k_r * jnp.square(dr) + k_t * jnp.square(theta))) * confidence
        return jnp.clip(p, self.p_min, self.p_max)


class Nav2RangeModel(SensorModel):
    """ROS range_sensor_layer / Nav2 ``RangeSensorLayer::sensor_model``, term for term.

    With ``alpha = fov / 2``, ``gamma(theta) = 1 - (theta / alpha)^2`` (0 outside the cone),
    ``delta(phi) = 1 - (1 + tanh(2 (phi - phi_v))) / 2``, ``lambda = delta * gamma`` and
    ``dr = resolution * R`` (the C++ really multiplies the resolution by the range):

    * ``phi < R - 2 dr``:  ``0.5 (1 - lambda)``
    * ``phi < R - dr``:    ``0.5 lambda ((phi - (R - 2 dr)) / dr)^2 + 0.5 (1 - lambda)``
    * ``phi < R + dr``:    ``lambda ((1 - 0.5 J^2) - 0.5) + 0.5`` with ``J = (R - phi) / dr``
    * else ``0.5``.

    ``phi`` is the cell's distance from the sensor (``r`` here) and the marking band is ``dr``.

    Attributes:
        phi_v: range (m) at which the evidence has halved (Nav2's ``phi``, default 1.2).
        p_min, p_max: output limits (default wide open, 1e-4 / 1 - 1e-4, for exactness).
    """

    phi_v: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(1.2), converter=_f32)
    p_min: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(1e-4), converter=_f32)
    p_max: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(1 - 1e-4), converter=_f32)

    def band(self, R, resolution):
        return jnp.asarray(resolution, jnp.result_type(R)) * R

    def prob(self, r, a2, theta, R, confidence, marking, resolution):
        gamma = jnp.where(a2 <= 1.0, 1.0 - a2, 0.0)
        delta = 1.0 - (1.0 + jnp.tanh(2.0 * (r - self.phi_v))) / 2.0
        lam = delta * gamma
        dr = jnp.maximum(jnp.asarray(resolution, jnp.result_type(R)) * R, 1e-6)
        J = (R - r) / dr
        p = jnp.where(r < R - 2 * dr, 0.5 * (1 - lam),
                      jnp.where(r < R - dr, 0.5 * lam * jnp.square((r - (R - 2 * dr)) / dr) + 0.5 * (1 - lam),
                                jnp.where(r < R + dr, lam * ((1 - 0.5 * jnp.square(J)) - 0.5) + 0.5, 0.5)))
        p = 0.5 + (p - 0.5) * confidence
        return jnp.clip(p, self.p_min, self.p_max)


class LeeSonarModel(SensorModel):
    """Lee et al.'s underwater pencil-beam model, equations (9)-(10).

    * ``p_occ(r) = 1 - ((r - R) / (sqrt(2) eps))^2`` on ``R - eps <= r <= R + eps`` (from 1 on
      the echo down to 0.5 at the band's edges);
    * ``p_emp(r) = r^2 / (2 R_min^2)`` on ``0 <= r < R_min = R - eps`` (0 at the sensor, rising
      to 0.5 at the band);
    * ``p(theta) = 1 - (theta / W)^2`` (here ``1 - a2``: 1 on the axis, 0 at the edge; for the
      elliptical 1.8 x 20 degree beam ``a2`` sums both normalised bearings).

    Equation (9) is garbled in the extracted text (``p_occ = p_occ p ...``).  Our reading,
    the one that keeps ``p`` a probability and makes weak evidence neutral:

        ``p = 0.5 + (p_r(r) - 0.5) * p(theta) * p_confidence``

    with ``p_r = p_occ`` in the band and ``p_emp`` in front of it, so a cell on the beam's
    edge, or a reading whose echo evidence is weak (``p_confidence`` -> 0), pulls ``p`` toward
    0.5 (no information) instead of toward "free".

    Attributes:
        eps: half-width of the occupied band (m).
        p_min, p_max: output limits, keeping log-odds finite (``p_emp(0) = 0``).
    """

    eps: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.15), converter=_f32)
    p_min: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.05), converter=_f32)
    p_max: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.95), converter=_f32)

    def band(self, R, resolution):
        return jnp.broadcast_to(self.eps, jnp.shape(R))

    def prob(self, r, a2, theta, R, confidence, marking, resolution):
        p_occ = 1.0 - jnp.square((r - R) / (jnp.sqrt(2.0) * self.eps))
        rmin = jnp.maximum(R - self.eps, 1e-3)
        p_emp = jnp.minimum(jnp.square(r) / (2.0 * jnp.square(rmin)), 0.5)
        p_ang = jnp.clip(1.0 - a2, 0.0, 1.0)
        p_r = jnp.where(marking, jnp.clip(p_occ, 0.5, 1.0), p_emp)
        p = 0.5 + (p_r - 0.5) * p_ang * confidence
        return jnp.clip(p, self.p_min, self.p_max)


class TextbookModel(SensorModel):
    """The inverse range-sensor model of Probabilistic Robotics, table 9.2.

    Inside the beam (``|theta| <= beta / 2``, i.e. ``a2 <= 1`` with the cone's half angle as
    ``beta / 2``): ``p_occ`` within ``alpha / 2`` of ``R`` and ``p_free`` in front of it; the
    prior elsewhere.  ``alpha`` is the obstacle thickness (m).

    Attributes:
        p_occ, p_free: probabilities (``l_occ``, ``l_free`` as log-odds of these).
        alpha: obstacle thickness (m); the band is ``alpha / 2``.
    """

    p_occ: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.7), converter=_f32)
    p_free: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.35), converter=_f32)
    alpha: Float[Array, ""] = eqx.field(default_factory=lambda: _f32(0.1), converter=_f32)

    def band(self, R, resolution):
        return jnp.broadcast_to(self.alpha / 2.0, jnp.shape(R))

    def prob(self, r, a2, theta, R, confidence, marking, resolution):
        p = jnp.where(marking, self.p_occ, self.p_free)
        return 0.5 + (p - 0.5) * confidence


def n_stacked(model: SensorModel) -> int:
    """``S`` for a per-sensor model (every array leaf stacked ``(S,)``), 0 for a plain one.

    Raises:
        ValueError: for leaves of mixed shapes (some stacked, some not, or different ``S``).
    """
    import jax

    shapes = {tuple(np.shape(a)) for a in jax.tree_util.tree_leaves(model)}
    if shapes <= {()}:
        return 0
    if len(shapes) != 1 or len(next(iter(shapes))) != 1:
        raise ValueError(f"{type(model).__name__}: a per-sensor model has every parameter of shape (S,), got "
                         f"shapes {sorted(shapes)}")
    return int(next(iter(shapes))[0])


def check_model(model: SensorModel) -> SensorModel:
    """Validate a model's parameters at the boundary (concrete values only); a per-sensor
    model (leaves stacked ``(S,)``) is checked sensor by sensor.

    Raises:
        ValueError: naming the parameter, for a probability outside (0, 1), a non-positive
            width, or ``p_min >= p_max``.
    """
    n = n_stacked(model) if all(V.is_concrete(a) for a in _leaves(model)) else 0
    if n:
        import jax

        for i in range(n):
            try:
                check_model(jax.tree_util.tree_map(lambda a: a[i], model))
            except ValueError as e:
                raise ValueError(f"sensor {i}: {e}") from None
        return model

    def val(name):
        v = getattr(model, name)
        return float(np.asarray(v)) if V.is_concrete(v) else None

    name = type(model).__name__
    for f in ("p_occ", "p_free", "p_min", "p_max"):
        if hasattr(model, f) and val(f) is not None:
            V.probability(f"{name}.{f}", val(f))
    for f in ("sigma_r", "sigma_theta", "sigma_theta_free", "free_scale", "band_sigmas", "eps",
              "alpha", "phi_v"):
        if hasattr(model, f) and val(f) is not None:
            V.positive(f"{name}.{f}", val(f))
    for f in ("amp_occ", "amp_free"):
        if hasattr(model, f) and val(f) is not None and not (0.0 < val(f) < 0.5):
            raise ValueError(f"{name}.{f} must lie in (0, 0.5), got {val(f)}")
    if hasattr(model, "p_min") and val("p_min") is not None and val("p_min") >= val("p_max"):
        raise ValueError(f"{name}.p_min must be < p_max, got {val('p_min')} >= {val('p_max')}")
    return model


def _leaves(model):
    import jax

    return jax.tree_util.tree_leaves(model)


__all__ = ["n_stacked", "SensorModel", "ForouherGaussian", "Nav2RangeModel", "LeeSonarModel", "TextbookModel",
           "check_model"]
