"""Underwater calibration from recordings: the bottom echo's level against depth.

What is fitted
==============

Each ping of a down-looking sonar returns the bottom echo at range ``R`` (the depth below the
transducer) and, in shallow water, its surface multiple at ``2 R`` (bottom, water surface,
bottom: the image source of the second bounce).  With ``k = 1, 2`` the echo order, the level of
echo ``k`` in dB is modelled as

    ``L_k = SL - k BL - 10 n log10(k R) - 2 a k R``

* ``SL``: the source level in the recording's units (dB re one unit of the echo samples at
  1 m, gain included);
* ``BL = -10 log10 |C|``: the bottom loss of one reflection, ``C`` the bottom's reflection
  coefficient in Lee et al.'s convention (the echo scales with ``|C|`` per bounce, as in
  :func:`jaxfusion.underwater.acoustics.acoustic_intensity`; the water surface reflects with
  ``|C| = 1``, Table 2's air);
* ``n``: the spreading exponent (``10 n log10 R``; ``n = 2`` for a flat bottom seen as a
  mirror, ``n = 4`` for a point target);
* ``a``: the one-way absorption (dB/m), as Lee et al.'s ``10^(-2 a R / 10)``.

The model is linear in ``(SL, BL, n, a)``; it is fitted by Levenberg-Marquardt
(``optimistix.LevenbergMarquardt``) in float64 (``jax.enable_x64``), and the standard errors
are ``sigma^2 (X^T X)^-1`` of that linear model.  Without second echoes ``SL`` and ``BL``
enter only as ``SL - BL`` (the echo level at 1 m, still identified): their own standard
errors are NaN, never a made-up number.  ``n`` and ``a`` are told apart only by the curvature
of ``L`` against ``R``: over a few metres they are nearly collinear, so the fit also reports
their combined effect, the range loss per doubling of depth at the median depth, which the
data do identify.

Identified or not
=================

A parameter is *identified* when its standard error is finite and below
:data:`IDENTIFIED_SE` (1 dB for ``SL``, ``BL``, ``SL - BL`` and the range loss per doubling,
0.5 for ``n``); the absorption is identified only when its standard error is below both its
own magnitude and the Francois-Garrison prediction at the recording's frequency, temperature
and salinity (:class:`jaxfusion.underwater.acoustics.FrancoisGarrison`): a fit that cannot tell
the predicted absorption from none does not know it.  Where the absorption is not identified
the spreading is fitted again with ``a`` held at the Francois-Garrison value (reported as
such).

What the units of a recording allow
===================================

* Humminbird ``.SON`` samples are uncalibrated uint8 counts after the unit's own receiver
  gain and time-varied gain (TVG), neither of which the recording states.  Following PyHum and
  PING-Mapper the counts are taken as proportional to dB, ``dB = counts x`` :data:`DB_PER_COUNT`
  (``10 log10(1000 W) / 255``, their default); every dB figure scales with that assumed factor.
  ``SL`` is a *relative* source level (gain and the count offset folded in).  A TVG of the
  usual form ``g log10 R + 2 b R`` is indistinguishable from spreading and absorption, so
  ``n`` and ``a`` are *spreading minus TVG* and *absorption minus TVG absorption*: on such a
  recording the fitted ``a`` is not the water's absorption even where it is identified, and
  ``C`` (from the ratio of the two echoes, which a power-law TVG leaves unbiased) is the only
  material figure.  Echoes at the counts' ceiling are clipped and left out (counted).
* jaxfusion log ``echoes`` hold linear echo strength in sensor units; the level is
  ``10 log10`` of it.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._result import FitResult, result_code
from ._underwater import nearest_materials

#: dB per Humminbird count, as PyHum and PING-Mapper convert (``10 log10(maxW) / 255``, maxW 1000 W)
DB_PER_COUNT = 10.0 * math.log10(1000.0) / 255.0
#: water temperature (deg C) when none is given
DEFAULT_TEMPERATURE_C = 15.0
#: salinity (ppt) of fresh water (a lake such as Lake Powell holds about 0.5 g/l of salts) and of the sea
FRESH_SALINITY_PPT = 0.5
SEA_SALINITY_PPT = 35.0
#: frequency (Hz) when neither the recording nor the command line gives one
DEFAULT_FREQUENCY_HZ = 200e3
#: the standard error below which a parameter counts as identified (absorption: see the module docs)
IDENTIFIED_SE = {"source_level_db": 1.0, "bottom_loss_db": 1.0, "spreading_n": 0.5, "echo_level_1m_db": 1.0,
                 "range_loss_db_per_doubling": 1.0}
PARAM_NAMES = ("source_level_db", "bottom_loss_db", "spreading_n", "absorption_db_per_m")
PARAM_UNITS = ("dB", "dB", "", "dB/m")


class MissingAmplitudeError(ValueError):
    """A recording that holds no echo-amplitude samples (or no usable bottom echo)."""


# ---------------------------------------------------------------------------------------------
# bottom echoes


@dataclasses.dataclass(frozen=True)
class BottomEchoes:
    """The bottom echoes of one beam (sensor), ready to fit.

    Attributes:
        name: the beam (Humminbird ``.SON`` stem, e.g. ``B001``) or the log's sensor id.
        sources: the files read.
        range_m: ``(K,)`` apparent range of each echo (m): ``R`` for a first echo, ``2 R`` for
            its surface multiple.
        order: ``(K,)`` int, 1 (bottom) or 2 (bottom-surface-bottom).
        level_db: ``(K,)`` echo level (dB in the recording's units).
        ping: ``(K,)`` int, the ping each echo belongs to (counted over ``sources``).
        n_pings: pings read.
        n_no_bottom: pings with no bottom echo above the water column (``min_snr_db``).
        n_clipped: first echoes at the samples' ceiling, left out.
        n_second: surface multiples kept.
        frequency_hz: from the recording (``None`` where it gives none).
        water_type: ``"fresh"`` / ``"salt"`` from the recording, else ``None``.
        amplitude: ``"db"`` (counts proportional to dB) or ``"linear"``.
        db_per_count: the scale used for ``"db"`` (else ``None``).
        clip_level: the samples' ceiling (``None``: none detected).
    """

    name: str
    sources: tuple
    range_m: np.ndarray
    order: np.ndarray
    level_db: np.ndarray
    ping: np.ndarray
    n_pings: int
    n_no_bottom: int
    n_clipped: int
    n_second: int
    frequency_hz: float | None
    water_type: str | None
    amplitude: str
    db_per_count: float | None
    clip_level: float | None

    @property
    def depth_span_m(self) -> tuple[float, float]:
        """Smallest and largest depth of the first echoes kept (m)."""
        r = self.range_m[self.order == 1]
        if r.size == 0:
            r = self.range_m / np.maximum(self.order, 1)
        return (float(np.min(r)), float(np.max(r))) if r.size else (math.nan, math.nan)


def _running_mean3(x):
    pad = np.pad(x, ((0, 0), (1, 1)), mode="edge")
    return (pad[:, :-2] + pad[:, 1:-1] + pad[:, 2:]) / 3.0


def _ceiling(peaks):
    """The ceiling the strongest echoes are clipped at, from the raw peaks of the first echoes
    (integer data only; ``None`` where they are not piled at one): the largest value at least
    1 % of the peaks reach, when that is 255 (uint8 saturation) or when it holds at least 2 % of
    the peaks and twice as many as each of the five values below it on average (a unit whose
    display stops short of 255)."""
    v = np.asarray(peaks, np.float64)
    v = v[np.isfinite(v)]
    if v.size < 20 or not np.all(v == np.round(v)):
        return None
    vals, cnt = np.unique(v, return_counts=True)
    reached = np.cumsum(cnt[::-1])[::-1]  # peaks at or above each value
    top_i = int(np.nonzero(reached >= 0.01 * v.size)[0].max())
    top = float(vals[top_i])
    at_top = int(reached[top_i])
    below = [int(cnt[vals == top - j].sum()) for j in range(1, 6)]
    if top == 255.0 or (at_top >= 0.02 * v.size and at_top >= 2.0 * np.mean(below)):
        return top
    return None


def detect_bottom_echoes(profiles, mask, spacing_m: float, *, depth_m=None, amplitude: str = "linear",
                         db_per_count: float = DB_PER_COUNT, blank_m: float = 0.3, pre_m: float = 0.1,
                         post_m: float = 0.5, min_snr_db: float = 3.0, clip_level="auto",
                         clip_margin: float = 2.0, second: bool = True) -> dict:
    """Find the bottom echo (and its surface multiple) in each ping's profile.

    The first echo is the strongest sample (after a 3-sample running mean) in
    ``[depth - pre_m, depth + post_m]`` where the unit reports a depth, else beyond ``blank_m``;
    its range is the reported depth, else the echo's leading edge (the first sample, before the
    peak, no more than 3 dB below it).  It counts when it stands
    ``min_snr_db`` above the median of the water column before it.  The multiple is the
    strongest sample in ``[2 R - pre_m, 2 R + 2 post_m]``, counted when that window lies inside
    the profile, after the first echo's window, and ``min_snr_db`` above the median between the
    two windows.  An echo whose raw peak is within ``clip_margin`` of the samples' ceiling is
    clipped (its level is not the echo's).

    Args:
        profiles: ``(P, S)`` samples; ``mask`` ``(P, S)`` True on real samples.
        spacing_m: range between samples (m), > 0.
        depth_m: ``(P,)`` depth reported by the unit (m), or None.
        amplitude: ``"linear"`` (level ``10 log10`` of the sample) or ``"db"`` (``counts x
            db_per_count``).
        clip_level: the ceiling, ``"auto"`` (:func:`_ceiling`: integer data whose strongest
            echoes pile at one value) or None.

    Returns:
        dict of ``(P,)`` arrays: ``range_m``, ``level1_db``, ``ok1``, ``clipped1``,
        ``level2_db``, ``ok2``, ``clipped2``, and ``clip_level``.

    Raises:
        ValueError: naming the argument for a bad shape, spacing or amplitude kind.
    """
    raw = np.asarray(profiles, np.float64)
    m = np.asarray(mask, bool)
    if raw.ndim != 2 or m.shape != raw.shape:
        raise ValueError(f"profiles and mask must be (P, S) of one shape, got {raw.shape} and {m.shape}")
    s = float(spacing_m)
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"spacing_m must be > 0, got {spacing_m!r}")
    if amplitude not in ("linear", "db"):
        raise ValueError(f"amplitude must be 'linear' or 'db', got {amplitude!r}")
    n_p, n_s = raw.shape
    raw = np.where(m & np.isfinite(raw), raw, 0.0)
    sm = _running_mean3(raw)
    level = (10.0 * np.log10(np.maximum(sm, 1e-30))) if amplitude == "linear" else sm * float(db_per_count)
    level = np.where(m, level, np.nan)
    r_s = np.arange(n_s) * s
    n_real = m.sum(1)
    r_end = (n_real - 1) * s

    def window_peak(lo, hi):
        inside = (r_s[None, :] >= lo[:, None]) & (r_s[None, :] <= hi[:, None]) & m
        lv = np.where(inside, level, -np.inf)
        j = np.argmax(lv, axis=1)
        pk = lv[np.arange(n_p), j]
        rawpk = np.where(inside, raw, -np.inf).max(1)
        return j, pk, rawpk, inside.any(1)

    def median_between(lo, hi):
        inside = (r_s[None, :] > lo[:, None]) & (r_s[None, :] < hi[:, None]) & m
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                return np.nanmedian(np.where(inside, level, np.nan), axis=1)

    blank = np.full(n_p, float(blank_m))
    if depth_m is not None:
        d = np.asarray(depth_m, np.float64)
        if d.shape != (n_p,):
            raise ValueError(f"depth_m must have shape ({n_p},), got {d.shape}")
        good_d = np.isfinite(d) & (d > 0)
        d0 = np.where(good_d, d, 0.0)
        j1, pk1, raw1, any1 = window_peak(d0 - pre_m, d0 + post_m)
        r1 = np.where(good_d, d0, np.nan)
        bg1 = median_between(blank, d0 - pre_m)
    else:
        j1, pk1, raw1, any1 = window_peak(blank, np.full(n_p, np.inf))
        # the range is the echo's leading edge: the first sample after the last one, before the
        # peak, that lies 3 dB or more below the peak (raw samples: the running mean smears it)
        lv_raw = (10.0 * np.log10(np.maximum(raw, 1e-30))) if amplitude == "linear" else raw * float(db_per_count)
        j = np.arange(n_s)[None, :]
        below = (lv_raw < pk1[:, None] - 3.0) & (j < j1[:, None]) & (r_s[None, :] >= blank[:, None])
        edge = np.where(below.any(1), (n_s - 1 - np.argmax(below[:, ::-1], axis=1)) + 1, j1)
        r1 = np.where(any1, np.minimum(edge, j1) * s, np.nan)
        bg1 = median_between(blank, r1 - pre_m)
    bg1 = np.where(np.isfinite(bg1), bg1, median_between(blank, np.full(n_p, np.inf)))
    ok1 = any1 & np.isfinite(r1) & (r1 > 0) & np.isfinite(pk1) & (pk1 - bg1 >= min_snr_db)
    ceil = _ceiling(raw1[ok1]) if clip_level == "auto" else (None if clip_level is None else float(clip_level))
    clipped1 = ok1 & (raw1 >= ceil - clip_margin) if ceil is not None else np.zeros(n_p, bool)
    r1f = np.where(np.isfinite(r1), r1, 0.0)
    lo2, hi2 = 2.0 * r1f - pre_m, 2.0 * r1f + 2.0 * post_m
    if second:
        _, pk2, raw2, any2 = window_peak(lo2, hi2)
        bg2 = median_between(r1f + post_m, lo2)
        ok2 = (ok1 & any2 & (hi2 <= r_end) & (lo2 > r1f + post_m) & np.isfinite(pk2) & np.isfinite(bg2)
               & (pk2 - bg2 >= min_snr_db))
        clipped2 = ok2 & (raw2 >= ceil - clip_margin) if ceil is not None else np.zeros(n_p, bool)
    else:
        pk2 = np.full(n_p, np.nan)
        ok2 = clipped2 = np.zeros(n_p, bool)
    return {"range_m": r1, "level1_db": pk1, "ok1": ok1, "clipped1": clipped1, "level2_db": pk2, "ok2": ok2,
            "clipped2": clipped2, "clip_level": ceil}


def _collect(name, sources, det_list, *, frequency_hz, water_type, amplitude, db_per_count):
    rng, order, lvl, ping = [], [], [], []
    n_p = n_nb = n_cl = n_2 = 0
    ceil = None
    for det in det_list:
        p = len(det["range_m"])
        idx = np.arange(p) + n_p
        k1 = det["ok1"] & ~det["clipped1"]
        k2 = det["ok2"] & ~det["clipped2"]
        rng += [det["range_m"][k1], 2.0 * det["range_m"][k2]]
        order += [np.ones(k1.sum(), np.int32), np.full(k2.sum(), 2, np.int32)]
        lvl += [det["level1_db"][k1], det["level2_db"][k2]]
        ping += [idx[k1], idx[k2]]
        n_p += p
        n_nb += int((~det["ok1"]).sum())
        n_cl += int(det["clipped1"].sum())
        n_2 += int(k2.sum())
        ceil = det["clip_level"] if det["clip_level"] is not None else ceil
    cat = lambda a, dt: np.concatenate(a).astype(dt) if a else np.zeros(0, dt)  # noqa: E731
    return BottomEchoes(name=name, sources=tuple(str(s) for s in sources), range_m=cat(rng, np.float64),
                        order=cat(order, np.int32), level_db=cat(lvl, np.float64), ping=cat(ping, np.int64),
                        n_pings=n_p, n_no_bottom=n_nb, n_clipped=n_cl, n_second=n_2, frequency_hz=frequency_hz,
                        water_type=water_type, amplitude=amplitude,
                        db_per_count=float(db_per_count) if amplitude == "db" else None, clip_level=ceil)


def is_log(path) -> bool:
    """True for a jaxfusion log directory (it holds ``manifest.json``)."""
    p = pathlib.Path(path)
    return p.is_dir() and (p / "manifest.json").is_file()


def _humminbird_beams(path):
    """The :class:`jaxfusion.io.humminbird.HumminbirdRecording` at ``path``; one that cannot be
    read because a beam's pings carry no samples raises :class:`MissingAmplitudeError` naming
    that ``.SON`` file."""
    from jaxfusion.io.humminbird import read_recording, read_son

    try:
        rec = read_recording(path)
    except ValueError as e:
        # a beam without samples cannot have its sample spacing estimated: say what is missing
        p = pathlib.Path(path)
        folder = p if p.is_dir() else (p.with_suffix("") if p.with_suffix("").is_dir() else p.parent)
        for son in sorted(set(folder.glob("*.SON")) | set(folder.glob("*.son"))):
            try:
                b = read_son(son, sample_spacing_m=1.0)
            except ValueError:
                continue
            if int(b.n_samples.max(initial=0)) == 0:
                raise MissingAmplitudeError(f"{son}: no echo-amplitude samples in its {b.n_pings} pings (every "
                                            f"record's sample count, tag 0xA0, is 0)") from None
        raise e from None
    return rec


def read_bottom_echoes(paths, *, amplitude: str = "auto", db_per_count: float = DB_PER_COUNT,
                       beams=None, **detect) -> dict:
    """Bottom echoes of Humminbird recordings (``.DAT``, ``.SON`` folder) and jaxfusion logs with
    ``echoes``, per beam / sensor, pooled over ``paths`` by name.

    Args:
        paths: recordings and logs.
        amplitude: ``"auto"`` (Humminbird counts as dB, log samples linear), ``"db"``, ``"linear"``.
        db_per_count: dB per count for ``"db"``.
        beams: names to keep (Humminbird ``.SON`` stems or log sensor ids); None keeps the down
            beams of a Humminbird recording (``B000``, ``B001``, ``B004``) and every log sensor
            with echoes.
        **detect: passed to :func:`detect_bottom_echoes`.

    Returns:
        ``{name: BottomEchoes}`` in name order.

    Raises:
        MissingAmplitudeError: naming the file for a recording or log with no echo samples.
        ValueError: naming the file for one that cannot be read, or ``beams`` naming none.
    """
    if amplitude not in ("auto", "db", "linear"):
        raise ValueError(f"amplitude must be 'auto', 'db' or 'linear', got {amplitude!r}")
    found: dict[str, dict] = {}

    def add(name, src, det, freq, water, kind):
        g = found.setdefault(name, {"sources": [], "dets": [], "freq": [], "water": water, "kind": kind})
        g["sources"].append(src)
        g["dets"].append(det)
        if freq:
            g["freq"].append(freq)

    for path in paths:
        p = pathlib.Path(path)
        if not p.exists():
            raise ValueError(f"{p}: no such recording or log")
        if is_log(p):
            _log_echoes(p, add, amplitude, db_per_count, beams, detect)
            continue
        rec = _humminbird_beams(p)
        water = None
        if rec.header is not None:
            water = {"fresh": "fresh", "deep salt": "salt", "shallow salt": "salt"}.get(rec.header["water_type"])
        kind = "db" if amplitude == "auto" else amplitude
        for stem, b in sorted(rec.beams.items()):
            if (beams is None and b.beam not in (0, 1, 4)) or (beams is not None and stem not in beams):
                continue
            if int(b.n_samples.max(initial=0)) == 0:
                raise MissingAmplitudeError(f"{b.path}: no echo-amplitude samples in its {b.n_pings} pings (every "
                                            f"record's sample count, tag 0xA0, is 0)")
            det = detect_bottom_echoes(b.amplitude, b.mask, b.sample_spacing_m, depth_m=b.depth_m, amplitude=kind,
                                       db_per_count=db_per_count, **detect)
            freq = float(np.median(b.frequency_hz)) if np.any(b.frequency_hz > 0) else None
            add(stem, b.path, det, freq, water, kind)
    if beams is not None:
        missing = [b for b in beams if b not in found]
        if missing:
            raise ValueError(f"beams names {missing}, which no recording holds (found {sorted(found)})")
    out = {}
    for name in sorted(found):
        g = found[name]
        freq = float(np.median(g["freq"])) if g["freq"] else None
        out[name] = _collect(name, g["sources"], g["dets"], frequency_hz=freq, water_type=g["water"],
                             amplitude=g["kind"], db_per_count=db_per_count)
    return out


def _log_echoes(p, add, amplitude, db_per_count, beams, detect):
    from jaxfusion.io.log import open_log

    log = open_log(p)
    ech = log.read("echoes")
    if len(ech) == 0:
        raise MissingAmplitudeError(f"{p}: no echo profiles (its echoes table is empty); calibrate underwater "
                                    f"needs the sonar's echo-amplitude samples")
    md = log.metadata
    kind = "linear" if amplitude == "auto" else amplitude
    water = md.get("water_type") if md.get("water_type") in ("fresh", "salt") else None
    for sid in sorted(set(ech.sensor_id.tolist())):
        if beams is not None and sid not in beams:
            continue
        rows = np.flatnonzero(ech.sensor_id == sid)
        lens = ech.offsets[rows + 1] - ech.offsets[rows]
        if int(lens.max(initial=0)) == 0:
            raise MissingAmplitudeError(f"{p}: sensor {sid!r} has {len(rows)} echo profiles with no samples")
        sp = np.unique(ech.spacing[rows])
        if sp.size != 1 or not sp[0] > 0:
            raise ValueError(f"{p}: sensor {sid!r} changes its sample spacing ({sp[:3]} m); calibrate needs one")
        width = int(lens.max())
        prof = np.zeros((len(rows), width), np.float64)
        mask = np.zeros((len(rows), width), bool)
        for i, r in enumerate(rows):
            x = ech.profile(int(r))
            prof[i, :x.size] = x
            mask[i, :x.size] = True
        det = detect_bottom_echoes(prof, mask, float(sp[0]), amplitude=kind, db_per_count=db_per_count, **detect)
        per = md.get("sensors", {}).get(sid, {}) if isinstance(md.get("sensors"), dict) else {}
        freq = per.get("frequency_hz", md.get("frequency_hz"))
        freq = float(freq) if isinstance(freq, (int, float)) and freq > 0 else None
        add(sid, p, det, freq, water, kind)


# ---------------------------------------------------------------------------------------------
# fit


@eqx.filter_jit
def _solve(u0, X, y, rtol, atol, max_steps):
    def resid(u, args):
        xx, yy = args
        return yy - xx @ u

    sol = optx.least_squares(resid, optx.LevenbergMarquardt(rtol=rtol, atol=atol), u0, args=(X, y),
                             max_steps=max_steps, throw=False)
    return sol.value, result_code(sol), jnp.asarray(sol.stats["num_steps"], jnp.int32)


def _design(range_m, order):
    r = np.asarray(range_m, np.float64)
    k = np.asarray(order, np.float64)
    return np.stack([np.ones_like(r), -k, -10.0 * np.log10(r), -2.0 * r], axis=1)


def _covariance(X, res):
    """``sigma^2 (X^T X)^+`` and the null space of ``X`` (columns scaled to unit norm first, so
    the units of the parameters do not decide what is singular)."""
    k, p = X.shape
    scale = np.linalg.norm(X, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    xs = X / scale
    w, v = np.linalg.eigh(xs.T @ xs)
    good = w > 1e-10 * max(float(w.max()), 1e-300)
    inv = (v[:, good] / w[good]) @ v[:, good].T
    sigma2 = float(np.sum(res ** 2) / max(k - int(good.sum()), 1))
    cov = sigma2 * inv / np.outer(scale, scale)
    null = v[:, ~good] / scale[:, None]  # directions (in parameter space) the data do not see
    return cov, null, sigma2


def _se(cov, null, g):
    g = np.asarray(g, np.float64)
    if null.size:
        # g . u must be unchanged along every null direction u
        load = np.abs(g @ null) / (np.linalg.norm(g) * np.linalg.norm(null, axis=0) + 1e-300)
        if np.any(load > 1e-6):
            return math.nan
    return math.sqrt(max(float(g @ cov @ g), 0.0))


@dataclasses.dataclass(frozen=True)
class EchoFit:
    """The fit of one beam.

    Attributes:
        name: the beam / sensor.
        fit: :class:`calib.FitResult` of ``(SL, BL, n, a)`` (standard errors NaN where the data
            do not see a parameter).
        fit_fixed: the fit with the absorption held at the Francois-Garrison value (``None``
            where the absorption is identified).
        rows: the report table, ``[{"parameter", "value", "stderr", "unit", "identified",
            "why"}, ...]``.
        fg_db_per_m: the Francois-Garrison absorption (dB/m) at ``conditions``.
        conditions: ``{"frequency_hz", "frequency_from", "temperature_c", "salinity_ppt",
            "salinity_from", "depth_m"}``.
        echoes: the :class:`BottomEchoes` fitted.
        rms_db: residual RMS (dB).
        notes: lines for the report (units, clipping, what is and is not identified).
    """

    name: str
    fit: FitResult
    fit_fixed: FitResult | None
    rows: list
    fg_db_per_m: float
    conditions: dict
    echoes: BottomEchoes
    rms_db: float
    notes: list

    @property
    def ok(self) -> bool:
        fits = [self.fit] + ([self.fit_fixed] if self.fit_fixed is not None else [])
        return all(bool(np.all(f.ok)) for f in fits)

    def row(self, name: str) -> dict:
        for r in self.rows:
            if r["parameter"] == name:
                return r
        raise ValueError(f"name must be one of {[r['parameter'] for r in self.rows]}, got {name!r}")


def _lm(X, y, *, rtol, atol, max_steps):
    u0 = np.zeros(X.shape[1])
    u0[0] = float(np.median(y))
    # zero rows change no least-squares solution: pad to a power of two so that recordings of
    # different lengths share one compilation
    pad = max(4096, 1 << int(math.ceil(math.log2(max(len(y), 1))))) - len(y)
    X = np.concatenate([X, np.zeros((pad, X.shape[1]))])
    y = np.concatenate([y, np.zeros(pad)])
    with jax.enable_x64(True):
        u, code, steps = _solve(jnp.asarray(u0, jnp.float64), jnp.asarray(X, jnp.float64),
                                jnp.asarray(y, jnp.float64), float(rtol), float(atol), int(max_steps))
        return np.asarray(u, np.float64), int(code), int(steps)


def francois_garrison_db_per_m(frequency_hz: float, temperature_c: float, salinity_ppt: float,
                               depth_m: float = 0.0) -> float:
    """The Francois-Garrison one-way absorption (dB/m) as a host float."""
    from jaxfusion.underwater.acoustics import FrancoisGarrison

    return float(FrancoisGarrison(float(frequency_hz), temperature_c=float(temperature_c),
                                  salinity_ppt=float(salinity_ppt), depth_m=float(depth_m)).db_per_m())


def fit_bottom_echoes(echoes: BottomEchoes, *, temperature_c: float | None = None,
                      salinity_ppt: float | None = None, frequency_hz: float | None = None,
                      rtol: float = 1e-10, atol: float = 1e-10, max_steps: int = 100) -> EchoFit:
    """Fit ``(SL, BL, n, a)`` to ``echoes`` (see the module docs) and judge what is identified.

    Args:
        echoes: from :func:`read_bottom_echoes` or :func:`detect_bottom_echoes`.
        temperature_c: water temperature (default :data:`DEFAULT_TEMPERATURE_C`).
        salinity_ppt: salinity (default: from the recording's water type, fresh
            :data:`FRESH_SALINITY_PPT` where it gives none).
        frequency_hz: overrides the recording's frequency (default: the recording's, else
            :data:`DEFAULT_FREQUENCY_HZ`).
        rtol, atol, max_steps: Levenberg-Marquardt settings.

    Raises:
        MissingAmplitudeError: naming the beam when fewer than 5 echoes were found.
        ValueError: naming the argument for a non-finite temperature, a negative salinity or a
            non-positive frequency.
    """
    t = DEFAULT_TEMPERATURE_C if temperature_c is None else float(temperature_c)
    if not math.isfinite(t):
        raise ValueError(f"temperature_c must be finite, got {temperature_c!r}")
    if salinity_ppt is not None:
        sal, sal_from = float(salinity_ppt), "given"
    elif echoes.water_type == "salt":
        sal, sal_from = SEA_SALINITY_PPT, "the recording's water type (salt)"
    else:
        sal = FRESH_SALINITY_PPT
        sal_from = "the recording's water type (fresh)" if echoes.water_type == "fresh" else "default (fresh water)"
    if not (math.isfinite(sal) and sal >= 0):
        raise ValueError(f"salinity_ppt must be >= 0, got {salinity_ppt!r}")
    if frequency_hz is not None:
        f, f_from = float(frequency_hz), "given"
    elif echoes.frequency_hz:
        f, f_from = float(echoes.frequency_hz), "the recording"
    else:
        f, f_from = DEFAULT_FREQUENCY_HZ, "default"
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"frequency_hz must be > 0, got {frequency_hz!r}")
    k = echoes.range_m.size
    if k < 5 or int((echoes.order == 1).sum()) < 3:
        raise MissingAmplitudeError(
            f"{', '.join(echoes.sources)}: beam {echoes.name}: only {int((echoes.order == 1).sum())} usable bottom "
            f"echoes in {echoes.n_pings} pings ({echoes.n_no_bottom} without a bottom echo above the water column, "
            f"{echoes.n_clipped} clipped); need at least 3 and 5 echoes in all")
    r, y, kk = echoes.range_m, echoes.level_db, echoes.order
    d_med = float(np.median(r[kk == 1]))
    fg = francois_garrison_db_per_m(f, t, sal, d_med)
    X = _design(r, kk)
    u, code, steps = _lm(X, y, rtol=rtol, atol=atol, max_steps=max_steps)
    res = y - X @ u
    cov, null, sigma2 = _covariance(X, res)
    se = np.array([_se(cov, null, np.eye(4)[i]) for i in range(4)])
    fit = FitResult(names=PARAM_NAMES, units=PARAM_UNITS, params=jnp.asarray(u, jnp.float32),
                    stderr=jnp.asarray(se, jnp.float32), result=jnp.int32(code), steps=jnp.int32(steps),
                    loss=jnp.float32(0.5 * float(np.sum(res ** 2))), n=jnp.int32(k))
    conditions = {"frequency_hz": f, "frequency_from": f_from, "temperature_c": t, "salinity_ppt": sal,
                  "salinity_from": sal_from, "depth_m": d_med}
    lo, hi = echoes.depth_span_m
    rows = []

    def add(name, value, stderr, unit, ok, why):
        rows.append({"parameter": name, "value": float(value), "stderr": float(stderr), "unit": unit,
                     "identified": bool(ok), "why": why})

    def judge(name, value, stderr, unit):
        lim = IDENTIFIED_SE[name]
        ok = math.isfinite(stderr) and stderr < lim
        why = (f"SE < {lim:g}{' ' + unit if unit else ''}" if ok else
               ("the data do not separate it (singular)" if not math.isfinite(stderr) else
                f"SE {stderr:.3g} >= {lim:g}{' ' + unit if unit else ''}"))
        add(name, value, stderr, unit, ok, why)
        return ok

    sl_ok = judge("source_level_db", u[0], se[0], "dB")
    bl_ok = judge("bottom_loss_db", u[1], se[1], "dB")
    judge("spreading_n", u[2], se[2], "")
    a, sa = float(u[3]), float(se[3])
    a_ok = math.isfinite(sa) and sa < abs(a) and sa < fg
    if a_ok:
        why = f"SE < |value| and < Francois-Garrison {fg:.3g} dB/m"
    elif not math.isfinite(sa):
        why = "the data do not separate it (singular)"
    else:
        why = (f"SE {sa:.3g} dB/m >= " + ("Francois-Garrison " + f"{fg:.3g} dB/m" if sa >= fg else f"|value| {abs(a):.3g}")
               + f": the depth span {lo:.1f}-{hi:.1f} m is too small to measure absorption")
    add("absorption_db_per_m", a, sa, "dB/m", a_ok, why)
    g_l1 = np.array([1.0, -1.0, 0.0, 0.0])
    judge("echo_level_1m_db", g_l1 @ u, _se(cov, null, g_l1), "dB")
    g_rl = np.array([0.0, 0.0, 10.0 * math.log10(2.0), 2.0 * d_med * math.log(2.0)])
    judge("range_loss_db_per_doubling", g_rl @ u, _se(cov, null, g_rl), "dB")
    c = 10.0 ** (-u[1] / 10.0)
    c_se = c * math.log(10.0) / 10.0 * se[1] if math.isfinite(se[1]) else math.nan
    c_ok = bl_ok and 0.0 < c <= 1.0
    near = nearest_materials(min(c, 1.0), 1)[0] if math.isfinite(c) else ("-", math.nan)
    if c_ok:
        why_c = f"nearest Table 2 material {near[0]} ({near[1]:+.2f})"
    elif not bl_ok:
        why_c = "needs the bottom loss, which is not identified" + (
            " (no surface multiples: only SL - BL is seen)" if echoes.n_second == 0 else "")
    else:
        why_c = f"|C| = {c:.3g} > 1 is unphysical (gain or TVG differ between the echoes)"
    add("reflection_c", c, c_se, "", c_ok, why_c)
    if code != 0:
        for r in rows:
            r["identified"], r["why"] = False, f"the fit failed ({fit.messages()[0].split(':')[0]})"
    fit_fixed = None
    if not a_ok:
        Xf, yf = X[:, :3], y - X[:, 3] * fg
        # solved with the absorption column zeroed (it stays at 0): one compilation for both fits
        uf, codef, stepsf = _lm(np.concatenate([Xf, np.zeros((k, 1))], 1), yf, rtol=rtol, atol=atol,
                                max_steps=max_steps)
        uf = uf[:3]
        resf = yf - Xf @ uf
        covf, nullf, _ = _covariance(Xf, resf)
        sef = np.array([_se(covf, nullf, np.eye(3)[i]) for i in range(3)])
        fit_fixed = FitResult(names=PARAM_NAMES[:3], units=PARAM_UNITS[:3], params=jnp.asarray(uf, jnp.float32),
                              stderr=jnp.asarray(sef, jnp.float32), result=jnp.int32(codef),
                              steps=jnp.int32(stepsf), loss=jnp.float32(0.5 * float(np.sum(resf ** 2))),
                              n=jnp.int32(k))
        lim = IDENTIFIED_SE["spreading_n"]
        okn = math.isfinite(sef[2]) and sef[2] < lim and codef == 0
        add("spreading_n_at_fg_absorption", uf[2], sef[2], "", okn,
            f"with the absorption held at Francois-Garrison {fg:.3g} dB/m" + ("" if okn else f"; SE >= {lim:g}"))
    notes = _notes(echoes, sl_ok, a_ok, fg, conditions)
    if echoes.amplitude == "db" and math.isfinite(c):
        notes.append(f"BL, and with it C, is in the assumed dB per count: at twice that scale |C| would be "
                     f"|C|^2 = {c * c:.3g}, at half sqrt|C| = {math.sqrt(c):.3g}")
    if fit_fixed is not None:
        nf, sf = float(np.asarray(fit_fixed.params)[2]), float(np.asarray(fit_fixed.stderr)[2])
        gap = abs(nf - float(u[2]))
        if math.isfinite(se[2]) and gap > 2.0 * math.hypot(se[2], sf):
            notes.append(f"the spreading depends on the absorption assumed ({u[2]:.3g} with it free, {nf:.3g} at "
                         f"Francois-Garrison): the level's curvature with depth is not what spreading and the "
                         f"water's absorption predict (a TVG, clutter, or a bottom that changes with depth)")
    return EchoFit(name=echoes.name, fit=fit, fit_fixed=fit_fixed, rows=rows, fg_db_per_m=fg, conditions=conditions,
                   echoes=echoes, rms_db=math.sqrt(float(np.mean(res ** 2))), notes=notes)


def _notes(e: BottomEchoes, sl_ok, a_ok, fg, cond):
    out = []
    lo, hi = e.depth_span_m
    out.append(f"{e.n_pings} pings: {int((e.order == 1).sum())} bottom echoes over {lo:.2f}-{hi:.2f} m and "
               f"{e.n_second} surface multiples fitted; {e.n_no_bottom} pings without a bottom echo, "
               f"{e.n_clipped} clipped at the samples' ceiling {e.clip_level if e.clip_level is not None else '-'}")
    if e.n_clipped > 0.25 * max(e.n_pings - e.n_no_bottom, 1):
        out.append(f"{e.n_clipped} of {e.n_pings - e.n_no_bottom} bottom echoes are clipped: the ones left are the "
                   f"weaker echoes, so the levels (SL, n, a) are biased; the multiples' ratio (C) less so")
    if e.amplitude == "db":
        out.append(f"units: uncalibrated counts taken as proportional to dB at {e.db_per_count:.4f} dB per count "
                   f"(PyHum's convention, an assumption); SL is relative (receiver gain unknown); the unit's TVG is "
                   f"unknown, so n and a are spreading and absorption net of it")
    else:
        out.append("units: linear echo strength in the sensor's units; SL is relative to them")
    out.append(f"Francois-Garrison at {cond['frequency_hz'] / 1e3:g} kHz ({cond['frequency_from']}), "
               f"{cond['temperature_c']:g} deg C, {cond['salinity_ppt']:g} ppt ({cond['salinity_from']}): "
               f"{fg:.4g} dB/m" + ("" if a_ok else "; the fitted absorption is not identified and is not reported "
                                  "as known"))
    return out


# ---------------------------------------------------------------------------------------------
# report and params


def underwater_report(fits) -> list[str]:
    """Lines of the report: per beam a table (parameter, value, SE, identified?), the notes and
    the optimistix result."""
    lines = []
    for ef in fits:
        lines.append(f"== beam {ef.name} ({', '.join(ef.echoes.sources)}) ==")
        lines.append(f"{'parameter':<30} {'value':>10} {'SE':>10}  {'unit':<5} identified?")
        for r in ef.rows:
            v = f"{r['value']:.4g}" if math.isfinite(r["value"]) else "-"
            e = f"{r['stderr']:.3g}" if math.isfinite(r["stderr"]) else "-"
            shown = v if r["identified"] else f"({v})"
            lines.append(f"{r['parameter']:<30} {shown:>10} {e:>10}  {r['unit']:<5} "
                         f"{'yes' if r['identified'] else 'NO'}: {r['why']}")
        lines += ["  " + n for n in ef.notes]
        lines.append(f"  residual RMS {ef.rms_db:.2f} dB")
        steps = int(np.asarray(ef.fit.steps))
        lines.append(f"  optimistix LevenbergMarquardt: {ef.fit.messages()[0]} ({steps} steps)"
                     + ("" if ef.fit_fixed is None else
                        f"; with absorption fixed: {ef.fit_fixed.messages()[0]} ({int(np.asarray(ef.fit_fixed.steps))} steps)"))
    return lines


def underwater_failures(ef: EchoFit) -> list[str]:
    """One line per failed fit of ``ef``: optimistix's message and the parameters at failure."""
    out = []
    for what, f in (("full", ef.fit), ("absorption fixed", ef.fit_fixed)):
        if f is None or bool(np.all(f.ok)):
            continue
        at = ", ".join(f"{n}={float(v):.6g}" for n, v in zip(f.names, np.asarray(f.params)))
        out.append(f"beam {ef.name}: fit ({what}) failed: {f.messages()[0]}; parameters at failure: {at}")
    return out


