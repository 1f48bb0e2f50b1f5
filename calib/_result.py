"""The result of a fit: parameters, standard errors and the solver's verdict, per fitted unit.

Every fit of :mod:`calib` returns a :class:`FitResult`.  Batched fits (one per sensor) carry a
leading axis on every array; a failed fit is a result code, never an exception, so one bad
sensor does not stop a batch.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

_MESSAGES = tuple(getattr(optx.RESULTS, "_index_to_message", ()))
_NAMES = {int(v._value): k for k, v in getattr(optx.RESULTS, "_name_to_item", {}).items()}


def result_name(code: int) -> str:
    """Name of an optimistix result code (``"successful"``, ``"max_steps_reached"``, ...)."""
    return _NAMES.get(int(code), f"code {int(code)}")


def result_message(code: int) -> str:
    """optimistix's message for a result code (``""`` for success)."""
    c = int(code)
    if 0 <= c < len(_MESSAGES):
        return _MESSAGES[c]
    return f"optimistix result code {c}"


def result_code(sol) -> Int[Array, "..."]:
    """The integer code of an ``optimistix.Solution``'s result (batched under ``vmap``)."""
    return jnp.asarray(sol.result._value, jnp.int32)


class _StepLimited(optx.AbstractIterativeSolver):
    """Wraps an optimistix solver with a step limit that is an array, not a static int: one
    compiled fit serves every ``max_steps`` (``optx.minimise`` and ``optx.least_squares``
    take theirs as a Python int, compiled into the loop).  Run it with ``max_steps=None``;
    after ``limit`` steps without converging it stops with
    ``RESULTS.nonlinear_max_steps_reached``, the code and message optimistix's own limit gives."""

    solver: optx.AbstractIterativeSolver
    limit: Int[Array, ""]

    @property
    def rtol(self):
        return self.solver.rtol

    @property
    def atol(self):
        return self.solver.atol

    @property
    def norm(self):
        return self.solver.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return self.solver.init(fn, y, args, options, f_struct, aux_struct, tags), jnp.array(0, jnp.int32)

    def step(self, fn, y, args, options, state, tags):
        new_y, inner, aux = self.solver.step(fn, y, args, options, state[0], tags)
        return new_y, (inner, state[1] + 1), aux

    def terminate(self, fn, y, args, options, state, tags):
        done, result = self.solver.terminate(fn, y, args, options, state[0], tags)
        out = (state[1] >= self.limit) & ~done & (result == optx.RESULTS.successful)
        return done | out, optx.RESULTS.where(out, optx.RESULTS.nonlinear_max_steps_reached, result)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.solver.postprocess(fn, y, aux, args, options, state[0], tags, result)


class StepLimitedMinimiser(_StepLimited, optx.AbstractMinimiser):
    """:class:`_StepLimited` for ``optx.minimise`` (BFGS)."""


class StepLimitedLeastSquares(_StepLimited, optx.AbstractLeastSquaresSolver):
    """:class:`_StepLimited` for ``optx.least_squares`` (Levenberg-Marquardt)."""


def step_limit(max_steps) -> Int[Array, ""]:
    """``max_steps`` (a positive int) as the array a step-limited solver takes."""
    return jnp.asarray(int(max_steps), jnp.int32)


