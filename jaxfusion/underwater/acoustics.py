"""Sonar confidence physics: absorption, reflection by bottom material, echo evidence.

After Lee, Kim & Tokuta, "Development of Advanced Sonar Sensor Model for Underwater Terrain
Mapping based on Occupancy Grids", section "Reliability of Sensor Data".  The paper
scores each ping by how much echo energy came back compared with what physics predicts:

.. math::

    p_\\text{confidence} = \\frac{I_\\text{evidence}}{I_\\text{acoustic}}, \\qquad
    I_\\text{evidence} = \\sum_{r_i \\in [R-\\alpha,\\, R+\\beta]} ES_i, \\qquad
    I_\\text{acoustic} = C \\times 10^{-2 a R / 10} \\times p

with :math:`ES_i` the echo-strength samples of the profile, :math:`R` the detected range (m),
:math:`C` the reflection coefficient of the bottom material (Table 2), :math:`a` the one-way
absorption in dB/m and :math:`p` a calibration constant (the "source level scale").

Our reading of the garbled equations (14)-(16):

* The text gives 0.2 dB/m at 675 kHz and 0.6 dB/m at 1000 kHz.  Eq. (14) prints the one-way
  intensity factors :math:`10^{-0.02 r}` and :math:`10^{-0.06 r}` (i.e. ``10^(-a r / 10)``);
  eq. (13) applies absorption twice (down to the bottom, reflection, back up), and eq. (15)
  accordingly prints the *two-way* product :math:`C \\times 10^{-0.04 r}` at 675 kHz and
  :math:`C \\times 10^{-0.12 r}` at 1000 kHz.
* Eq. (16) then prints :math:`10^{-0.01 r}` at 675 kHz, which matches neither (14) nor (15).
  We take it for a typesetting error and use the two-way :math:`10^{-0.04 r}`, consistent with
  (13)-(15).  :meth:`AbsorptionModel.two_way_factor` is exactly ``10 ** (-2 * a * r / 10)``.
* Eq. (12) prints the window as :math:`R \\pm \\alpha`; eq. (16) as :math:`[R-\\alpha, R+\\beta]`.
  We keep the asymmetric window (``alpha_m`` before, ``beta_m`` after the detection).
* The ratio is a probability, so it is clipped to ``[0, 1]``; ``p`` absorbs the unknown source
  level, receiver gain and the units of the echo samples.
* Table 2 lists :math:`C = -1` for air (a pressure-release surface inverts the phase); the
  expected *intensity* scale uses :math:`|C|`.

Everything here is a pure function of arrays, differentiable and usable under ``jit``/``vmap``
(``jnp`` only, branch-free, NaN-free).  Absorption models are :class:`equinox.Module` objects,
so a calibration can swap the constant model of the paper for :class:`FrancoisGarrison` or
differentiate through its parameters.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxfusion import _validate as V

# ---------------------------------------------------------------------------------------------
# Absorption
# ---------------------------------------------------------------------------------------------

#: The paper's constant absorption (one-way, dB/m) by driving frequency (Hz), citing its ref. [16].
PAPER_ABSORPTION_DB_PER_M: dict[float, float] = {675e3: 0.2, 1000e3: 0.6}


def _f32(x) -> Array:
    return jnp.asarray(x, jnp.float32)


def _check_params(**params) -> None:
    """Raise ``ValueError`` naming the first non-finite concrete parameter (tracers pass)."""
    for name, value in params.items():
        if V.is_concrete(value):
            V.array(name, value, finite=True)


class AbsorptionModel(eqx.Module):
    """Interface of an absorption model: a one-way absorption coefficient in dB/m.

    Subclasses implement :meth:`db_per_m`; :meth:`two_way_factor` and :meth:`one_way_factor`
    follow from it.  All methods are jittable and differentiable in the module's array fields.
    """

    def db_per_m(self) -> Float[Array, "..."]:
        """One-way absorption coefficient (dB/m), broadcast over the model's parameters."""
        raise NotImplementedError

    def one_way_factor(self, range_m: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """Intensity factor ``10 ** (-a r / 10)`` after one pass over ``range_m`` metres."""
        return jnp.power(jnp.float32(10.0), -self.db_per_m() * _f32(range_m) / 10.0)

    def two_way_factor(self, range_m: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """Intensity factor ``10 ** (-2 a r / 10)`` for the round trip to a target at ``range_m``.

        With the paper's 0.2 dB/m at 675 kHz this is ``10 ** (-0.04 r)``, eq. (15).

        Args:
            range_m: one-way range to the target (m), any shape broadcastable with the model.
        """
        return jnp.power(jnp.float32(10.0), -2.0 * self.db_per_m() * _f32(range_m) / 10.0)


class ConstantAbsorption(AbsorptionModel):
    """A frequency-independent absorption coefficient, as in the paper.

    Attributes:
        alpha_db_per_m: float32 array, one-way absorption (dB/m), >= 0.
    """

    alpha_db_per_m: Float[Array, "..."]

    def __init__(self, db_per_m):
        """Args:
            db_per_m: one-way absorption coefficient in dB/m (scalar or array), finite, >= 0.

        Raises:
            ValueError: naming ``db_per_m`` if it is negative, non-finite or not numeric.
        """
        if V.is_concrete(db_per_m):
            a = V.array("db_per_m", db_per_m, finite=True)
            if np.any(a < 0):
                raise ValueError(f"db_per_m must be >= 0, got {a.ravel()[a.ravel() < 0][0]!r}")
        self.alpha_db_per_m = _f32(db_per_m)

    def db_per_m(self) -> Float[Array, "..."]:
        return self.alpha_db_per_m


def paper_absorption(frequency_hz: float) -> ConstantAbsorption:
    """The paper's constant model: 0.2 dB/m at 675 kHz, 0.6 dB/m at 1000 kHz.

    Raises:
        ValueError: naming ``frequency_hz`` for any other frequency.
    """
    f = V.positive("frequency_hz", frequency_hz)
    for key, a in PAPER_ABSORPTION_DB_PER_M.items():
        if math.isclose(f, key, rel_tol=1e-6):
            return ConstantAbsorption(a)
    raise ValueError(f"frequency_hz must be 675e3 or 1000e3 for the paper's constant absorption, "
                     f"got {frequency_hz!r}; use FrancoisGarrison for other frequencies")


class FrancoisGarrison(AbsorptionModel):
    """Seawater absorption after Francois & Garrison (1982), boric acid + MgSO4 + pure water.

    R. E. Francois and G. R. Garrison, "Sound absorption based on ocean measurements",
    J. Acoust. Soc. Am. 72(3) 896-907 (Part I) and 72(6) 1879-1890 (Part II).  With ``f`` in kHz,
    ``T`` in deg C, ``S`` in ppt, ``D`` in m and ``c = 1412 + 3.21 T + 1.19 S + 0.0167 D`` (m/s):

    * boric acid: ``A1 = 8.86 / c * 10**(0.78 pH - 5)``, ``P1 = 1``,
      ``f1 = 2.8 sqrt(S / 35) 10**(4 - 1245 / (T + 273))``;
    * MgSO4: ``A2 = 21.44 S / c (1 + 0.025 T)``, ``P2 = 1 - 1.37e-4 D + 6.2e-9 D**2``,
      ``f2 = 8.17 10**(8 - 1990 / (T + 273)) / (1 + 0.0018 (S - 35))``;
    * pure water: ``A3 = 4.937e-4 - 2.59e-5 T + 9.11e-7 T**2 - 1.50e-8 T**3`` for ``T <= 20``,
      ``3.964e-4 - 1.146e-5 T + 1.45e-7 T**2 - 6.5e-10 T**3`` above,
      ``P3 = 1 - 3.83e-5 D + 4.9e-10 D**2``;

    ``alpha = A1 P1 f1 f**2 / (f1**2 + f**2) + A2 P2 f2 f**2 / (f2**2 + f**2) + A3 P3 f**2``
    in dB/km.  Stated validity: 200 Hz - 1 MHz, -2 to 22 deg C, 30-35 ppt, depth < 3.5 km (5 %).
    For fresh water use ``salinity_ppt=0`` (only the pure-water term remains, plus a boric-acid
    term scaled by ``sqrt(S)`` in ``f1`` that vanishes with ``S``).

    Attributes (float32 arrays, broadcast against each other):
        frequency_hz: acoustic frequency (Hz).
        temperature_c: water temperature (deg C).
        salinity_ppt: salinity (parts per thousand).
        depth_m: depth of the water (m), for the pressure terms.
        ph: acidity (pH).
    """

    frequency_hz: Float[Array, "..."]
    temperature_c: Float[Array, "..."]
    salinity_ppt: Float[Array, "..."]
    depth_m: Float[Array, "..."]
    ph: Float[Array, "..."]

    def __init__(self, frequency_hz, temperature_c=10.0, salinity_ppt=35.0, depth_m=0.0, ph=8.0):
        """Raises:
            ValueError: naming the argument for a non-finite value, a non-positive frequency,
                a negative salinity or a negative depth.
        """
        _check_params(frequency_hz=frequency_hz, temperature_c=temperature_c,
                      salinity_ppt=salinity_ppt, depth_m=depth_m, ph=ph)
        for name, value, bad, what in (("frequency_hz", frequency_hz, lambda a: a <= 0, "> 0"),
                                       ("salinity_ppt", salinity_ppt, lambda a: a < 0, ">= 0"),
                                       ("depth_m", depth_m, lambda a: a < 0, ">= 0")):
            if V.is_concrete(value) and np.any(bad(np.asarray(value, np.float64))):
                raise ValueError(f"{name} must be {what}, got {value!r}")
        self.frequency_hz = _f32(frequency_hz)
        self.temperature_c = _f32(temperature_c)
        self.salinity_ppt = _f32(salinity_ppt)
        self.depth_m = _f32(depth_m)
        self.ph = _f32(ph)

    def components_db_per_km(self) -> tuple[Array, Array, Array]:
        """The boric-acid, MgSO4 and pure-water terms (dB/km), in that order."""
        f = self.frequency_hz / 1000.0  # kHz
        t, s, d, ph = self.temperature_c, self.salinity_ppt, self.depth_m, self.ph
        tk = t + 273.0
        c = 1412.0 + 3.21 * t + 1.19 * s + 0.0167 * d
        ten = jnp.float32(10.0)
        f2sq = f * f
        # boric acid
        a1 = 8.86 / c * jnp.power(ten, 0.78 * ph - 5.0)
        f1 = 2.8 * jnp.sqrt(s / 35.0) * jnp.power(ten, 4.0 - 1245.0 / tk)
        boric = a1 * f1 * f2sq / (f1 * f1 + f2sq)
        # magnesium sulphate
        a2 = 21.44 * s / c * (1.0 + 0.025 * t)
        p2 = 1.0 - 1.37e-4 * d + 6.2e-9 * d * d
        fm = 8.17 * jnp.power(ten, 8.0 - 1990.0 / tk) / (1.0 + 0.0018 * (s - 35.0))
        mgso4 = a2 * p2 * fm * f2sq / (fm * fm + f2sq)
        # pure water
        a3_cold = 4.937e-4 - 2.59e-5 * t + 9.11e-7 * t * t - 1.50e-8 * t * t * t
        a3_warm = 3.964e-4 - 1.146e-5 * t + 1.45e-7 * t * t - 6.5e-10 * t * t * t
        a3 = jnp.where(t <= 20.0, a3_cold, a3_warm)
        p3 = 1.0 - 3.83e-5 * d + 4.9e-10 * d * d
        water = a3 * p3 * f2sq
        return boric, mgso4, water

    def db_per_km(self) -> Float[Array, "..."]:
        """Total one-way absorption (dB/km), the unit of the original formula."""
        b, m, w = self.components_db_per_km()
        return b + m + w

    def db_per_m(self) -> Float[Array, "..."]:
        """Total one-way absorption (dB/m)."""
        return self.db_per_km() / 1000.0


# ---------------------------------------------------------------------------------------------
# Reflection
# ---------------------------------------------------------------------------------------------

class Material(NamedTuple):
    """One row of the paper's Table 2.

    Attributes:
        name: material.
        impedance_rayl: characteristic acoustic impedance (MKS rayl = kg m^-2 s^-1 = Pa s/m).
        c: reflection coefficient C as printed in the paper.
    """

    name: str
    impedance_rayl: float
    c: float


#: Table 2 of the paper, "Reflection Coefficient, C", all 14 rows as printed.
#:
#: Which medium the paper took the coefficients against (see :func:`reflection_coefficient`):
#: *salt water*, 1.54 MRayl, not fresh water.  Against salt water, ``(z - z_salt) / (z + z_salt)``
#: reproduces 13 rows to within 0.01: Air (-0.9995, printed -1), Salt water (0), Wet fish flesh
#: (0.019, printed 0.02), Wet fish bone (0.238, 0.24), Rubber (0.081, 0.08), Granite (0.824,
#: 0.82), Quartz (0.817, printed 0.81: truncated, not rounded), Clay (0.667, 0.67), Sandstone
#: (0.667, printed 0.66 for the *same* impedance as clay: truncated), Concrete (0.677, 0.68),
#: Steel (0.937, 0.94), Brass (0.926, printed 0.92: truncated), Aluminium (0.834, 0.83).
#: The Fresh water row (printed 0.04) matches neither medium: against salt water it is -0.020,
#: against itself 0.  Against fresh water (1.48 MRayl) the low-impedance rows move by up to
#: 0.02 (flesh 0.039, bone 0.256, rubber 0.100), so the table is not a fresh-water table.
REFLECTION_TABLE: tuple[Material, ...] = (
    Material("Air", 415.0, -1.0),
    Material("Fresh water", 1_480_000.0, 0.04),
    Material("Salt water", 1_540_000.0, 0.0),
    Material("Wet fish flesh", 1_600_000.0, 0.02),
    Material("Wet fish bone", 2_500_000.0, 0.24),
    Material("Rubber", 1_810_000.0, 0.08),
    Material("Granite", 16_000_000.0, 0.82),
    Material("Quartz", 15_300_000.0, 0.81),
    Material("Clay", 7_700_000.0, 0.67),
    Material("Sandstone", 7_700_000.0, 0.66),
    Material("Concrete", 8_000_000.0, 0.68),
    Material("Steel", 47_000_000.0, 0.94),
    Material("Brass", 40_000_000.0, 0.92),
    Material("Aluminium", 17_000_000.0, 0.83),
)

#: Impedance of fresh water (rayl), Table 2.
FRESH_WATER_IMPEDANCE: float = 1_480_000.0
#: Impedance of salt water (rayl), Table 2; the medium the printed coefficients were taken against.
SALT_WATER_IMPEDANCE: float = 1_540_000.0


def reflection_coefficient(z_material: Float[ArrayLike, "..."],
                           z_medium: Float[ArrayLike, "..."] = FRESH_WATER_IMPEDANCE
                           ) -> Float[Array, "..."]:
    """Normal-incidence pressure reflection coefficient ``(z2 - z1) / (z2 + z1)``.

    Args:
        z_material: impedance of the reflecting material ``z2`` (rayl), > 0.
        z_medium: impedance of the water the wave travels in ``z1`` (rayl), > 0; fresh water by
            default (a lake).  Pass :data:`SALT_WATER_IMPEDANCE` to reproduce Table 2.

    Returns:
        float32 coefficient in ``(-1, 1)``, negative for a softer material (phase inversion).

    Raises:
        ValueError: naming the argument for a concrete non-positive or non-finite impedance.
    """
    for name, z in (("z_material", z_material), ("z_medium", z_medium)):
        if V.is_concrete(z):
            a = V.array(name, z, finite=True)
            if np.any(a <= 0):
                raise ValueError(f"{name} must be > 0 (rayl), got {a.ravel()[a.ravel() <= 0][0]!r}")
    z2, z1 = _f32(z_material), _f32(z_medium)
    return (z2 - z1) / (z2 + z1)


def material(name: str) -> Material:
    """Look up a row of :data:`REFLECTION_TABLE` by name (case-insensitive).

    Raises:
        ValueError: naming ``name`` and listing the known materials.
    """
    for row in REFLECTION_TABLE:
        if row.name.lower() == str(name).strip().lower():
            return row
    known = ", ".join(r.name for r in REFLECTION_TABLE)
    raise ValueError(f"name must be one of the Table 2 materials ({known}), got {name!r}")


# ---------------------------------------------------------------------------------------------
# Echo evidence and confidence
# ---------------------------------------------------------------------------------------------

def sample_ranges(n_samples: int, spacing_m, start_m=0.0) -> Float[Array, " N"]:
    """Range (m) of each profile sample: ``start_m + i * spacing_m`` for ``i < n_samples``."""
    return _f32(start_m) + jnp.arange(n_samples, dtype=jnp.float32) * _f32(spacing_m)


def echo_evidence(profile: Float[ArrayLike, "... N"], range_m: Float[ArrayLike, "..."], *,
                  spacing_m, alpha_m, beta_m, start_m=0.0
                  ) -> tuple[Float[Array, "..."], Bool[Array, "..."]]:
    """``I_evidence``: sum of echo-strength samples over ``[R - alpha, R + beta]``, eq. (12).

    Sample ``i`` of a profile lies at range ``start_m + i * spacing_m``.  The profile length
    ``N`` is static; every other argument may be traced.  Negative and non-finite samples
    count as zero echo.  Works on one ping (``profile (N,)``, ``range_m ()``) or a batch with
    leading axes, and under ``vmap``.

    Args:
        profile: ``(..., N)`` echo-strength samples (linear intensity, arbitrary units).
        range_m: ``(...)`` detected range R (m), broadcast to ``profile.shape[:-1]``.
        spacing_m: range between consecutive samples (m), > 0.
        alpha_m: window extent before R (m), >= 0.
        beta_m: window extent after R (m), >= 0.
        start_m: range of sample 0 (m).

    Returns:
        ``(evidence, valid)``: float32 ``(...)`` sums, and a mask that is False where R is not
        finite or lies outside the profile ``[start_m, start_m + (N - 1) * spacing_m]``
        (there the evidence is 0).
    """
    es = _f32(profile)
    es = jnp.where(jnp.isfinite(es) & (es > 0), es, 0.0)
    n = es.shape[-1]
    batch = es.shape[:-1]
    r_i = jnp.reshape(sample_ranges(n, spacing_m, start_m), (1,) * len(batch) + (n,))
    big_r = jnp.broadcast_to(_f32(range_m), batch)
    finite = jnp.isfinite(big_r)
    big_r = jnp.where(finite, big_r, 0.0)
    r_last = _f32(start_m) + jnp.float32(n - 1) * _f32(spacing_m)
    valid = finite & (big_r >= _f32(start_m)) & (big_r <= r_last)
    r = big_r[..., None]
    # a small tolerance so that window edges landing exactly on a sample include it despite
    # float32 rounding of start + i * spacing
    eps = 1e-4 * _f32(spacing_m)
    inside = (r_i >= r - _f32(alpha_m) - eps) & (r_i <= r + _f32(beta_m) + eps)
    evidence = jnp.sum(jnp.where(inside, es, 0.0), axis=-1)
    return jnp.where(valid, evidence, 0.0), valid


def acoustic_intensity(range_m: Float[ArrayLike, "..."], *, reflection_c, absorption: AbsorptionModel,
                       source_level) -> Float[Array, "..."]:
    """``I_acoustic = |C| x two_way_absorption(R) x p``, eq. (15).

    Args:
        range_m: ``(...)`` range R (m).
        reflection_c: reflection coefficient C of the bottom (Table 2); its magnitude is used.
        absorption: an :class:`AbsorptionModel`.
        source_level: the paper's calibration constant ``p`` (same units as the echo sum).
    """
    return jnp.abs(_f32(reflection_c)) * absorption.two_way_factor(range_m) * _f32(source_level)


def sonar_confidence(profile: Float[ArrayLike, "... N"], range_m: Float[ArrayLike, "..."], *,
                     spacing_m, reflection_c, absorption: AbsorptionModel, source_level,
                     alpha_m, beta_m, start_m=0.0
                     ) -> tuple[Float[Array, "..."], Bool[Array, "..."]]:
    """``p_confidence = clip(I_evidence / I_acoustic, 0, 1)``, eq. (16) read as two-way.

    Pure and un-jitted: wrap in ``jax.jit`` (profile length static) or ``jax.vmap`` over pings.
    NaN-free by construction: samples are cleaned as in :func:`echo_evidence`, and the ratio
    uses the double ``where`` so that neither the value nor its gradient meets 0/0 when the
    expected intensity vanishes (C = 0, e.g. salt water against salt water, or ``p = 0``).

    Args:
        profile: ``(..., N)`` echo-strength samples.
        range_m: ``(...)`` detected range R (m).
        spacing_m: range between samples (m).
        reflection_c: reflection coefficient C (Table 2; ``|C|`` is used).
        absorption: absorption model, e.g. ``paper_absorption(675e3)``.
        source_level: calibration constant ``p`` > 0.
        alpha_m, beta_m: evidence window before / after R (m).
        start_m: range of sample 0 (m).

    Returns:
        ``(confidence, valid)``: float32 ``(...)`` in ``[0, 1]``, and the mask of
        :func:`echo_evidence` further False where the expected intensity is not positive;
        confidence is 0 wherever ``valid`` is False.
    """
    evidence, valid = echo_evidence(profile, range_m, spacing_m=spacing_m, alpha_m=alpha_m,
                                    beta_m=beta_m, start_m=start_m)
    r = jnp.broadcast_to(_f32(range_m), evidence.shape)
    r = jnp.where(jnp.isfinite(r), r, 0.0)
    expected = acoustic_intensity(r, reflection_c=reflection_c, absorption=absorption,
                                  source_level=source_level)
    ok = jnp.isfinite(expected) & (expected > 1e-30)
    safe = jnp.where(ok, expected, 1.0)
    ratio = jnp.where(ok, evidence / safe, 0.0)
    valid = valid & ok
    conf = jnp.where(valid, jnp.clip(ratio, 0.0, 1.0), 0.0)
    return conf, valid


def sonar_confidence_reference(profile, range_m, *, spacing_m, reflection_c, absorption_db_per_m,
                               source_level, alpha_m, beta_m, start_m=0.0):
    """Slow NumPy reference of :func:`sonar_confidence`, ping by ping, in float64.

    Args as :func:`sonar_confidence`, except ``absorption_db_per_m`` (one-way, dB/m) replaces
    the model.  ``profile`` is ``(P, N)`` or ``(N,)``; ``range_m`` ``(P,)`` or scalar.

    Returns:
        ``(confidence, valid)`` NumPy arrays of shape ``(P,)`` (or scalars for one ping).
    """
    prof = np.atleast_2d(np.asarray(profile, np.float64))
    rr = np.atleast_1d(np.asarray(range_m, np.float64))
    n = prof.shape[-1]
    conf = np.zeros(len(rr))
    valid = np.zeros(len(rr), bool)
    for k in range(len(rr)):
        big_r = rr[k]
        if not np.isfinite(big_r) or big_r < start_m or big_r > start_m + (n - 1) * spacing_m:
            continue
        ev = 0.0
        for i in range(n):
            r_i = start_m + i * spacing_m
            s = prof[k, i]
            tol = 1e-4 * spacing_m
            if big_r - alpha_m - tol <= r_i <= big_r + beta_m + tol and np.isfinite(s) and s > 0:
                ev += s
        expected = abs(reflection_c) * 10.0 ** (-2.0 * absorption_db_per_m * big_r / 10.0) * source_level
        if not (np.isfinite(expected) and expected > 1e-30):
            continue
        valid[k] = True
        conf[k] = min(max(ev / expected, 0.0), 1.0)
    if np.ndim(profile) == 1:
        return conf[0], valid[0]
    return conf, valid


__all__ = ["AbsorptionModel", "ConstantAbsorption", "FrancoisGarrison", "paper_absorption",
           "PAPER_ABSORPTION_DB_PER_M", "Material", "REFLECTION_TABLE", "FRESH_WATER_IMPEDANCE",
           "SALT_WATER_IMPEDANCE", "reflection_coefficient", "material", "sample_ranges",
           "echo_evidence", "acoustic_intensity", "sonar_confidence", "sonar_confidence_reference"]
