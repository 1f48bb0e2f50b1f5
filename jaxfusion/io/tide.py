"""Tide tables: water level above a datum against time, for reducing soundings to that datum.

:func:`read_tide_table` reads the two-column tables tide services and loggers export: one
reading per row, a time and a height (m above the datum, e.g. chart datum), as CSV (``,``,
``;`` with an optional decimal comma, tab) or columns separated by spaces, with or without a
header.  Times are ISO 8601 (``2024-05-01T10:00:00``, ``2024-05-01 10:00``, with an optional
``Z`` or ``+02:00``; without a zone: UTC) or Unix seconds.  A header is a first row whose time
or height does not read as one; its names pick the columns when there are more than two
(``time`` / ``t`` / ``datetime`` / ``timestamp`` / ``date``, and ``height`` / ``tide`` /
``level`` / ``h`` / ``water_level``, units in brackets dropped), otherwise the first two
columns are time and height.  CRLF, blank lines and ``#`` comments are fine.  A row that
cannot be read is skipped and listed with its line number.

The reduction itself is :func:`jaxfusion.underwater.datum.reduce_to_datum`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import pathlib
import re

import numpy as np

_TIME_NAMES = {"time", "t", "datetime", "date_time", "timestamp", "date", "utc", "time_s", "time_utc"}
_HEIGHT_NAMES = {"height", "height_m", "tide", "tide_m", "level", "h", "water_level", "waterlevel", "wl", "value"}


@dataclasses.dataclass(frozen=True)
class TideTable:
    """A tide table.  ``N`` readings, in time order.

    Attributes:
        path: the file read.
        time_s: ``(N,)`` float64 Unix time (s), strictly increasing.
        height_m: ``(N,)`` float64 water level above the datum (m).
        n_lines: lines in the file; skipped: ``[(line_number, reason), ...]``.
        header: the header row's names, or ``None`` for a table without one.
    """

    path: str
    time_s: np.ndarray
    height_m: np.ndarray
    n_lines: int
    skipped: list
    header: list | None

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def span_text(self) -> str:
        """``2024-05-01T08:00:00Z to 2024-05-01T20:00:00Z`` (UTC)."""
        return f"{iso_utc(self.time_s[0])} to {iso_utc(self.time_s[-1])}"


def iso_utc(t: float) -> str:
    """Unix seconds as ``YYYY-MM-DDTHH:MM:SSZ``."""
    return _dt.datetime.fromtimestamp(float(t), _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _decode(b: bytes) -> str:
    try:
        return b.decode("utf-8-sig")
    except UnicodeDecodeError:
        return b.decode("latin-1")


def _fields(line: str) -> tuple[list, str]:
    for d in ("\t", ";", ","):
        if d in line:
            return [f.strip() for f in line.split(d)], d
    f = line.split()
    # "2024-05-01 10:00:00 1.23": a date and a time of day split by the blank are one time
    if len(f) >= 3 and re.fullmatch(r"\d{4}-\d\d-\d\d", f[0]) and re.match(r"\d\d:\d\d", f[1]):
        f = [f"{f[0]}T{f[1]}", *f[2:]]
    return f, "whitespace"


def _time(s: str) -> float:
    s = s.strip().strip('"')
    try:
        v = float(s)
    except ValueError:
        pass
    else:
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"time {s!r} is not Unix seconds")
        return v
    try:
        t = _dt.datetime.fromisoformat(s.replace("Z", "+00:00").replace("/", "-").replace(" ", "T"))
    except ValueError:
        raise ValueError(f"time {s!r} is neither ISO 8601 nor Unix seconds") from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.timezone.utc)
    return t.timestamp()


def _height(s: str, delim: str) -> float:
    s = s.strip().strip('"')
    if delim == ";":
        s = s.replace(",", ".")
    try:
        v = float(s)
    except ValueError:
        raise ValueError(f"height {s!r} is not a number") from None
    if not np.isfinite(v):
        raise ValueError(f"height {s!r} is not finite")
    return v


def _norm(name: str) -> str:
    name = re.sub(r"[\(\[].*?[\)\]]", "", name.strip().strip('"').lower())
    return re.sub(r"[\s\-]+", "_", name.strip())


def read_tide_table(path) -> TideTable:
    """Read a tide table (see the module docstring for the layouts).

    Rows out of time order are sorted; two rows at the same time are an error.

    Raises:
        ValueError: naming the file (and the line) when it does not exist, holds no readable
            row, fewer than two readings, the same time twice, or a header that names no time
            or height among more than two columns.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"tide table {p} is not a file")
    lines = _decode(p.read_bytes()).splitlines()
    body = [(i, ln) for i, ln in enumerate(lines, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise ValueError(f"tide table {p}: no rows (the file is empty or only comments)")
    it, ih = 0, 1
    header = None
    first, delim = _fields(body[0][1])
    try:
        _time(first[0])
        _height(first[1] if len(first) > 1 else "", delim)
    except ValueError:
        header = [_norm(n) for n in first]
        head_no = body[0][0]
        body = body[1:]
        if len(header) > 2:
            ti = [j for j, n in enumerate(header) if n in _TIME_NAMES]
            hi = [j for j, n in enumerate(header) if n in _HEIGHT_NAMES]
            if not ti or not hi:
                raise ValueError(f"tide table {p}: line {head_no}: header "
                                 f"{first!r} names no time and height column (names: time/datetime/timestamp, "
                                 f"height/tide/level)") from None
            it, ih = ti[0], hi[0]
    t, h, skipped = [], [], []
    for no, ln in body:
        f, d = _fields(ln)
        if len(f) <= max(it, ih):
            skipped.append((no, f"{len(f)} fields, need {max(it, ih) + 1}"))
            continue
        try:
            tv, hv = _time(f[it]), _height(f[ih], d)
        except ValueError as e:
            skipped.append((no, str(e)))
            continue
        t.append(tv)
        h.append(hv)
    if len(t) < 2:
        why = f" (line {skipped[0][0]}: {skipped[0][1]})" if skipped else ""
        raise ValueError(f"tide table {p}: {len(t)} readable reading(s), need at least 2{why}")
    t_a, h_a = np.asarray(t, np.float64), np.asarray(h, np.float64)
    order = np.argsort(t_a, kind="stable")
    t_a, h_a = t_a[order], h_a[order]
    dup = np.nonzero(np.diff(t_a) == 0)[0]
    if len(dup):
        raise ValueError(f"tide table {p}: two readings at the same time {iso_utc(t_a[dup[0]])}")
    return TideTable(path=str(p), time_s=t_a, height_m=h_a, n_lines=len(lines), skipped=skipped, header=header)


__all__ = ["TideTable", "read_tide_table", "iso_utc"]
