"""Depth logs: NMEA-0183 text (``pynmea2``) and canboat NMEA-2000 CSV.

NMEA-0183 (:func:`read_nmea_depths`): ``DBT`` (depth below transducer), ``DBS`` (depth below
surface) and ``DPT`` (depth below transducer + transducer offset) give depths; ``GGA``, ``GLL``
and ``RMC`` give positions (only those flagged valid: GGA quality > 0, GLL / RMC status ``A``);
``GGA``, ``GLL``, ``RMC`` and ``ZDA`` give the UTC time of day; ``HDT``, ``HDG`` and ``HDM`` the
heading (only its changes matter, for the straight-segment filter, so magnetic is fine).  Every
checksum present is verified: a line whose checksum does not match is
skipped and listed with its 1-based line number.  Many loggers write no checksum at all: such a
line is read and counted (``n_no_checksum``).  A depth sentence whose depth fields are empty is
the sounder's "no bottom": it is kept as a sounding with ``valid`` False and a NaN depth, never
read as a depth.  Proprietary sentences (``$P...``) are skipped and counted per sentence type
(``proprietary``: ``{"PGRME": 12, ...}``).  Each depth is paired with the
*latest* position and time seen *before* it in the file (a log rarely interleaves them exactly);
a depth with no earlier position has NaN coordinates and ``has_position`` False.

Depth reference.  DPT field 2 is the transducer offset: positive is the distance from the
transducer up to the waterline, negative the distance down to the keel.  The depth a terrain
uses (:meth:`DepthFixes.reference_depth_m`) is the depth below the *waterline* where the log says
it: DPT (and PGN 128267) with a positive offset (depth + offset), and DBS; otherwise the depth
below the transducer (DBT, DPT without an offset, or with a negative, keel offset, which says
nothing about the waterline and is not applied).  ``reference`` says which, sounding by sounding.
An offset that is not a finite number (``inf``, ``nan``, text) is damage: the line is skipped,
listed and counted (``n_bad_offset``).  Sounders often send DBT, DPT and DBS for the same ping:
:meth:`DepthFixes.one_per_fix` keeps one kind per fix (the soundings between two position or time
sentences): a valid depth over a "no bottom", below the waterline over below the transducer,
then DPT over DBS over DBT.

NMEA-2000 (:func:`read_n2k_depths`): canboat / Actisense "plain" CSV lines
``ISO-time,prio,PGN,src,dst,len,byte,byte,...``; PGN 128267 *Water Depth* (SID u8, depth u32
in 0.01 m, offset i16 in 0.001 m, range u8) and PGN 129025 *Position, Rapid Update* (latitude,
longitude i32 in 1e-7 deg), all little-endian; "not available" sentinels (all ones) are dropped.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import pathlib
import re

import numpy as np
import pynmea2

_FT = 0.3048
_HAS_CHECKSUM = re.compile(r"\*[0-9A-Fa-f]{2}$")
_FATHOM = 1.8288


@dataclasses.dataclass(frozen=True)
class DepthFixes:
    """Depth soundings paired with the latest position.  ``K`` soundings.

    Attributes:
        depth_m: ``(K,)`` float64 depth as sent (m): below the transducer (DBT, DPT, 128267) or
            below the surface (DBS); :meth:`reference_depth_m` applies the offsets.
        offset_m: ``(K,)`` float64 transducer offset (m; DPT / PGN 128267: positive = transducer
            to waterline, negative = transducer to keel), NaN where the sentence has none.
        latitude_deg, longitude_deg: ``(K,)`` float64 latest position before the sounding (deg),
            NaN where none yet.
        has_position: ``(K,)`` bool.
        time_s: ``(K,)`` float64, NMEA-0183: latest UTC time of day (s since midnight) before
            the sounding, NaN where none; NMEA-2000: Unix time (s) of the depth message.
        line: ``(K,)`` int, 1-based line number of each sounding.
        kind: ``(K,)`` str, ``"DBT"``, ``"DPT"`` or ``"128267"``.
        n_lines: number of lines read.
        n_bad_checksum: number of lines skipped for a wrong checksum.
        skipped: ``[(line_number, reason), ...]`` for every line that was not used because it
            was malformed (bad checksum, unparsable); unrelated sentence types are ignored
            silently.
        valid: ``(K,)`` bool, False where the sounder reported no bottom (empty depth).
        n_no_checksum: lines read that carry no checksum.
        proprietary: ``{sentence type: count}`` of the proprietary sentences skipped.
        fix: ``(K,)`` int, line number of the latest position or time sentence before the
            sounding (0: none yet); soundings sharing it belong to one fix.
        n_bad_position: soundings whose latest position lay off the globe (|lat| > 90 or
            |lon| > 180: an N/A marker or damage), read without a position.
        n_time_backwards: places where the time goes back (damage or reordered lines; a time of
            day that wraps at midnight is not counted).
        heading_deg: ``(K,)`` float64 latest HDT / HDG / HDM heading (deg) before the sounding,
            NaN where none.
        n_bad_offset: DPT lines skipped for a transducer offset that is not a finite number.
    """

    depth_m: np.ndarray
    offset_m: np.ndarray
    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    has_position: np.ndarray
    time_s: np.ndarray
    line: np.ndarray
    kind: np.ndarray
    n_lines: int
    n_bad_checksum: int
    skipped: list
    valid: np.ndarray | None = None
    n_no_checksum: int = 0
    proprietary: dict = dataclasses.field(default_factory=dict)
    fix: np.ndarray | None = None
    heading_deg: np.ndarray | None = None
    n_bad_offset: int = 0
    n_bad_position: int = 0
    n_time_backwards: int = 0

    def __post_init__(self):
        if self.valid is None:
            object.__setattr__(self, "valid", np.ones(self.depth_m.shape, bool))
        if self.fix is None:
            object.__setattr__(self, "fix", np.arange(1, len(self.depth_m) + 1, dtype=np.int64))
        if self.heading_deg is None:
            object.__setattr__(self, "heading_deg", np.full(self.depth_m.shape, np.nan))

    @property
    def offset_applied(self) -> np.ndarray:
        """``(K,)`` bool: a positive (transducer to waterline) offset is added to the depth."""
        return np.isfinite(self.offset_m) & (self.offset_m > 0) & (self.kind != "DBS")

    @property
    def keel_offset(self) -> np.ndarray:
        """``(K,)`` bool: a negative (transducer to keel) offset, not applied."""
        return np.isfinite(self.offset_m) & (self.offset_m < 0)

    @property
    def reference(self) -> np.ndarray:
        """``(K,)`` str, what :meth:`reference_depth_m` is measured from: ``"waterline"`` (DBS,
        or an offset applied) or ``"transducer"``."""
        w = self.offset_applied | (self.kind == "DBS")
        return np.where(w, "waterline", "transducer")

    def reference_depth_m(self) -> np.ndarray:
        """``(K,)`` depth (m) below :attr:`reference`: the depth plus a positive offset."""
        return np.where(self.offset_applied, self.depth_m + np.where(self.offset_applied, self.offset_m, 0.0),
                        self.depth_m)

    def one_per_fix(self) -> tuple["DepthFixes", int]:
        """Keep one kind of depth sentence per fix (see the module docstring for the order).

        Returns:
            ``(fixes, n_dropped)``: the soundings kept, in file order, and how many were dropped.
        """
        order = {"DPT": 0, "128267": 0, "DBS": 1, "DBT": 2}
        rank = (~self.valid).astype(np.int64) * 100 + (self.reference != "waterline") * 10 + \
            np.array([order.get(str(k), 3) for k in self.kind], np.int64)
        best = {}
        for f, r, k in zip(self.fix.tolist(), rank.tolist(), self.kind.tolist()):
            if f not in best or r < best[f][0]:
                best[f] = (r, k)
        keep = np.array([best[f][1] == k for f, k in zip(self.fix.tolist(), self.kind.tolist())], bool)
        return self.select(keep), int(np.sum(~keep))

    def __len__(self) -> int:
        return int(self.depth_m.shape[0])

    def with_position(self) -> "DepthFixes":
        """Only the soundings that have a position."""
        return self.select(self.has_position)

    def select(self, k) -> "DepthFixes":
        """The soundings where the ``(K,)`` bool mask ``k`` is True."""
        return dataclasses.replace(
            self, depth_m=self.depth_m[k], offset_m=self.offset_m[k],
            latitude_deg=self.latitude_deg[k], longitude_deg=self.longitude_deg[k],
            has_position=self.has_position[k], time_s=self.time_s[k], line=self.line[k],
            kind=self.kind[k], valid=self.valid[k], fix=self.fix[k], heading_deg=self.heading_deg[k])


def _seconds(t) -> float:
    if t is None:
        return float("nan")
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond * 1e-6


def _num(v) -> float:
    try:
        return float(v) if v not in (None, "") else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def _dbt_metres(data) -> float:
    """Metres from the feet, metres, fathoms fields of a DBT / DBS sentence (metres first)."""
    data = list(data) + [""] * 6
    m = _num(data[2])
    if np.isfinite(m):
        return m
    f = _num(data[0])
    if np.isfinite(f):
        return f * _FT
    return _num(data[4]) * _FATHOM


def _offset(text) -> float:
    """A DPT offset field: NaN when empty; ValueError when not a finite number."""
    t = (text or "").strip()
    if not t:
        return float("nan")
    try:
        v = float(t)
    except ValueError:
        v = float("nan")
    if not np.isfinite(v):
        raise ValueError(f"transducer offset {t!r} is not a finite number")
    return v


#: The deepest sounding a reader accepts (m): the Challenger Deep is about 10,935 m.
MAX_DEPTH_M = 11_000.0


def _build(rows, n_lines, n_bad, skipped, *, time_of_day: bool = False, **extra) -> DepthFixes:
    """The soundings of ``rows`` as :class:`DepthFixes`; a depth below 0 or beyond
    :data:`MAX_DEPTH_M` is damage (dropped, listed in ``skipped``), a position off the globe
    has no position (counted in ``n_bad_position``), and times that go backwards are counted in
    ``n_time_backwards`` (a UTC time of day that falls by more than 12 h is midnight, not
    damage)."""
    kept = []
    for r in rows:
        d = r[0]
        if np.isfinite(d) and not (0.0 <= d <= MAX_DEPTH_M):
            skipped.append((r[5], f"{r[6]}: depth {d:g} m outside [0, {MAX_DEPTH_M:g}]"))
            continue
        kept.append(r)
    rows = kept
    skipped.sort()
    if rows:
        depth, off, lat, lon, t, line, kind, fix, hdg = (list(c) for c in zip(*rows))
    else:
        depth = off = lat = lon = t = line = kind = fix = hdg = []
    lat_a = np.asarray(lat, np.float64)
    lon_a = np.asarray(lon, np.float64)
    off_globe = (np.abs(lat_a) > 90.0) | (np.abs(lon_a) > 180.0)
    lat_a = np.where(off_globe, np.nan, lat_a)
    lon_a = np.where(off_globe, np.nan, lon_a)
    tt = np.asarray(t, np.float64)
    ft = tt[np.isfinite(tt)]
    drop = np.diff(ft) if len(ft) > 1 else np.zeros(0)
    back = (drop < 0) & ~((drop < -43200.0) if time_of_day else np.zeros(drop.shape, bool))
    extra.setdefault("n_bad_position", int(off_globe.sum()))
    extra.setdefault("n_time_backwards", int(back.sum()))
    return DepthFixes(depth_m=np.asarray(depth, np.float64), offset_m=np.asarray(off, np.float64),
                      latitude_deg=lat_a, longitude_deg=lon_a,
                      has_position=np.isfinite(lat_a) & np.isfinite(lon_a),
                      time_s=np.asarray(t, np.float64), line=np.asarray(line, np.int64),
                      kind=np.asarray(kind, dtype="<U6"), n_lines=n_lines, n_bad_checksum=n_bad,
                      skipped=skipped, valid=np.isfinite(np.asarray(depth, np.float64)),
                      fix=np.asarray(fix, np.int64), heading_deg=np.asarray(hdg, np.float64), **extra)


def parse_nmea_lines(lines, *, source: str = "<lines>") -> DepthFixes:
    """Parse an iterable of NMEA-0183 lines; see :func:`read_nmea_depths`."""
    rows = []
    skipped: list[tuple[int, str]] = []
    n_bad = 0
    lat = lon = float("nan")
    tod = float("nan")
    hdg = float("nan")
    fix = 0
    n = 0
    n_no_cs = 0
    n_bad_off = 0
    proprietary: dict[str, int] = {}
    for n, raw in enumerate(lines, start=1):
        text = raw.strip()
        if not text or text[0] not in "$!":
            continue
        if text[0] == "!":  # AIS encapsulation: not ours
            continue
        if text[1:2] == "P":  # proprietary: skipped, counted per sentence type
            kind = text[1:].split(",", 1)[0].split("*", 1)[0]
            proprietary[kind] = proprietary.get(kind, 0) + 1
            continue
        no_cs = not _HAS_CHECKSUM.search(text)
        try:
            msg = pynmea2.parse(text, check=False)
        except pynmea2.ChecksumError as exc:
            n_bad += 1
            skipped.append((n, f"checksum: {exc.args[0]}"))
            continue
        except (pynmea2.ParseError, ValueError, TypeError, AttributeError) as exc:
            skipped.append((n, f"unparsable: {type(exc).__name__}"))
            continue
        n_no_cs += no_cs
        st = getattr(msg, "sentence_type", "")
        try:
            if st in ("GGA", "GLL", "RMC", "ZDA"):
                fix = n
                t = getattr(msg, "timestamp", None)
                if isinstance(t, _dt.time):
                    tod = _seconds(t)
            if st == "GGA" and _num(msg.gps_qual) > 0 and msg.lat and msg.lon or \
                    st in ("GLL", "RMC") and msg.status == "A" and msg.lat and msg.lon:
                bad = _bad_position(msg)
                if bad:
                    skipped.append((n, f"{st}: {bad}"))
                    lat = lon = float("nan")  # the boat is somewhere else now: no stale position
                else:
                    lat, lon = float(msg.latitude), float(msg.longitude)
            elif st in ("HDT", "HDG", "HDM"):
                h = _num(msg.data[0])
                if np.isfinite(h):
                    hdg = h
            elif st in ("DBT", "DBS"):
                d = _dbt_metres(msg.data)
                rows.append((d, float("nan"), lat, lon, tod, n, st, fix, hdg))
            elif st == "DPT":
                try:
                    off = _offset(msg.data[1] if len(msg.data) > 1 else "")
                except ValueError as exc:
                    n_bad_off += 1
                    skipped.append((n, f"DPT: {exc}"))
                    continue
                d = _num(msg.data[0])
                rows.append((d, off, lat, lon, tod, n, "DPT", fix, hdg))
        except (ValueError, TypeError, AttributeError, IndexError) as exc:
            skipped.append((n, f"bad field in {st}: {type(exc).__name__}"))
    _ = source
    return _build(rows, n, n_bad, skipped, time_of_day=True, n_no_checksum=n_no_cs, proprietary=proprietary,
                  n_bad_offset=n_bad_off)


def _bad_position(msg) -> str:
    """Why an NMEA position is damage ("" when it is not): a hemisphere letter that is not
    N/S/E/W, minutes of 60 or more (``ddmm.mm``), or degrees off the globe."""
    lat_s, lon_s = str(msg.lat), str(msg.lon)
    if getattr(msg, "lat_dir", "") not in ("N", "S") or getattr(msg, "lon_dir", "") not in ("E", "W"):
        return f"hemisphere {getattr(msg, 'lat_dir', '')!r}/{getattr(msg, 'lon_dir', '')!r} is not N/S and E/W"
    try:
        lat_m, lon_m = float(lat_s[2:]), float(lon_s[3:])
        lat_d, lon_d = float(lat_s[:2]), float(lon_s[:3])
    except ValueError:
        return f"position {lat_s!r}, {lon_s!r} is not ddmm.mm, dddmm.mm"
    if not (0 <= lat_m < 60 and 0 <= lon_m < 60):
        return f"position {lat_s}, {lon_s} has minutes of 60 or more"
    if lat_d + lat_m / 60 > 90 or lon_d + lon_m / 60 > 180:
        return f"position {lat_s}, {lon_s} is off the globe"
    return ""


def read_nmea_depths(path) -> DepthFixes:
    """Read DBT / DBS / DPT depths from an NMEA-0183 log, each with the latest GGA/GLL/RMC position.

    Undecodable bytes are replaced, never fatal.

    Raises:
        ValueError: naming the file if it does not exist or holds no NMEA sentence at all
            (offset / line 1).
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"path {p} is not a file")
    with p.open("r", encoding="ascii", errors="replace") as fh:
        lines = fh.read().splitlines()
    if not any(ln.lstrip().startswith(("$", "!")) for ln in lines):
        raise ValueError(f"{p}: no NMEA-0183 sentence found (from line 1, byte offset 0)")
    return parse_nmea_lines(lines, source=str(p))


