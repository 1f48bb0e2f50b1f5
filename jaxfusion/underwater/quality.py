"""Quality control of echo-sounder soundings before they reach a grid (pure NumPy, host side).

An echo sounder reports what it heard, not what is there: a flagged "no bottom", a depth of 0
(no reading), a second echo or a fish at ten times the local depth.  :func:`clean_soundings`
decides, sounding by sounding in along-track (file) order, which ones a terrain may use:

1. ``no_bottom``: the sounding's validity flag says there is no bottom (NMEA status ``V``, a
   quality column of 0 / ``V`` / ``bad``): it is dropped, never read as a depth.
2. ``zero``: a depth that is 0, negative or not finite is no reading.
3. ``gated``: deeper than ``max_depth_m`` (the sounder's or the site's limit).
4. ``despiked``: :func:`despike` on what is left, a running median and median absolute
   deviation (MAD) over ``window`` consecutive soundings.

Each sounding lands in exactly one of these or in ``used``, and the counts say how many.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: MAD to standard deviation for normally distributed noise.
_MAD_SIGMA = 1.4826


def despike(depth, *, window: int = 11, k: float = 5.0, floor_m: float = 0.3,
            rel: float = 0.3) -> np.ndarray:
    """Isolated spikes in an along-track depth series: a robust running median filter.

    Sounding ``i`` is a spike when ``|depth[i] - med_i| > max(k * 1.4826 * MAD_i, floor_m,
    rel * med_i)``, where ``med_i`` and ``MAD_i`` are the median and the median absolute
    deviation of the ``window`` soundings centred on ``i`` (the window is cut at the ends of
    the series).  A step in the true depth is kept: a centred median follows a step as soon as
    half the window lies past it.  Runs of up to ``window // 2`` spikes are removed; longer
    runs are taken as real.  The two floors keep a flat, quiet bottom (MAD near 0) from
    turning its ordinary noise into spikes.

    Args:
        depth: ``(K,)`` depths (m), in along-track order, all finite.
        window: an odd number of soundings, at least 3 (default 11).
        k: robust standard deviations a spike lies from the median (default 5).
        floor_m: the least deviation (m) that can be a spike (default 0.3 m).
        rel: the least deviation as a fraction of the local median depth (default 0.3).

    Returns:
        ``(K,)`` bool, True at the spikes.

    Raises:
        ValueError: naming the argument, for a depth that is not 1D and finite, an even or
            too small ``window``, or a negative ``k``, ``floor_m`` or ``rel``.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 1:
        raise ValueError(f"depth must be 1D, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError("depth must be finite everywhere (drop no-readings first)")
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer >= 3, got {window!r}")
    for name, v in (("k", k), ("floor_m", floor_m), ("rel", rel)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
    if len(d) == 0:
        return np.zeros(0, bool)
    h = window // 2
    padded = np.concatenate([np.full(h, np.nan), d, np.full(h, np.nan)])
    win = np.lib.stride_tricks.sliding_window_view(padded, window)
    med = np.nanmedian(win, axis=1)
    mad = np.nanmedian(np.abs(win - med[:, None]), axis=1)
    limit = np.maximum(np.maximum(k * _MAD_SIGMA * mad, floor_m), rel * np.abs(med))
    return np.abs(d - med) > limit


@dataclasses.dataclass(frozen=True)
class SoundingQuality:
    """Which soundings a terrain may use, and why the others were dropped.

    Attributes:
        keep: ``(K,)`` bool, the soundings to use.
        reason: ``(K,)`` str, ``"used"``, ``"no_bottom"``, ``"zero"``, ``"gated"`` or
            ``"despiked"``.
        counts: ``{"read", "no_bottom", "zero", "gated", "despiked", "used"}`` -> int.
        settings: the parameters used (``despike_window`` 0 = off, ``max_depth_m`` None = off).
    """

    keep: np.ndarray
    reason: np.ndarray
    counts: dict
    settings: dict


def clean_soundings(depth, *, valid=None, max_depth_m: float | None = 200.0, despike_window: int = 11,
                    despike_k: float = 5.0) -> SoundingQuality:
    """The quality step of every echo-sounder path (see the module docstring for the order).

    Args:
        depth: ``(K,)`` depths (m) in along-track order; 0, negative or NaN is no reading.
        valid: optional ``(K,)`` bool validity flag (False: no bottom).
        max_depth_m: the depth gate (m); None switches it off.  The default, 200 m, is beyond
            any hobby or survey echo sounder in harbours and lakes.
        despike_window: :func:`despike`'s window; 0 switches the despiker off.
        despike_k: :func:`despike`'s ``k``.

    Raises:
        ValueError: naming the argument, for shapes that differ, a non-positive ``max_depth_m``,
            and as :func:`despike`.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 1:
        raise ValueError(f"depth must be 1D, got shape {d.shape}")
    v = np.ones(d.shape, bool) if valid is None else np.asarray(valid, bool)
    if v.shape != d.shape:
        raise ValueError(f"valid must have depth's shape {d.shape}, got {v.shape}")
    if max_depth_m is not None and not (np.isfinite(max_depth_m) and max_depth_m > 0):
        raise ValueError(f"max_depth_m must be a positive number or None, got {max_depth_m!r}")
    reason = np.full(d.shape, "used", dtype="<U9")
    reason[~v] = "no_bottom"
    zero = v & ~(np.isfinite(d) & (d > 0))
    reason[zero] = "zero"
    if max_depth_m is not None:
        reason[(reason == "used") & (d > max_depth_m)] = "gated"
    if despike_window:
        idx = np.nonzero(reason == "used")[0]
        spikes = despike(d[idx], window=despike_window, k=despike_k)
        reason[idx[spikes]] = "despiked"
    counts = {"read": int(d.size)}
    counts.update({r: int(np.sum(reason == r)) for r in ("no_bottom", "zero", "gated", "despiked", "used")})
    return SoundingQuality(keep=reason == "used", reason=reason, counts=counts,
                           settings={"despike_window": int(despike_window), "despike_k": float(despike_k),
                                     "max_depth_m": max_depth_m})


__all__ = ["despike", "clean_soundings", "SoundingQuality"]
