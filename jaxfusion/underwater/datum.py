"""Soundings reduced to a datum (pure NumPy, host side).

An echo sounder measures from its transducer: the depth it reports is below the transducer,
which sits ``draft`` metres under the waterline, and the waterline moves with the tide.  Two
passes over the same spot at high and at low water differ by the tidal range.  Reduced to a
datum (chart datum, or whatever the tide table's heights are measured from)::

    reduced depth = depth below the transducer + draft - tide height above the datum (at t)

:func:`reduce_to_datum` does that sounding by sounding: the tide height is interpolated
linearly in the tide table (:func:`jaxfusion.io.tide.read_tide_table`) at each sounding's time;
soundings outside the table's time span are refused (``inside`` False, counted), never
extrapolated.  With a draft and no tide table the depths are below the waterline; with neither,
below the transducer.

NMEA-0183 logs carry the UTC time of day only; :func:`time_of_day_to_unix` puts such times on
the one day of the tide table that holds them all.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxfusion.io.tide import TideTable, iso_utc

_DAY = 86400.0


@dataclasses.dataclass(frozen=True)
class DatumReduction:
    """Depths reduced by :func:`reduce_to_datum`.  ``K`` soundings.

    Attributes:
        depth: ``(K,)`` float64 reduced depth (m, positive down); NaN where not ``inside``.
        inside: ``(K,)`` bool, False for soundings outside the tide table's time span.
        tide_m: ``(K,)`` float64 tide height used (m; 0 without a table, NaN outside).
        n_outside: soundings outside the tide table's span.
        settings: ``{"draft_m", "tide", "tide_points", "tide_span", "tide_offset_s"}``.
    """

    depth: np.ndarray
    inside: np.ndarray
    tide_m: np.ndarray
    n_outside: int
    settings: dict


def describe(settings: dict) -> str:
    """The line a summary prints: what the depths are measured from."""
    if settings.get("tide"):
        off = settings.get("tide_offset_s") or 0.0
        shift = f", clock shifted {off:+g} s" if off else ""
        return (f"reduced to datum: draft {settings['draft_m']:g} m, tide {settings['tide']} "
                f"({settings['tide_points']} points, {settings['tide_span']}{shift})")
    if settings.get("draft_m"):
        return f"depths below the waterline: draft {settings['draft_m']:g} m added (no tide table)"
    return "depths below the transducer (no draft, no tide table)"


def reduce_to_datum(depth, t=None, *, draft_m: float = 0.0, tide: TideTable | None = None,
                    tide_offset_s: float = 0.0) -> DatumReduction:
    """``depth + draft_m - tide(t)``: soundings below the transducer reduced to the tide's datum.

    Args:
        depth: ``(K,)`` depth below the transducer (m).
        t: ``(K,)`` Unix time (s) of each sounding; needed with ``tide``.
        draft_m: transducer depth below the waterline (m, >= 0).
        tide: optional tide table (heights above the datum).
        tide_offset_s: seconds added to the tide table's times (its clock against the
            soundings'; e.g. -7200 for a table written in UTC+2 without a zone).

    Raises:
        ValueError: naming the argument for a negative or not finite ``draft_m``, a not
            finite ``tide_offset_s``, ``t`` missing or of another shape than ``depth``.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 1:
        raise ValueError(f"depth must be 1D, got shape {d.shape}")
    if not (np.isfinite(draft_m) and draft_m >= 0):
        raise ValueError(f"draft_m must be a finite number >= 0, got {draft_m!r}")
    if not np.isfinite(tide_offset_s):
        raise ValueError(f"tide_offset_s must be finite, got {tide_offset_s!r}")
    settings = {"draft_m": float(draft_m), "tide": None, "tide_points": 0, "tide_span": None,
                "tide_offset_s": float(tide_offset_s)}
    if tide is None:
        return DatumReduction(depth=d + draft_m, inside=np.ones(d.shape, bool), tide_m=np.zeros(d.shape),
                              n_outside=0, settings=settings)
    if t is None:
        raise ValueError("t must be given with a tide table (the time of each sounding)")
    tt = np.asarray(t, np.float64)
    if tt.shape != d.shape:
        raise ValueError(f"t must have depth's shape {d.shape}, got {tt.shape}")
    tt0 = tide.time_s + tide_offset_s
    ref = tt0[0]  # interpolate in seconds since the table's start
    rel = tt - ref
    inside = np.isfinite(rel) & (rel >= 0) & (rel <= tt0[-1] - ref)
    h = np.full(d.shape, np.nan)
    h[inside] = np.interp(rel[inside], tt0 - ref, tide.height_m)
    settings.update(tide=tide.path, tide_points=len(tide), tide_offset_s=float(tide_offset_s),
                    tide_span=f"{iso_utc(tt0[0])} to {iso_utc(tt0[-1])}")
    return DatumReduction(depth=np.where(inside, d + draft_m - h, np.nan), inside=inside, tide_m=h,
                          n_outside=int(np.sum(~inside)), settings=settings)


def time_of_day_to_unix(t, tide: TideTable, *, tide_offset_s: float = 0.0, what: str = "t") -> tuple[np.ndarray, str]:
    """UTC times of day (s since midnight, in recording order, passing midnight at most once
    per drop) to Unix time, on the day of the tide table that holds them all.

    Returns:
        ``((K,) Unix times, "YYYY-MM-DD")``.

    Raises:
        ValueError: naming ``what`` when no time is finite, when no day of the table holds
            every time, or when more than one does (a table of several days: cut it to the
            survey's day).
    """
    tt = np.asarray(t, np.float64)
    fin = np.isfinite(tt)
    if not fin.any():
        raise ValueError(f"{what} holds no time of day")
    # a drop of more than half a day along the recording is midnight passing
    step = np.zeros(len(tt))
    tf = tt[fin]
    step_f = np.concatenate([[0.0], np.cumsum(np.where(np.diff(tf) < -_DAY / 2, _DAY, 0.0))])
    step[fin] = step_f
    tt = tt + step
    lo, hi = float(np.nanmin(tt)), float(np.nanmax(tt))
    t0, t1 = tide.time_s[0] + tide_offset_s, tide.time_s[-1] + tide_offset_s
    days = np.arange(np.floor(t0 / _DAY) - 1, np.floor(t1 / _DAY) + 1)
    fits = [dd for dd in days if dd * _DAY + lo >= t0 and dd * _DAY + hi <= t1]
    span = f"{iso_utc(t0)} to {iso_utc(t1)}"
    if not fits:
        raise ValueError(f"{what} holds UTC times of day only ({_hms(lo)} to {_hms(hi)}) and no day of the tide "
                         f"table's span ({span}) holds them all; check the table's day and clock (--tide-offset)")
    if len(fits) > 1:
        raise ValueError(f"{what} holds UTC times of day only ({_hms(lo)} to {_hms(hi)}) and the tide table "
                         f"spans {len(fits)} days that could hold them ({span}); cut the table to the survey's day")
    day = float(fits[0])
    return tt + day * _DAY, iso_utc(day * _DAY)[:10]


def _hms(s: float) -> str:
    s = int(round(s))
    days = f" (+{s // 86400} d)" if s >= _DAY else ""
    return f"{s // 3600 % 24:02d}:{s // 60 % 60:02d}:{s % 60:02d}{days}"


__all__ = ["DatumReduction", "reduce_to_datum", "time_of_day_to_unix", "describe"]