def underwater_params_doc(fits, inputs: dict) -> dict:
    """The calibration dict (:func:`calib.save_params` layout) of the fits of several beams.

    ``underwater.absorption_db_per_m`` is the fitted absorption where it is identified, else
    the Francois-Garrison value (``absorption_from`` says which); ``underwater.reflection``
    holds the nearest Table 2 material with the fitted ``|C|`` only where ``C`` is identified.
    The top-level figures come from the beam with the most echoes (``beam`` names it); every
    beam's are under ``underwater.beams``.
    """
    beams = {}
    for ef in fits:
        rows = {r["parameter"]: r for r in ef.rows}
        a = rows["absorption_db_per_m"]
        c = rows["reflection_c"]
        b = {"absorption_db_per_m": a["value"] if a["identified"] else ef.fg_db_per_m,
             "absorption_from": "fit" if a["identified"] else "francois_garrison",
             "francois_garrison_db_per_m": ef.fg_db_per_m, "conditions": ef.conditions,
             "table": ef.rows, "notes": ef.notes, "rms_db": ef.rms_db,
             "echoes": {"pings": ef.echoes.n_pings, "bottom": int((ef.echoes.order == 1).sum()),
                        "multiples": ef.echoes.n_second, "no_bottom": ef.echoes.n_no_bottom,
                        "clipped": ef.echoes.n_clipped, "depth_span_m": list(ef.echoes.depth_span_m),
                        "amplitude": ef.echoes.amplitude, "db_per_count": ef.echoes.db_per_count,
                        "clip_level": ef.echoes.clip_level, "sources": list(ef.echoes.sources)}}
        for n in ("source_level_db", "spreading_n", "echo_level_1m_db"):
            b[n] = rows[n]["value"] if rows[n]["identified"] else None
        if c["identified"]:
            name, _ = nearest_materials(c["value"], 1)[0]
            b["reflection"] = {name: c["value"]}
        beams[ef.name] = b
    main = max(fits, key=lambda ef: (ef.echoes.range_m.size, ef.name)).name if fits else None
    top = {k: v for k, v in beams[main].items() if k in ("absorption_db_per_m", "absorption_from", "reflection",
                                                          "source_level_db", "spreading_n")} if main else {}
    fit_json = {}
    for ef in fits:
        fit_json[f"underwater_{ef.name}"] = ef.fit.to_json()
        if ef.fit_fixed is not None:
            fit_json[f"underwater_{ef.name}_absorption_fixed"] = ef.fit_fixed.to_json()
    return {"underwater": {**top, "beam": main, "beams": beams}, "fits": fit_json,
            "calibration": {"kind": "underwater", "from": "recordings", "inputs": inputs}}


