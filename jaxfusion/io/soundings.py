"""Echo-sounder soundings as a text table (CSV and the like), and which format a file holds.

:func:`read_soundings_table` reads the tables people export from plotters, loggers and survey
software: one sounding per row, with a header naming the columns or a ``columns`` map
(``"time=0,lat=1,lon=2,depth=3,quality=4"``, 0-based).  Column names are matched
case-insensitively, with any unit in brackets dropped (``Depth (m)`` is ``depth``):

* ``time``: time, t, timestamp, datetime, utc, time_s: seconds, ``HH:MM:SS[.s]`` or ISO 8601;
* ``lat`` / ``lon``: lat, latitude / lon, lng, long, longitude: decimal degrees or
  degrees-minutes(-seconds), with an optional degree sign and hemisphere letter
  (``59°54.738'N``);
* ``x`` / ``y``: x, easting, east / y, northing, north (projected metres; the CRS is unknown
  unless the caller names it, ``jaxfusion terrain --epsg CODE``);
* ``depth``: depth, depth_m, sounding, z (metres, positive down);
* ``quality``: quality, q, flag, valid, status: ``A`` / ``1`` / ``ok`` / ``true`` is a bottom,
  ``V`` / ``0`` / ``bad`` / ``false`` / ``nb`` is "no bottom" (another positive number: a bottom);
* ``heading`` (optional): heading, hdg, course, cog, yaw (deg; only its changes are used, by the
  straight-segment filter).

Bytes that are not UTF-8 are read as latin-1 (a degree sign ``0xB0``); CRLF line ends are fine;
blank lines and ``#`` comment lines (before or after the header) are skipped and counted
(``n_blank_lines``, ``n_comment_lines``), never refused; the delimiter is a tab, a semicolon (then a decimal comma is
read as a point), a comma, or else runs of whitespace.  A time column that is missing, constant
or unparsable is replaced by the row order, and ``time_source`` says which.  A row that cannot
be read is skipped and listed with its 1-based line number and why (``skipped``).

:func:`sniff_format` tells the formats :func:`jaxfusion.underwater.pipeline.file_terrain` reads
apart by their content, never by the file's suffix.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import pathlib
import re

import numpy as np

from jaxfusion.io.nmea import MAX_DEPTH_M

ALIASES = {
    "time": ("time", "t", "timestamp", "datetime", "date_time", "utc", "time_s", "gps_time"),
    "lat": ("lat", "latitude", "lat_deg", "latitude_deg"),
    "lon": ("lon", "lng", "long", "longitude", "lon_deg", "longitude_deg"),
    "x": ("x", "easting", "east", "x_m", "easting_m"),
    "y": ("y", "northing", "north", "y_m", "northing_m"),
    "depth": ("depth", "depth_m", "sounding", "z", "water_depth", "depth_below_transducer"),
    "quality": ("quality", "q", "flag", "valid", "status", "quality_flag"),
    "heading": ("heading", "hdg", "heading_deg", "course", "cog", "yaw"),
}
FIELDS = tuple(ALIASES)
_GOOD = {"a", "1", "ok", "true", "t", "y", "yes", "valid", "good"}
_BAD = {"v", "0", "bad", "false", "f", "n", "no", "invalid", "nb", "no_bottom", "nobottom"}

#: What :func:`sniff_format` recognises, as its error message lists them.
FORMATS = {
    "humminbird": "Humminbird recording (.DAT header starting 0xC1, .SON records C0DEAB21, or their folder)",
    "nmea0183": "NMEA-0183 text log (lines starting $ or !, e.g. $SDDBT / $GPGGA)",
    "n2k": "canboat NMEA-2000 CSV (ISO-time,prio,PGN,src,dst,len,bytes)",
    "table": "CSV / text table of soundings with a header naming depth and lat/lon or x/y (or --columns)",
}


@dataclasses.dataclass(frozen=True)
class SoundingTable:
    """Soundings read from a table.  ``K`` rows read.

    Attributes:
        depth_m: ``(K,)`` float64 depth (m), NaN where the cell is empty.
        valid: ``(K,)`` bool, False where the quality flag says "no bottom".
        latitude_deg, longitude_deg: ``(K,)`` float64 (deg), NaN where the table has x / y.
        x_m, y_m: ``(K,)`` float64 projected metres, NaN where the table has lat / lon.
        geographic: True for lat / lon, False for x / y.
        time_s: ``(K,)`` float64 (s), the row order where ``time_source`` says so.
        time_source: ``"column"``, or ``"row order (...)"`` with the reason.
        line: ``(K,)`` int, 1-based line number of each row.
        columns: ``{field: 0-based column}`` used.
        delimiter: ``","``, ``";"``, ``"\\t"`` or ``"whitespace"``.
        encoding: ``"utf-8"`` or ``"latin-1"``.
        n_lines: lines in the file; skipped: ``[(line_number, reason), ...]``.
        n_repeated_positions: rows at the same position as the row before (several pings per fix).
        heading_deg: ``(K,)`` float64 heading (deg), NaN where the table has none.
        n_comment_lines, n_blank_lines: ``#`` comment lines and empty lines skipped.
    """

    depth_m: np.ndarray
    valid: np.ndarray
    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    geographic: bool
    time_s: np.ndarray
    time_source: str
    line: np.ndarray
    columns: dict
    delimiter: str
    encoding: str
    n_lines: int
    skipped: list
    n_repeated_positions: int
    heading_deg: np.ndarray | None = None
    n_comment_lines: int = 0
    n_blank_lines: int = 0

    def __post_init__(self):
        if self.heading_deg is None:
            object.__setattr__(self, "heading_deg", np.full(self.depth_m.shape, np.nan))

    def __len__(self) -> int:
        return int(self.depth_m.shape[0])


def parse_columns(spec) -> dict:
    """``"time=0,lat=1,lon=2,depth=3"`` (or a dict) to ``{field: 0-based column}``.

    Raises:
        ValueError: naming ``columns`` for an unknown field, a column that is not a
            non-negative integer, a column used twice, or no depth / position.
    """
    if isinstance(spec, dict):
        items = list(spec.items())
    else:
        items = []
        for part in str(spec).split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise ValueError(f"columns must be field=index pairs like 'lat=1,lon=2,depth=3', got {part!r}")
            k, v = part.split("=", 1)
            items.append((k, v))
    out = {}
    for k, v in items:
        name = _field(str(k))
        if name is None:
            raise ValueError(f"columns names unknown field {k!r}; known: {', '.join(FIELDS)}")
        try:
            i = int(str(v).strip())
        except ValueError:
            i = -1
        if i < 0:
            raise ValueError(f"columns: {k.strip()}= must be a 0-based column number, got {v!r}")
        out[name] = i
    if len(set(out.values())) != len(out):
        raise ValueError(f"columns uses a column twice: {spec!r}")
    _check_fields(out, f"columns {spec!r}")
    return out


def _check_fields(cols, where):
    if "depth" not in cols or not ({"lat", "lon"} <= set(cols) or {"x", "y"} <= set(cols)):
        raise ValueError(f"{where}: needs depth and lat/lon or x/y (easting/northing), has "
                         f"{sorted(cols) or 'none of them'}; name the columns with --columns, e.g. "
                         f"'time=0,lat=1,lon=2,depth=3,quality=4'")


def _norm(name: str) -> str:
    s = re.sub(r"[\(\[\{].*?[\)\]\}]", "", name.strip().strip('"\'').lower())
    return re.sub(r"[^a-z0-9]+", "_", s).strip("_")


def _field(name: str):
    n = _norm(name)
    for field, names in ALIASES.items():
        if n in names:
            return field
    return None


def _decode(b: bytes):
    if b.startswith(b"\xef\xbb\xbf"):
        b = b[3:]
    try:
        return b.decode("utf-8"), "utf-8"
    except UnicodeDecodeError:
        return b.decode("latin-1"), "latin-1"


def _delimiter(line: str) -> str:
    for d in ("\t", ";", ","):
        if d in line:
            return d
    return "whitespace"


def _split(line: str, delim: str) -> list:
    parts = line.split() if delim == "whitespace" else line.split(delim)
    return [p.strip().strip('"') for p in parts]


def _number(s: str, delim: str) -> float:
    s = s.strip()
    if not s:
        return float("nan")
    if delim == ";":
        s = s.replace(",", ".")
    return float(s)


def parse_angle(s: str, *, positive: str, negative: str) -> float:
    """Decimal degrees from ``59.9123``, ``-23.5``, ``59°54.738'N``, ``N 59 54 44.3`` and the like.

    Raises:
        ValueError: for text that is not an angle (the caller names the line).
    """
    t = s.strip().upper().replace(",", ".")
    if not t:
        return float("nan")
    sign = 1.0
    if t[0] in positive + negative:
        sign, t = (-1.0 if t[0] in negative else 1.0), t[1:]
    elif t[-1] in positive + negative:
        sign, t = (-1.0 if t[-1] in negative else 1.0), t[:-1]
    t = t.strip()
    if t.startswith("-"):
        sign, t = -sign, t[1:]
    parts = re.findall(r"\d+(?:\.\d*)?", t)
    rest = re.sub(r"\d+(?:\.\d*)?", "", t)
    if not parts or len(parts) > 3 or re.search(r"[^\s°º:'\"′″\ufffd]", rest):
        raise ValueError(f"not an angle: {s!r}")
    vals = [float(p) for p in parts]
    if any(v >= 60 for v in vals[1:]):
        raise ValueError(f"minutes or seconds over 60 in {s!r}")
    return sign * sum(v / 60.0 ** i for i, v in enumerate(vals))


def _time(s: str) -> float:
    s = s.strip()
    if not s:
        return float("nan")
    try:
        return float(s)
    except ValueError:
        pass
    m = re.fullmatch(r"(\d{1,2}):(\d{2}):(\d{2}(?:\.\d*)?)", s)
    if m:
        return int(m[1]) * 3600.0 + int(m[2]) * 60.0 + float(m[3])
    t = _dt.datetime.fromisoformat(s.replace("Z", "+00:00").replace("/", "-"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.timezone.utc)
    return t.timestamp()


def _quality(s: str) -> bool:
    v = s.strip().lower()
    if v in _GOOD or v == "":  # an empty flag: no flag
        return True
    if v in _BAD:
        return False
    try:
        return float(v) > 0
    except ValueError:
        raise ValueError(f"quality flag {s!r} is neither a bottom (A, 1, ok) nor no bottom (V, 0, bad)") from None


def read_soundings_table(path, *, columns=None) -> SoundingTable:
    """Read a table of soundings (see the module docstring for the layouts).

    Args:
        path: the file.
        columns: optional ``{field: column}`` or ``"field=col,..."`` (:func:`parse_columns`);
            without it the first line must be a header naming the columns.

    Raises:
        ValueError: naming the file and line when it does not exist, is empty, its header
            names no depth or position (and no ``columns`` is given), or no row can be read;
            naming ``columns`` as :func:`parse_columns`.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"path {p} is not a file")
    cols = None if columns is None else parse_columns(columns)
    text, enc = _decode(p.read_bytes())
    lines = text.splitlines()
    body = [(i, ln) for i, ln in enumerate(lines, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise ValueError(f"{p}: no rows (line 1): the file is empty or only comments")
    first_no, first = body[0]
    delim = _delimiter(first)
    head = _split(first, delim)
    if cols is None:
        found = {}
        for j, name in enumerate(head):
            f = _field(name)
            if f is not None and f not in found:
                found[f] = j
        _check_fields(found, f"{p}: line {first_no} is not a header naming the columns (saw {first.strip()[:80]!r})")
        cols = found
        rows = body[1:]
    else:
        try:
            _number(head[cols["depth"]], delim)
            rows = body
        except (ValueError, IndexError):
            rows = body[1:]  # a header line, named over by columns
    geo = "lat" in cols and "lon" in cols
    need = max(cols.values()) + 1
    out = {k: [] for k in ("d", "v", "a", "b", "t", "line", "h")}
    skipped: list[tuple[int, str]] = []
    bad_time = None
    for no, ln in rows:
        f = _split(ln, delim)
        if len(f) < need:
            skipped.append((no, f"{len(f)} fields, need {need}"))
            continue
        try:
            d = _number(f[cols["depth"]], delim)
            if np.isfinite(d) and not (0.0 <= d <= MAX_DEPTH_M):
                raise ValueError(f"depth {d:g} m outside [0, {MAX_DEPTH_M:g}]")
            if geo:
                a = parse_angle(f[cols["lat"]], positive="N", negative="S")
                b = parse_angle(f[cols["lon"]], positive="E", negative="W")
                if not (abs(a) <= 90 and abs(b) <= 180):
                    raise ValueError(f"position {a}, {b} outside [-90, 90] x [-180, 180]")
            else:
                a, b = _number(f[cols["x"]], delim), _number(f[cols["y"]], delim)
            v = _quality(f[cols["quality"]]) if "quality" in cols else True
            h = _number(f[cols["heading"]], delim) if "heading" in cols else float("nan")
        except ValueError as exc:
            skipped.append((no, str(exc)))
            continue
        t = float("nan")
        if "time" in cols:
            try:
                t = _time(f[cols["time"]])
            except ValueError:
                bad_time = bad_time or no
        for k, val in zip(("d", "v", "a", "b", "t", "line", "h"), (d, v, a, b, t, no, h)):
            out[k].append(val)
    if not out["d"]:
        why = skipped[0][1] if skipped else "no row after the header"
        raise ValueError(f"{p}: no readable sounding (line {skipped[0][0] if skipped else first_no}: {why})")
    a, b = np.asarray(out["a"], np.float64), np.asarray(out["b"], np.float64)
    t = np.asarray(out["t"], np.float64)
    if "time" not in cols:
        src = "row order (no time column)"
    elif bad_time is not None or not np.all(np.isfinite(t)):
        src = f"row order (time unreadable, first at line {bad_time})" if bad_time else "row order (empty times)"
    elif len(t) > 1 and np.ptp(t) == 0:
        src = "row order (time column is constant)"
    else:
        src = "column"
        back = int(np.sum(np.diff(t) < 0))
        if back:  # kept in the file's order, as an echo sounder logs; the summary says so
            src = f"column ({back} place{'s' * (back != 1)} where the time goes back)"
    if not src.startswith("column"):
        t = np.arange(len(a), dtype=np.float64)
    nan = np.full(len(a), np.nan)
    rep = int(np.sum((a[1:] == a[:-1]) & (b[1:] == b[:-1])))
    return SoundingTable(depth_m=np.asarray(out["d"], np.float64), valid=np.asarray(out["v"], bool),
                         latitude_deg=a if geo else nan, longitude_deg=b if geo else nan,
                         x_m=nan if geo else a, y_m=nan if geo else b, geographic=geo, time_s=t,
                         time_source=src, line=np.asarray(out["line"], np.int64), columns=cols,
                         delimiter=delim, encoding=enc, n_lines=len(lines), skipped=skipped,
                         n_repeated_positions=rep, heading_deg=np.asarray(out["h"], np.float64),
                         n_comment_lines=sum(ln.lstrip().startswith("#") for ln in lines),
                         n_blank_lines=sum(not ln.strip() for ln in lines))


def _shown(b: bytes) -> str:
    text, _ = _decode(b)
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    if b and (b[0] < 9 or sum(c < 9 or 13 < c < 32 for c in b[:64]) > 2):
        return f"first bytes {b[:16].hex(' ')}"
    return f"first line {first.strip()[:80]!r}"


def sniff_format(path, *, columns=None) -> str:
    """Which reader a file needs, from its content: a key of :data:`FORMATS`.

    A folder is a Humminbird recording; ``columns`` given means a table.

    Raises:
        ValueError: naming the file when it does not exist or is none of :data:`FORMATS`,
            listing them and what the file starts with.
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise ValueError(f"path {p} does not exist")
    if p.is_dir():
        return "humminbird"
    if columns is not None:
        return "table"
    with p.open("rb") as fh:
        b = fh.read(8192)
    if b[:4] == bytes.fromhex("C0DEAB21") or (len(b) >= 52 and b[0] == 0xC1 and b[1:2] == b"\x00"):
        return "humminbird"
    text, _ = _decode(b)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()][:50]
    if any(re.match(r"[$!][A-Z][A-Z0-9]{3,}[,*]", ln) for ln in lines):
        return "nmea0183"
    if lines and re.match(r"\d{4}-\d\d-\d\d[T ][^,]*,\d+,\d+,\d+,\d+,\d+,", lines[0]):
        return "n2k"
    data = [ln for ln in lines if not ln.startswith("#")]
    if data:
        head = {_field(n) for n in _split(data[0], _delimiter(data[0]))}
        if "depth" in head and ({"lat", "lon"} <= head or {"x", "y"} <= head):
            return "table"
    formats = "; ".join(FORMATS.values())
    raise ValueError(f"{p}: not a sounding format jaxfusion reads ({_shown(b) if b else 'the file is empty'}). "
                     f"Supported: {formats}")


__all__ = ["SoundingTable", "read_soundings_table", "parse_columns", "parse_angle", "sniff_format", "FORMATS",
           "ALIASES"]