class FitResult(eqx.Module):
    """Fitted parameters of one or a batch of fits.

    Attributes:
        names: parameter names, in the order of the last axis of ``params``.
        units: their units (``"m"``, ``"rad"``, ``"dB/m"``, ``""``).
        params: ``(..., P)`` fitted values in physical units.
        stderr: ``(..., P)`` standard errors (from ``(J^T J)^-1 sigma^2`` for least squares or
            the inverse Hessian of the negative log-likelihood for maximum likelihood, mapped
            to physical units by the delta method); NaN where the curvature is singular.
        result: ``(...)`` int32 optimistix result code (0 = successful).
        steps: ``(...)`` int32 number of solver steps.
        loss: ``(...)`` final objective (mean negative log-likelihood, or half the sum of
            squared residuals).
        n: ``(...)`` int32 number of observations used.
        bounds: per parameter ``(lower, upper)`` in physical units for a fit in bounded
            form (``-inf`` / ``inf`` where a side is open), or None when no parameter is bounded.
        at_bound: ``(..., P)`` int8: ``-1`` where the fitted value sits at its lower bound,
            ``+1`` at its upper bound, ``0`` inside; None when ``bounds`` is None.  A
            parameter at a bound is not identified by the data beyond "at least (most) this":
            its standard error is NaN and :meth:`notes` names it.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    units: tuple[str, ...] = eqx.field(static=True)
    params: Float[Array, "... P"]
    stderr: Float[Array, "... P"]
    result: Int[Array, "..."]
    steps: Int[Array, "..."]
    loss: Float[Array, "..."]
    n: Int[Array, "..."]
    bounds: tuple[tuple[float, float], ...] | None = eqx.field(static=True, default=None)
    at_bound: Int[Array, "... P"] | None = None

    @property
    def ok(self) -> np.ndarray:
        """Host bool array: the solver succeeded and every parameter is finite."""
        return (np.asarray(self.result) == 0) & np.all(np.isfinite(np.asarray(self.params)), axis=-1)

    def messages(self) -> list[str]:
        """One line per fit: ``"successful"`` or the solver's name and message."""
        codes = np.atleast_1d(np.asarray(self.result))
        finite = np.atleast_1d(np.all(np.isfinite(np.asarray(self.params)), axis=-1))
        out = []
        for c, f in zip(codes.ravel(), finite.ravel()):
            if c == 0 and f:
                out.append("successful")
            elif c == 0:
                out.append("non-finite parameters at the optimum")
            else:
                out.append(f"{result_name(c)}: {result_message(c)}")
        return out

    def pinned(self, name: str) -> np.ndarray:
        """Host int array: ``-1`` / ``+1`` where ``name`` sits at its lower / upper bound, else 0."""
        i = self._index(name)
        if self.at_bound is None:
            return np.zeros(np.shape(np.asarray(self.params)[..., i]), np.int8)
        return np.asarray(self.at_bound)[..., i]

    def notes(self) -> list[str]:
        """One line per fit naming every parameter at a bound (``""`` when none is), e.g.
        ``"sigma_theta at its upper bound 0.611 rad"``."""
        p = np.asarray(self.params)
        flags = np.zeros(p.shape, np.int8) if self.at_bound is None else np.asarray(self.at_bound)
        flags = flags.reshape(-1, p.shape[-1])
        out = []
        for row in flags:
            parts = []
            for i in np.nonzero(row)[0]:
                lo, hi = self.bounds[i]
                side, b = ("upper", hi) if row[i] > 0 else ("lower", lo)
                unit = f" {self.units[i]}" if self.units[i] else ""
                v = float(p.reshape(-1, p.shape[-1])[len(out), i])
                parts.append(f"{self.names[i]} at its {side} bound {b:.4g}{unit} (fitted {v:.4g})")
            out.append("; ".join(parts))
        return out

    def value(self, name: str) -> np.ndarray:
        """Host array of the parameter called ``name`` (``(...)``)."""
        return np.asarray(self.params)[..., self._index(name)]

    def error(self, name: str) -> np.ndarray:
        """Host array of the standard error of ``name``."""
        return np.asarray(self.stderr)[..., self._index(name)]

    def _index(self, name: str) -> int:
        if name not in self.names:
            raise ValueError(f"name must be one of {self.names}, got {name!r}")
        return self.names.index(name)

    def to_json(self) -> dict:
        """A JSON-ready dict: per parameter value and stderr (lists for a batch), result codes,
        messages, steps, loss, counts and :meth:`notes` (with bounds and ``at_bound`` per parameter
        for a bounded fit)."""
        p, e = np.asarray(self.params, np.float64), np.asarray(self.stderr, np.float64)

        def clean(a):
            a = np.where(np.isfinite(a), a, np.nan)
            return [None if np.isnan(v) else float(v) for v in a.ravel()] if a.ndim else (
                None if np.isnan(a) else float(a))

        params = {n: {"value": clean(p[..., i]), "stderr": clean(e[..., i]), "unit": u}
                  for i, (n, u) in enumerate(zip(self.names, self.units))}
        if self.bounds is not None:
            side = {-1: "lower", 0: None, 1: "upper"}
            for i, n in enumerate(self.names):
                lo, hi = self.bounds[i]
                params[n]["bounds"] = [lo if math.isfinite(lo) else None, hi if math.isfinite(hi) else None]
                fl = self.pinned(n)
                params[n]["at_bound"] = [side[int(v)] for v in fl.ravel()] if fl.ndim else side[int(fl)]
        res = np.asarray(self.result)
        return {"params": params, "result": np.asarray(res).tolist(), "message": self.messages(),
                "steps": np.asarray(self.steps).tolist(), "loss": clean(np.asarray(self.loss, np.float64)),
                "n": np.asarray(self.n).tolist(), "notes": self.notes()}


def delta_stderr(cov_u, jac_diag):
    """Standard errors of physical parameters ``p = g(u)`` (elementwise maps) from the
    covariance ``cov_u`` ``(P, P)`` of the unconstrained ``u`` and ``dg/du`` ``(P,)``."""
    var = jnp.diagonal(cov_u) * jnp.square(jac_diag)
    return jnp.where(jnp.isfinite(var) & (var >= 0), jnp.sqrt(jnp.where(var >= 0, var, 0.0)), jnp.nan)


def safe_inverse(m):
    """Pseudo-inverse of a symmetric ``(P, P)`` matrix by eigen-decomposition.  Eigenvalues
    below ``1e-6`` of the largest are dropped, and the diagonal of every parameter that loads
    on a dropped direction is set to NaN (no fake precision for an unidentified parameter)."""
    w, v = jnp.linalg.eigh(m)
    good = w > 1e-6 * jnp.max(jnp.abs(w))
    inv_w = jnp.where(good, 1.0 / jnp.where(good, w, 1.0), 0.0)
    cov = (v * inv_w[..., None, :]) @ jnp.swapaxes(v, -1, -2)
    bad_load = jnp.sum(jnp.square(v) * (~good)[..., None, :].astype(v.dtype), axis=-1)
    d = jnp.where(bad_load > 1e-3, jnp.nan, jnp.diagonal(cov, axis1=-2, axis2=-1))
    eye = jnp.eye(m.shape[-1], dtype=bool)
    return jnp.where(eye, d[..., :, None] * jnp.ones_like(cov), cov)


__all__ = ["FitResult", "result_name", "result_message", "result_code"]