def _iso_to_unix(s: str) -> float:
    s = s.strip()
    if s.endswith("Z"):
        s = s[:-1] + "+00:00"
    t = _dt.datetime.fromisoformat(s)
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.timezone.utc)
    return t.timestamp()


def read_n2k_depths(path) -> DepthFixes:
    """Read PGN 128267 depths and PGN 129025 positions from a canboat "plain" CSV log.

    Each depth is paired with the latest position before it.  ``time_s`` is Unix time (s).
    Malformed lines are skipped and listed with their line numbers (``n_bad_checksum`` is 0:
    the format has no checksum).

    Raises:
        ValueError: naming the file if it does not exist or no line has the canboat layout.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"path {p} is not a file")
    rows = []
    skipped: list[tuple[int, str]] = []
    lat = lon = float("nan")
    fix = 0
    n_ok = 0
    n = 0
    with p.open("r", encoding="ascii", errors="replace") as fh:
        for n, raw in enumerate(fh, start=1):
            parts = raw.strip().split(",")
            if len(parts) < 7:
                if raw.strip():
                    skipped.append((n, "fewer than 7 fields"))
                continue
            try:
                t = _iso_to_unix(parts[0])
                pgn = int(parts[2])
                length = int(parts[5])
                data = bytes(int(h, 16) for h in parts[6:6 + length])
                if len(data) != length:
                    raise ValueError("short payload")
            except ValueError as exc:
                skipped.append((n, f"malformed: {exc}"))
                continue
            n_ok += 1
            if pgn == 129025:
                if length < 8:
                    skipped.append((n, "PGN 129025 shorter than 8 bytes"))
                    continue
                la, lo = np.frombuffer(data[:8], "<i4")
                if la == 0x7FFFFFFF or lo == 0x7FFFFFFF:  # "data not available"
                    continue
                lat, lon = float(la) * 1e-7, float(lo) * 1e-7
                if abs(lat) > 90.0 or abs(lon) > 180.0:
                    skipped.append((n, f"PGN 129025: position {lat:.7f}, {lon:.7f} off the globe"))
                    lat = lon = float("nan")
                    continue
                fix = n
            elif pgn == 128267:
                if length < 7:
                    skipped.append((n, "PGN 128267 shorter than 7 bytes"))
                    continue
                d = int.from_bytes(data[1:5], "little")
                off = int.from_bytes(data[5:7], "little", signed=True)
                if d == 0xFFFFFFFF:
                    continue
                off_m = float("nan") if off == 0x7FFF else off * 1e-3
                rows.append((d * 0.01, off_m, lat, lon, t, n, "128267", fix, float("nan")))
    if n_ok == 0:
        raise ValueError(f"{p}: no canboat CSV line (time,prio,pgn,src,dst,len,bytes) from line 1")
    return _build(rows, n, 0, skipped)


__all__ = ["DepthFixes", "read_nmea_depths", "parse_nmea_lines", "read_n2k_depths", "MAX_DEPTH_M"]
