"""Underwater: absorption coefficient (dB/m) and reflection coefficients from echo intensity.

Lee et al. predicts the echo intensity of a bottom at range ``r`` as
``I = |C| p 10^(-2 a r / 10)`` (:func:`jaxfusion.underwater.acoustics.acoustic_intensity`): ``a`` the
one-way absorption (dB/m, the paper's 0.2 at 675 kHz), ``C`` the bottom's reflection
coefficient (Table 2) and ``p`` the source-level calibration constant.  In the log domain

    ``log I = log p + log |C_k| - (2 a ln 10 / 10) r``

is linear in ``r`` with one intercept per bottom material ``k``; ``p`` must be known (it and
``C`` only appear as a product).  :func:`fit_absorption` fits ``a`` (a softplus of an
unconstrained value) and one ``|C_k|`` per material (a logistic, in (0, 1)) by
Levenberg-Marquardt on log residuals.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxfusion.underwater.acoustics import PAPER_ABSORPTION_DB_PER_M, REFLECTION_TABLE

from ._result import FitResult, result_code, safe_inverse

_LN10 = math.log(10.0)


def _softplus_inv(x):
    return x + math.log(-math.expm1(-x))


@eqx.filter_jit
def _fit(u0, r, log_i, mat, n_mat: int, log_p, rtol, atol, max_steps):
    def phys(u):
        a = jax.nn.softplus(u[0])
        c = jax.nn.sigmoid(u[1:])
        return jnp.concatenate([a[None], c])

    def resid(u, _):
        v = phys(u)
        model = log_p + jnp.log(v[1:][mat]) - 2.0 * v[0] * jnp.float32(_LN10 / 10.0) * r
        return log_i - model

    sol = optx.least_squares(resid, optx.LevenbergMarquardt(rtol=rtol, atol=atol), u0, max_steps=max_steps,
                             throw=False)
    u = sol.value
    res = resid(u, None)
    jac = jax.jacfwd(resid)(u, None)
    dof = jnp.float32(max(r.shape[0] - u.shape[0], 1))
    cov_u = safe_inverse(jac.T @ jac) * (jnp.sum(jnp.square(res)) / dof)
    jp = jax.jacfwd(phys)(u)
    var = jnp.einsum("ij,jk,ik->i", jp, jnp.where(jnp.isfinite(cov_u), cov_u, 0.0), jp)
    bad = jnp.einsum("ij,j->i", jnp.abs(jp), (~jnp.isfinite(jnp.diagonal(cov_u))).astype(jnp.float32)) > 0
    se = jnp.where(bad, jnp.nan, jnp.sqrt(jnp.maximum(var, 0.0)))
    return (phys(u), se, result_code(sol), jnp.asarray(sol.stats["num_steps"], jnp.int32),
            0.5 * jnp.sum(jnp.square(res)))


def fit_absorption(range_m, intensity, material=None, *, materials=None, source_level: float = 1.0,
                   init_db_per_m: float = 0.5, init_c: float = 0.5, rtol: float = 1e-6, atol: float = 1e-7,
                   max_steps: int = 100) -> FitResult:
    """Fit the one-way absorption ``a`` (dB/m) and ``|C|`` per material from echo intensities.

    Args:
        range_m: ``(K,)`` slant range to the bottom (m), finite and > 0.
        intensity: ``(K,)`` echo intensity (linear, the units of ``source_level``); pings with
            a non-positive or non-finite intensity are dropped.
        material: ``(K,)`` int material index (default all 0).
        materials: names of the materials (for the parameter names; default ``C0, C1, ...``).
        source_level: the known calibration constant ``p`` (> 0).
        init_db_per_m, init_c: starting point.
        rtol, atol, max_steps: Levenberg-Marquardt settings.

    Returns:
        A :class:`FitResult` with parameters ``("absorption_db_per_m", "C_<material>", ...)``
        and standard errors ``sqrt(diag((J^T J)^-1) sigma^2)`` mapped by the delta method.

    Raises:
        ValueError: naming the argument, for mismatched shapes, non-positive ranges, or too
            few valid pings.
    """
    r = np.asarray(range_m, np.float64)
    i = np.asarray(intensity, np.float64)
    if r.ndim != 1 or i.shape != r.shape:
        raise ValueError(f"range_m and intensity must be 1D of one shape, got {r.shape} and {i.shape}")
    if not np.all(np.isfinite(r) & (r > 0)):
        raise ValueError("range_m must be finite and > 0")
    k = np.zeros(r.shape, np.int32) if material is None else np.asarray(material)
    if k.shape != r.shape or not np.issubdtype(k.dtype, np.integer) or (k.size and k.min() < 0):
        raise ValueError(f"material must be non-negative ints of shape {r.shape}")
    n_mat = int(k.max()) + 1 if k.size else 1
    names = tuple(materials) if materials is not None else tuple(f"C{j}" for j in range(n_mat))
    if len(names) < n_mat:
        raise ValueError(f"materials names {len(names)} materials, the data use {n_mat}")
    p = float(source_level)
    if not (p > 0 and math.isfinite(p)):
        raise ValueError(f"source_level must be > 0, got {source_level!r}")
    ok = np.isfinite(i) & (i > 0)
    if ok.sum() < n_mat + 2:
        raise ValueError(f"intensity holds only {int(ok.sum())} valid pings; need at least {n_mat + 2}")
    u0 = jnp.asarray(np.concatenate([[_softplus_inv(float(init_db_per_m))],
                                     np.full(n_mat, math.log(init_c / (1 - init_c)))]), jnp.float32)
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
    par, se, code, steps, loss = _fit(u0, f32(r[ok]), f32(np.log(i[ok])), jnp.asarray(k[ok], jnp.int32), n_mat,
                                      jnp.float32(math.log(p)), float(rtol), float(atol), int(max_steps))
    pnames = ("absorption_db_per_m",) + tuple(f"C_{n}" for n in names[:n_mat])
    return FitResult(names=pnames, units=("dB/m",) + ("",) * n_mat, params=par, stderr=se, result=code,
                     steps=steps, loss=loss, n=jnp.int32(int(ok.sum())))


def nearest_materials(c: float, k: int = 2) -> list[tuple[str, float]]:
    """The ``k`` Table 2 rows whose ``|C|`` is closest to ``c``: ``[(name, C), ...]``."""
    rows = sorted(REFLECTION_TABLE, key=lambda m: abs(abs(m.c) - float(c)))
    return [(m.name, m.c) for m in rows[:k]]


#: the paper's absorption (dB/m) by frequency, for the report
PAPER_ABSORPTION = dict(PAPER_ABSORPTION_DB_PER_M)

__all__ = ["fit_absorption", "nearest_materials", "PAPER_ABSORPTION"]