def calibrate_underwater_recordings(paths, *, temperature_c=None, salinity_ppt=None, frequency_hz=None, amplitude="auto",
                         db_per_count=DB_PER_COUNT, beams=None, max_steps: int = 100) -> list[EchoFit]:
    """Read ``paths`` (:func:`read_bottom_echoes`) and fit every beam (:func:`fit_bottom_echoes`)."""
    db_per_count = DB_PER_COUNT if db_per_count is None else float(db_per_count)
    echoes = read_bottom_echoes(paths, amplitude=amplitude, db_per_count=db_per_count, beams=beams)
    if not echoes:
        raise MissingAmplitudeError(f"{', '.join(str(p) for p in paths)}: no down-looking beam with echo samples")
    return [fit_bottom_echoes(e, temperature_c=temperature_c, salinity_ppt=salinity_ppt, frequency_hz=frequency_hz,
                              max_steps=max_steps) for e in echoes.values()]


# ---------------------------------------------------------------------------------------------
# simulation (known truth, for tests and demos)


def simulate_echo_profiles(depth_m, *, spacing_m: float, n_samples: int, source_level_db: float,
                           spreading_n: float, absorption_db_per_m: float, reflection_c: float,
                           speckle_db: float = 0.5, noise_floor_db: float | None = None, pulse_m: float = 0.1,
                           tail_m: float = 0.1, seed: int = 0) -> np.ndarray:
    """``(P, n_samples)`` linear echo profiles with a bottom echo at each ``depth_m`` and its
    surface multiple at twice it, at the levels of the module's model, with log-normal speckle
    of ``speckle_db`` dB per echo, an echo flat over ``pulse_m`` from its range (the pulse
    length) that then decays over ``tail_m``,
    and exponential water-column noise of mean ``10^(noise_floor_db / 10)`` (default 40 dB
    below the weakest echo)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 16]))
    d = np.asarray(depth_m, np.float64)
    r = np.arange(int(n_samples)) * float(spacing_m)
    out = np.zeros((d.size, r.size))
    lv = []
    for k in (1, 2):
        lvl = (source_level_db + 10.0 * k * math.log10(abs(reflection_c)) - 10.0 * spreading_n * np.log10(k * d)
               - 2.0 * absorption_db_per_m * k * d + rng.normal(0.0, speckle_db, d.size))
        lv.append(lvl)
        x = r[None, :] - k * d[:, None]
        shape = np.where(x < 0, 0.0, np.exp(-np.maximum(x - pulse_m, 0.0) / float(tail_m)))
        out += 10.0 ** (lvl[:, None] / 10.0) * shape
    floor = (min(float(np.min(lv[0])), float(np.min(lv[1]))) - 40.0) if noise_floor_db is None else noise_floor_db
    out += rng.exponential(10.0 ** (floor / 10.0), out.shape)
    return out


__all__ = ["DB_PER_COUNT", "DEFAULT_TEMPERATURE_C", "FRESH_SALINITY_PPT", "SEA_SALINITY_PPT", "DEFAULT_FREQUENCY_HZ",
           "IDENTIFIED_SE", "MissingAmplitudeError", "BottomEchoes", "EchoFit", "detect_bottom_echoes",
           "read_bottom_echoes", "fit_bottom_echoes", "francois_garrison_db_per_m", "underwater_report", "underwater_failures",
           "underwater_params_doc", "calibrate_underwater_recordings", "simulate_echo_profiles", "is_log"]
