"""Checks at the public boundary, in plain Python, raising errors that name the argument.

Kernels never validate: they trust their inputs.  Public entry points call these helpers on
concrete (host) values before tracing, so that a bad argument fails with a message such as
``ValueError: resolution must be > 0, got -0.1`` instead of producing a silently wrong map.
"""

from __future__ import annotations

import math

import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds values on the host (not a tracer inside ``jit``)."""
    try:
        np.asarray(x)
    except Exception:  # jax tracers refuse conversion
        return False
    return True


def positive(name: str, value) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return v


def shape_tuple(name: str, shape, ndim: int) -> tuple[int, ...]:
    """Return ``shape`` as a tuple of ``ndim`` positive ints, or raise ``ValueError``."""
    try:
        t = tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a tuple of {ndim} ints, got {shape!r}") from None
    if len(t) != ndim or any(s <= 0 for s in t) or any(int(s) != s for s in shape):
        raise ValueError(f"{name} must be {ndim} positive ints, got {shape!r}")
    return t


def array(name: str, value, *, shape: tuple | None = None, ndim: int | None = None,
          floating: bool = True, finite: bool = False) -> np.ndarray:
    """Return ``value`` as a NumPy array after checking its rank, shape and dtype.

    ``shape`` may hold ``None`` for a free axis.  Integer input is accepted where floats are
    expected; booleans, strings and objects are not.
    """
    if not is_concrete(value):
        return value  # traced inside a user's jit: shapes were checked when it was traced
    a = np.asarray(value)
    if a.dtype.kind not in ("f", "i", "u") or (not floating and a.dtype.kind == "f"):
        kind = "floating-point" if floating else "integer"
        raise ValueError(f"{name} must be a {kind} array, got dtype {a.dtype}")
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {a.shape}")
    if shape is not None:
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            want = tuple("*" if s is None else s for s in shape)
            raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if finite and a.size and not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.ravel()[~np.isfinite(a.ravel())][0]}")
    return a


def probability(name: str, value) -> float:
    """Return ``value`` as a float strictly inside (0, 1), or raise ``ValueError``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}") from None
    if not (0.0 < v < 1.0):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}")
    if not (0.0 < np.float32(v) < 1.0):  # maps are float32: 1e-320 would become 0
        raise ValueError(f"{name} must be a probability in (0, 1) that float32 can hold, got {value!r}")
    return v


def probabilities(name: str, value) -> None:
    """Raise ``ValueError`` unless every entry of a concrete ``value`` lies in (0, 1)."""
    if not is_concrete(value):
        return
    a = np.asarray(value, dtype=np.float64)
    bad = ~((a > 0.0) & (a < 1.0))
    if np.any(bad):
        raise ValueError(f"{name} must lie in (0, 1), got {a[bad].ravel()[0]!r}")


def prior_in_clamp(prior, clamp_min, clamp_max) -> tuple[float, float, float]:
    """A map's prior probability and its log-odds clamp, checked together.

    Returns:
        ``(prior, clamp_min, clamp_max)`` as floats.

    Raises:
        ValueError: for a prior outside (0, 1), ``clamp_min >= clamp_max`` (or either not
            finite), or a prior whose log-odds lie outside the clamp.
    """
    p = probability("prior", prior)
    lo, hi = float(clamp_min), float(clamp_max)
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo >= hi:
        raise ValueError(f"clamp_min must be < clamp_max, got clamp_min={clamp_min} >= clamp_max={clamp_max}")
    l0 = float(np.log(p) - np.log1p(-p))
    if not lo <= l0 <= hi:
        raise ValueError(f"prior {prior} has log-odds {l0:.3f} outside the clamp [{lo}, {hi}]")
    return p, lo, hi


def read_json_object(path, what: str = "settings file") -> dict:
    """Read a JSON file that must hold one object, with errors naming the file and the place.

    Raises:
        ValueError: ``"<file>: ..."`` for a missing file, a directory, bytes that are not UTF-8
            (line and byte), malformed JSON (line and column), or a top level that is not an object.
    """
    import json
    import pathlib

    p = pathlib.Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a directory, not a {what}")
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{p}: no such {what}") from None
    except OSError as e:
        raise ValueError(f"{p}: cannot be read ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ValueError(f"{p}: line {line}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: line {e.lineno} column {e.colno}: {e.msg}") from None
    except RecursionError:
        raise ValueError(f"{p}: nested too deeply to be a {what}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{p}: must hold a JSON object of settings, got {type(doc).__name__}")
    return doc


def typed_settings(doc: dict, schema: dict, where: str) -> dict:
    """Check each setting of ``doc`` against ``schema`` and return them converted.

    ``schema`` maps a key to ``(kind, lo, hi)``: ``kind`` is ``"bool"`` (JSON true / false only:
    the string "false" is not a bool), ``"int"`` or ``"float"`` (JSON numbers, not bools, finite),
    and ``lo`` / ``hi`` bound numbers (inclusive; None for no bound).

    Raises:
        ValueError: ``"<where>: at <key>: ..."`` for an unknown key (listing the known ones), a
            value of the wrong type, NaN or infinity, or a number out of its range.
    """
    out = {}
    for key, v in doc.items():
        if key not in schema:
            raise ValueError(f"{where}: unknown setting {key!r}; known: {', '.join(sorted(schema))}")
        kind, lo, hi = schema[key]
        if kind == "bool":
            if not isinstance(v, bool):
                raise ValueError(f"{where}: at {key}: must be true or false, got {v!r}")
            out[key] = v
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}: at {key}: must be a number, got {v!r}")
        if kind == "int" and not (isinstance(v, int) or float(v).is_integer()):
            raise ValueError(f"{where}: at {key}: must be a whole number, got {v!r}")
        try:
            f = float(v)
        except OverflowError:
            f = math.inf
        if not math.isfinite(f):
            raise ValueError(f"{where}: at {key}: must be finite, got {str(v)[:40]}")
        rng = (f"[{'-inf' if lo is None else lo:g}, {'inf' if hi is None else hi:g}]")
        if (lo is not None and f < lo) or (hi is not None and f > hi):
            raise ValueError(f"{where}: at {key}: must lie in {rng}, got {v!r}")
        out[key] = int(f) if kind == "int" else f
    return out
