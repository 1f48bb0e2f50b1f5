"""Batches of range readings and the rules that turn raw readings into update instructions.

Reading rules (after ROS REP-117), applied per beam and counted per batch:

============================  =========================  ==============================
raw ``range``                 kind                        what the map receives
============================  =========================  ==============================
finite, min <= R < max        ``HIT``                     clearing in front of R, marking
                                                          within the band around R
``+inf``, or ``R == max``     ``NO_ECHO``                 clearing over the whole cone out
                                                          to ``max_range``; no marking
``-inf``                      ``TOO_CLOSE``               marking within the band around
                                                          ``min_range``; no clearing
NaN, R < min, R > max         ``IGNORED``                 nothing
============================  =========================  ==============================

A ``TOO_CLOSE`` reading clears nothing because the object may sit anywhere in
``[0, min_range]``: clearing in front of it could erase the very object that was sensed.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxfusion import _validate as V
from jaxfusion.codes import HIT, IGNORED, KIND_NAMES, NO_ECHO, TOO_CLOSE


class Beams(eqx.Module):
    """A batch of ``B`` range readings with the sensor pose at the time of each reading.

    All fields are float32 arrays of shape ``(B,)`` (leading batch axes are allowed for
    ``vmap``).  Poses are in the map frame.

    Attributes:
        x, y: sensor position (m).
        yaw: beam axis heading (rad, counter-clockwise from +x).
        range: measured range (m); may be NaN or +/-inf, see the module docs.
        min_range, max_range: the sensor's valid interval (m).
        fov: full opening angle (rad).  For a 3D elliptical pencil beam, ``fov`` is the
            opening across the horizontal (yaw) direction and ``fov_v`` the vertical one.
        confidence: per-beam weight in [0, 1] scaling the evidence (1 = full).
        z, pitch, fov_v: 3D only (m, rad, rad); zeros in 2D.
    """

    x: Float[Array, " B"]
    y: Float[Array, " B"]
    yaw: Float[Array, " B"]
    range: Float[Array, " B"]
    min_range: Float[Array, " B"]
    max_range: Float[Array, " B"]
    fov: Float[Array, " B"]
    confidence: Float[Array, " B"]
    z: Float[Array, " B"]
    pitch: Float[Array, " B"]
    fov_v: Float[Array, " B"]

    @property
    def n(self) -> int:
        return self.range.shape[-1]


def make_beams(x, y, yaw, range, *, min_range, max_range, fov, confidence=None,
               z=None, pitch=None, fov_v=None) -> Beams:
    """Build a :class:`Beams` batch, broadcasting scalars and checking every argument.

    Args:
        x, y, yaw: ``(B,)`` sensor poses in the map frame (m, m, rad).
        range: ``(B,)`` readings (m); NaN and +/-inf allowed (see module docs).
        min_range, max_range: scalars or ``(B,)`` (m), ``0 <= min_range < max_range``.
        fov: scalar or ``(B,)`` full opening angle (rad) in (0, pi).
        confidence: optional ``(B,)`` weights in [0, 1]; default 1.
        z, pitch, fov_v: optional 3D pose (m, rad) and vertical opening (rad) in (0, pi).

    Raises:
        ValueError: naming the argument, for mismatched shapes, non-float data, non-finite
            poses, ``max_range <= min_range``, an opening angle outside (0, pi), or a
            confidence outside [0, 1].
    """
    r = V.array("range", range, ndim=None)
    r = np.atleast_1d(np.asarray(r, np.float32))
    if r.ndim != 1:
        raise ValueError(f"range must have shape (B,), got {r.shape}")
    b = r.shape[0]

    def per_beam(name, v, default=None):
        if v is None:
            v = default
        a = V.array(name, v)
        a = np.asarray(a, np.float64)
        if a.ndim == 0:
            a = np.full((b,), float(a))
        if a.shape != (b,):
            raise ValueError(f"{name} must be a scalar or have shape ({b},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite, got {a[~np.isfinite(a)][0]}")
        return a

    xs, ys, yaws = per_beam("x", x), per_beam("y", y), per_beam("yaw", yaw)
    rmin, rmax = per_beam("min_range", min_range), per_beam("max_range", max_range)
    if np.any(rmin < 0):
        raise ValueError(f"min_range must be >= 0, got {rmin[rmin < 0][0]}")
    if np.any(rmax <= rmin):
        i = int(np.argmax(rmax <= rmin))
        raise ValueError(f"max_range must be > min_range, got max_range={rmax[i]} <= min_range={rmin[i]}")
    f = per_beam("fov", fov)
    if np.any((f <= 0) | (f >= np.pi)):
        raise ValueError(f"fov must lie in (0, pi) rad, got {f[(f <= 0) | (f >= np.pi)][0]}")
    c = per_beam("confidence", confidence, 1.0)
    if np.any((c < 0) | (c > 1)):
        raise ValueError(f"confidence must lie in [0, 1], got {c[(c < 0) | (c > 1)][0]}")
    zz, pp = per_beam("z", z, 0.0), per_beam("pitch", pitch, 0.0)
    fv = per_beam("fov_v", fov_v, 0.0 if fov_v is None else fov_v)
    if fov_v is not None and np.any((fv <= 0) | (fv >= np.pi)):
        raise ValueError(f"fov_v must lie in (0, pi) rad, got {fv[(fv <= 0) | (fv >= np.pi)][0]}")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Beams(x=f32(xs), y=f32(ys), yaw=f32(yaws), range=f32(r), min_range=f32(rmin),
                 max_range=f32(rmax), fov=f32(f), confidence=f32(c), z=f32(zz), pitch=f32(pp),
                 fov_v=f32(fv))


class ReadingCounts(eqx.Module):
    """How many readings of each kind a batch held (int32 scalars, or arrays under vmap)."""

    hit: Int[Array, ""]
    no_echo: Int[Array, ""]
    too_close: Int[Array, ""]
    ignored: Int[Array, ""]

    def __add__(self, other: "ReadingCounts") -> "ReadingCounts":
        return ReadingCounts(self.hit + other.hit, self.no_echo + other.no_echo,
                             self.too_close + other.too_close, self.ignored + other.ignored)

    @staticmethod
    def zeros() -> "ReadingCounts":
        z = jnp.zeros((), jnp.int32)
        return ReadingCounts(z, z, z, z)

    def as_dict(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in KIND_NAMES}


def classify_readings(range_, min_range, max_range) -> tuple[Int[Array, " B"], Float[Array, " B"]]:
    """Apply the reading rules: return each beam's kind and the range the update uses (m).

    The effective range is the reading for ``HIT``, ``max_range`` for ``NO_ECHO``,
    ``min_range`` for ``TOO_CLOSE`` and 0 for ``IGNORED`` (never NaN or inf).
    """
    r = jnp.asarray(range_)
    is_nan = jnp.isnan(r)
    pos_inf = jnp.isposinf(r)
    neg_inf = jnp.isneginf(r)
    finite = jnp.isfinite(r)
    in_range = finite & (r >= min_range) & (r <= max_range)
    no_echo = pos_inf | (in_range & (r >= max_range))
    hit = in_range & (r < max_range)
    kind = jnp.where(hit, HIT, jnp.where(no_echo, NO_ECHO, jnp.where(neg_inf, TOO_CLOSE, IGNORED)))
    kind = jnp.where(is_nan, IGNORED, kind).astype(jnp.int32)
    eff = jnp.where(kind == HIT, jnp.where(finite, r, 0.0),
                    jnp.where(kind == NO_ECHO, max_range, jnp.where(kind == TOO_CLOSE, min_range, 0.0)))
    return kind, eff.astype(jnp.float32)


def sanitise_beams(beams: Beams, *, vertical: bool = False) -> tuple[Int[Array, " B"], Float[Array, " B"], Beams]:
    """Reading kinds and effective ranges (:func:`classify_readings`) of a raw batch, with every
    beam whose pose, opening, range limits or confidence is not finite turned ``IGNORED``.

    :func:`make_beams` rejects such beams at the boundary; this is the in-kernel guard for a
    :class:`Beams` built by hand (or by a traced computation), so that NaN or inf never reaches
    an index or the map.  An ignored beam gets a harmless pose (0, opening 0.1 rad, confidence
    0); confidence is clipped to [0, 1].

    Args:
        vertical: also require a positive ``fov_v`` (3D pencil beams); 2D beams carry 0 there.

    Returns:
        ``(kind, R, clean)``: each beam's kind, its range for the update (0 when ignored) and
        the batch with ignored beams' fields replaced.
    """
    kind, R = classify_readings(beams.range, beams.min_range, beams.max_range)
    fields = ("x", "y", "z", "yaw", "pitch", "fov", "fov_v", "confidence", "min_range", "max_range")
    ok = jnp.ones(kind.shape, bool)
    for f in fields:
        ok = ok & jnp.isfinite(getattr(beams, f))
    ok = ok & (beams.fov > 0)
    if vertical:
        ok = ok & (beams.fov_v > 0)
    kind = jnp.where(ok, kind, IGNORED).astype(jnp.int32)
    R = jnp.where(ok, R, 0.0)
    harmless = {"fov": 0.1, "fov_v": 0.1 if vertical else 0.0, "max_range": 1.0, "min_range": 0.0}
    clean = {f: jnp.where(ok, getattr(beams, f), jnp.asarray(harmless.get(f, 0.0), getattr(beams, f).dtype))
             for f in fields}
    clean["confidence"] = jnp.clip(clean["confidence"], 0.0, 1.0)
    return kind, R, Beams(range=beams.range, **clean)


def count_kinds(kind: Int[Array, "... B"]) -> ReadingCounts:
    """Count readings per kind over the last axis."""
    c = [jnp.sum(kind == k, axis=-1).astype(jnp.int32) for k in range(4)]
    return ReadingCounts(*c)


__all__ = ["Beams", "make_beams", "ReadingCounts", "classify_readings", "count_kinds", "sanitise_beams"]
