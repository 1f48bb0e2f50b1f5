"""Depth logs: NMEA-0183 text (``pynmea2``) and canboat NMEA-2000 CSV.

NMEA-0183 (:func:`read_nmea_depths`): ``DBT`` (depth below transducer) and ``DPT`` (depth +
transducer offset) give depths; ``GGA``, ``GLL`` and ``RMC`` give positions (only those flagged
valid: GGA quality > 0, GLL / RMC status ``A``); ``GGA``, ``GLL``, ``RMC`` and ``ZDA`` give the
UTC time of day.  Every checksum present is verified: a line whose checksum does not match is
skipped and listed with its 1-based line number.  Many loggers write no checksum at all: such a
line is read and counted (``n_no_checksum``).  A ``DBT`` / ``DPT`` whose depth fields are empty is
the sounder's "no bottom": it is kept as a sounding with ``valid`` False and a NaN depth, never
read as a depth.  Proprietary sentences (``$P...``) are skipped and counted per sentence type
(``proprietary``: ``{"PGRME": 12, ...}``).  Each depth is paired with the
*latest* position and time seen *before* it in the file (a log rarely interleaves them exactly);
a depth with no earlier position has NaN coordinates and ``has_position`` False.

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
        depth_m: ``(K,)`` float64 depth below the transducer (m).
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

    def __post_init__(self):
        if self.valid is None:
            object.__setattr__(self, "valid", np.ones(self.depth_m.shape, bool))

    def __len__(self) -> int:
        return int(self.depth_m.shape[0])

    def with_position(self) -> "DepthFixes":
        """Only the soundings that have a position."""
        k = self.has_position
        return dataclasses.replace(
            self, depth_m=self.depth_m[k], offset_m=self.offset_m[k],
            latitude_deg=self.latitude_deg[k], longitude_deg=self.longitude_deg[k],
            has_position=self.has_position[k], time_s=self.time_s[k], line=self.line[k],
            kind=self.kind[k], valid=self.valid[k])


def _seconds(t) -> float:
    if t is None:
        return float("nan")
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond * 1e-6


def _num(v) -> float:
    try:
        return float(v) if v not in (None, "") else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def _dbt_metres(msg) -> float:
    m = _num(msg.depth_meters)
    if np.isfinite(m):
        return m
    f = _num(msg.depth_feet)
    if np.isfinite(f):
        return f * _FT
    return _num(msg.depth_fathoms) * _FATHOM


def _build(rows, n_lines, n_bad, skipped, **extra) -> DepthFixes:
    if rows:
        depth, off, lat, lon, t, line, kind = (list(c) for c in zip(*rows))
    else:
        depth = off = lat = lon = t = line = kind = []
    lat_a = np.asarray(lat, np.float64)
    lon_a = np.asarray(lon, np.float64)
    return DepthFixes(depth_m=np.asarray(depth, np.float64), offset_m=np.asarray(off, np.float64),
                      latitude_deg=lat_a, longitude_deg=lon_a,
                      has_position=np.isfinite(lat_a) & np.isfinite(lon_a),
                      time_s=np.asarray(t, np.float64), line=np.asarray(line, np.int64),
                      kind=np.asarray(kind, dtype="<U6"), n_lines=n_lines, n_bad_checksum=n_bad,
                      skipped=skipped, valid=np.isfinite(np.asarray(depth, np.float64)), **extra)


def parse_nmea_lines(lines, *, source: str = "<lines>") -> DepthFixes:
    """Parse an iterable of NMEA-0183 lines; see :func:`read_nmea_depths`."""
    rows = []
    skipped: list[tuple[int, str]] = []
    n_bad = 0
    lat = lon = float("nan")
    tod = float("nan")
    n = 0
    n_no_cs = 0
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
                t = getattr(msg, "timestamp", None)
                if isinstance(t, _dt.time):
                    tod = _seconds(t)
            if st == "GGA":
                if _num(msg.gps_qual) > 0 and msg.lat and msg.lon:
                    lat, lon = float(msg.latitude), float(msg.longitude)
            elif st in ("GLL", "RMC"):
                if msg.status == "A" and msg.lat and msg.lon:
                    lat, lon = float(msg.latitude), float(msg.longitude)
            elif st == "DBT":
                d = _dbt_metres(msg)
                rows.append((d, float("nan"), lat, lon, tod, n, "DBT"))
            elif st == "DPT":
                d = _num(msg.depth)
                rows.append((d, _num(msg.offset), lat, lon, tod, n, "DPT"))
        except (ValueError, TypeError, AttributeError, IndexError) as exc:
            skipped.append((n, f"bad field in {st}: {type(exc).__name__}"))
    _ = source
    return _build(rows, n, n_bad, skipped, n_no_checksum=n_no_cs, proprietary=proprietary)


def read_nmea_depths(path) -> DepthFixes:
    """Read DBT / DPT depths from an NMEA-0183 log, each with the latest GGA/GLL/RMC position.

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
                if la == 0x7FFFFFFF or lo == 0x7FFFFFFF:
                    continue
                lat, lon = float(la) * 1e-7, float(lo) * 1e-7
            elif pgn == 128267:
                if length < 7:
                    skipped.append((n, "PGN 128267 shorter than 7 bytes"))
                    continue
                d = int.from_bytes(data[1:5], "little")
                off = int.from_bytes(data[5:7], "little", signed=True)
                if d == 0xFFFFFFFF:
                    continue
                off_m = float("nan") if off == 0x7FFF else off * 1e-3
                rows.append((d * 0.01, off_m, lat, lon, t, n, "128267"))
    if n_ok == 0:
        raise ValueError(f"{p}: no canboat CSV line (time,prio,pgn,src,dst,len,bytes) from line 1")
    return _build(rows, n, 0, skipped)


__all__ = ["DepthFixes", "read_nmea_depths", "parse_nmea_lines", "read_n2k_depths"]
