"""The jaxfusion log: one on-disk format for a logged run (host side, NumPy in, NumPy out).

Layout
======

A log is a **directory** holding one JSON manifest and Parquet files, one or more *part* files
per table (a part per writing session, each part made of row groups)::

    run.jflog/
        manifest.json            # {"format": "jaxfusion-log", "version": 1, ...}
        sensors-00000.parquet
        ranges-00000.parquet     # first writing session
        ranges-00001.parquet     # appended by a later session
        poses-00000.parquet
        ...

``manifest.json`` holds ``format`` (always ``"jaxfusion-log"``), ``version`` (:data:`VERSION`,
an int), ``units`` (a copy of :data:`UNITS`), ``metadata`` (free JSON written by the user,
e.g. robot name, site, origin of the local frame) and ``tables``: for each table, the ordered
list of its part files with their row counts and time range.  **The manifest is the commit
point**: a part file that it does not list (a leftover of a crashed writer) is ignored.  Every
file is written to a temporary name, flushed to disk and moved into place
(:mod:`jaxfusion.io.atomic`), part files first and the manifest last, so a reader never sees
a half-written file or a manifest pointing at one.  No pickle is used anywhere: Parquet for tables, JSON for the manifest.

Tables and columns (Arrow types; ``t`` is seconds, float64, usually Unix time):

=================  ==============================================================================
``sensors``        ``sensor_id`` string (unique), ``type`` string (one of :data:`SENSOR_TYPES`),
                   mounting pose of the sensor on the robot (``base_link``): ``x, y, z`` float64
                   (m), ``yaw, pitch, roll`` float64 (rad, ``R = Rz(yaw) Ry(pitch) Rx(roll)``,
                   positive pitch tilts the sensor's ``x`` axis down).  A range sensor's beam
                   axis is its ``x`` axis; a camera's frame is x forward, y left, z up.
``ranges``         ``t``, ``sensor_id``, ``range, min_range, max_range`` float32 (m), ``fov``
                   float32 (rad, full opening angle).  ``range`` may be NaN or +/-inf with the
                   REP-117 meaning of :mod:`jaxfusion.core.beams`.
``poses``          robot pose in the map/odom frame: ``t``, ``x, y, z`` float64 (m), ``yaw``
                   float64 (rad).
``clouds``         depth point clouds: ``t``, ``sensor_id``, ``points`` list<float32>, the
                   frame's ``N`` points flattened ``x0 y0 z0 x1 ...`` (m, camera frame: x forward,
                   y left, z up), so its length is ``3 N``.
``depth_images``   ``t``, ``sensor_id``, ``width, height`` int32 (pixels), ``fx, fy, cx, cy``
                   float64 (pixels), ``depth`` list<float32> of ``height * width`` depths (m,
                   along the optical axis, row-major, optical convention as
                   :func:`jaxfusion.indoor.preprocess.depth_to_points`; 0 = no return).
``echoes``         sonar echo profiles: ``t``, ``sensor_id``, ``spacing`` float64 (m between
                   samples, sample ``k`` at range ``k * spacing``), ``samples`` list<float32>
                   (echo strength, sensor units).
``gps``            ``t``, ``lat, lon`` float64 (degrees, WGS-84).
=================  ==============================================================================

Every column is non-null.  Within each table (across its parts, in manifest order) ``t`` is
finite and non-decreasing.

Validation
==========

:func:`open_log` checks the manifest (format, version, table names, that each part exists and
is a readable Parquet file whose row count and time span ``t_min`` / ``t_max``, where given,
are those of its rows), each part's schema (missing, extra and wrongly typed columns) and, row
group by row group so a long log never sits in memory, the scalar columns: finite and
non-decreasing timestamps, finite robot and mounting poses, known sensor types, unique sensor
ids, every ``sensor_id`` of a data table declared in ``sensors`` (a sensor with no mounting pose
is refused), sane ranges, intrinsics and coordinates, UTF-8 strings.  The list columns
(``points``, ``depth``, ``samples``) are checked when read (length a multiple of 3, ``height * width`` depths).  Every
failure is a :class:`LogError` (a ``ValueError``) whose ``file``, ``field`` and ``row`` (0-based
row within that file) say where.

Reading
=======

:meth:`Log.read` reads one table, optionally restricted to ``t0 <= t < t1``;
:meth:`Log.read_window` reads every table in a window and :meth:`Log.iter_chunks` walks the log
window by window.  Only the row groups that overlap a window are read (the writer keeps row
groups a bounded size), so memory is bounded by the window, not by the log.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from jaxfusion.io._logformat import (
    _F64,
    _LIST_COLUMNS,
    _STR,
    FORMAT,
    MANIFEST,
    MAX_STAMP_S,
    SCHEMAS,
    SENSOR_TYPES,
    TABLES,
    TIMED_TABLES,
    UNITS,
    VERSION,
    Clouds,
    DepthImages,
    Echoes,
    Gps,
    LogChunk,
    LogError,
    Poses,
    Ranges,
    Sensors,
    _check_nulls,
    _check_scalars,
    _check_schema,
    _check_sensor_ids,
    _concat,
    _empty,
    _from_arrow,
    _scalar_numpy,
)
from jaxfusion.io.atomic import PendingFile, atomic_bytes


def _write_json_atomic(path: pathlib.Path, obj) -> None:
    text = json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n"
    atomic_bytes(path, text.encode("utf-8"), fsync=True)


# ----------------------------------------------------------------------------------------------
# manifest


def _read_manifest(root: pathlib.Path) -> dict:
    mpath = root / MANIFEST
    if not root.is_dir():
        raise LogError("not a jaxfusion log: no such directory", file=root)
    if not mpath.is_file():
        raise LogError(f"not a jaxfusion log: {MANIFEST} is missing", file=mpath)
    try:
        m = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LogError(f"corrupt manifest: {e}", file=mpath) from None
    if not isinstance(m, dict):
        raise LogError("manifest must be a JSON object", file=mpath)
    if m.get("format") != FORMAT:
        raise LogError(f"not a jaxfusion log: format is {m.get('format')!r}, expected {FORMAT!r}",
                       file=mpath, field="format")
    v = m.get("version")
    if isinstance(v, bool) or not isinstance(v, int):
        raise LogError(f"version must be an int, got {v!r}", file=mpath, field="version")
    if v != VERSION:
        raise LogError(f"unsupported log version {v} (this library reads version {VERSION})",
                       file=mpath, field="version")
    tables = m.get("tables")
    if not isinstance(tables, dict):
        raise LogError("'tables' must be an object", file=mpath, field="tables")
    for name, entry in tables.items():
        if name not in SCHEMAS:
            raise LogError(f"unknown table {name!r} (tables are {list(TABLES)})", file=mpath,
                           field="tables")
        parts = entry.get("parts") if isinstance(entry, dict) else None
        if not isinstance(parts, list) or not all(
                isinstance(p, dict) and isinstance(p.get("file"), str) for p in parts):
            raise LogError(f"table {name!r} must list its parts as [{{'file': ...}}, ...]",
                           file=mpath, field=f"tables.{name}")
        for p in parts:
            f = p["file"]
            if pathlib.PurePath(f).name != f:
                raise LogError(f"part file {f!r} must be a plain file name", file=mpath,
                               field=f"tables.{name}")
            rows = p.get("rows")
            if rows is not None and (isinstance(rows, bool) or not isinstance(rows, int) or rows < 0):
                raise LogError(f"part {f!r}: 'rows' must be an int >= 0, got {rows!r}", file=mpath,
                               field=f"tables.{name}")
            for key in ("t_min", "t_max"):
                v = p.get(key)
                if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                      or not abs(v) <= MAX_STAMP_S):  # NaN, inf, 400 digits
                    raise LogError(f"part {f!r}: {key!r} must be a finite number (s), got {v!r}",
                                   file=mpath, field=f"tables.{name}")
    for key in ("metadata", "units"):
        if not isinstance(m.get(key, {}), dict):
            raise LogError(f"{key!r} must be an object, got {m[key]!r}", file=mpath, field=key)
    return m


# ----------------------------------------------------------------------------------------------
# reading


@dataclasses.dataclass
class _Part:
    path: pathlib.Path
    pf: pq.ParquetFile
    group_rows: list[int]  # first file row of each row group
    t_min: list[float]
    t_max: list[float]
    entry: dict = dataclasses.field(default_factory=dict)  # the part's manifest entry


def _open_parquet(path: pathlib.Path) -> pq.ParquetFile:
    if not path.is_file():
        raise LogError("part file listed in the manifest is missing", file=path)
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError, UnicodeDecodeError) as e:  # a damaged column name too
        raise LogError(f"corrupt or truncated Parquet file: {e}", file=path) from None


def _read_group(part: _Part, i: int, columns=None) -> pa.Table:
    try:
        return part.pf.read_row_group(i, columns=columns)
    except (pa.ArrowException, OSError, UnicodeDecodeError) as e:
        raise LogError(f"corrupt Parquet data in row group {i}: {e}", file=part.path,
                       row=part.group_rows[i]) from None


class Log:
    """A log opened for reading.  Build with :func:`open_log`.

    Attributes:
        path: the log directory.
        manifest: the parsed manifest (a dict).
        version: the format version (int).
        units: column units (dict).
        metadata: the user's metadata (dict).
        sensors: every sensor and its mounting pose (:class:`Sensors`).
    """

    def __init__(self, path, *, validate: bool = True):
        self.path = pathlib.Path(path)
        self.manifest = _read_manifest(self.path)
        self.version = int(self.manifest["version"])
        self.units = dict(self.manifest.get("units", {}))
        self.metadata = dict(self.manifest.get("metadata", {}))
        self._parts: dict[str, list[_Part]] = {}
        for name in TABLES:
            entry = self.manifest["tables"].get(name, {"parts": []})
            plist = []
            for p in entry["parts"]:
                fpath = self.path / p["file"]
                pf = _open_parquet(fpath)
                _check_schema(name, pf.schema_arrow, fpath)
                md = pf.metadata
                if p.get("rows") is not None and p["rows"] != md.num_rows:
                    raise LogError(f"the manifest says {p['rows']} rows, the file holds {md.num_rows} (rows "
                                   f"added or lost after the log was written)", file=fpath)
                starts = list(np.cumsum([0] + [md.row_group(i).num_rows
                                               for i in range(md.num_row_groups)])[:-1])
                plist.append(_Part(fpath, pf, [int(s) for s in starts], [], [], p))
            self._parts[name] = plist
        sens = [self._read_part_all("sensors", p) for p in self._parts["sensors"]]
        self.sensors: Sensors = _concat("sensors", sens)
        if validate:
            self._validate()
        else:
            self._group_times_from_stats()

    # -- validation ---------------------------------------------------------------------------

    def _read_part_all(self, table, part):
        tabs = [_read_group(part, i) for i in range(part.pf.metadata.num_row_groups)]
        tab = pa.concat_tables(tabs) if tabs else SCHEMAS[table].empty_table()
        _check_nulls(tab, part.path, 0)
        return _from_arrow(table, tab, file=part.path)

    def _validate(self) -> None:
        # sensors: scalars, unique ids
        seen: dict[str, tuple] = {}
        for part in self._parts["sensors"]:
            s = self._read_part_all("sensors", part)
            cols = {f.name: getattr(s, f.name) for f in dataclasses.fields(s)}
            _check_scalars("sensors", cols, file=part.path, row0=0, last_t=-math.inf)
            for i, sid in enumerate(s.sensor_id):
                if sid in seen:
                    raise LogError(f"sensor {sid!r} is declared twice (first in {seen[sid][0]} "
                                   f"row {seen[sid][1]})", file=part.path, field="sensor_id", row=i)
                seen[sid] = (part.path.name, i)
        known = set(seen)
        for name in TIMED_TABLES:
            last_t = -math.inf
            scalar = [f.name for f in SCHEMAS[name] if f.name != _LIST_COLUMNS.get(name)]
            for part in self._parts[name]:
                for g, row0 in enumerate(part.group_rows):
                    tab = _read_group(part, g, columns=scalar)
                    _check_nulls(tab, part.path, row0)
                    cols = {c: _scalar_numpy(tab, c, file=part.path, row0=row0) for c in scalar}
                    last_t = _check_scalars(name, cols, file=part.path, row0=row0, last_t=last_t)
                    if "sensor_id" in cols:
                        _check_sensor_ids(cols["sensor_id"], known, file=part.path, row0=row0)
                    t = cols["t"]
                    part.t_min.append(float(t[0]) if t.size else math.inf)
                    part.t_max.append(float(t[-1]) if t.size else -math.inf)
                _check_span(part)

    def _group_times_from_stats(self) -> None:
        for name in TIMED_TABLES:
            for part in self._parts[name]:
                md = part.pf.metadata
                j = part.pf.schema_arrow.get_field_index("t")
                for g in range(md.num_row_groups):
                    st = md.row_group(g).column(j).statistics
                    if st is not None and st.has_min_max:
                        part.t_min.append(float(st.min))
                        part.t_max.append(float(st.max))
                    else:
                        t = _read_group(part, g, columns=["t"]).column("t").to_numpy()
                        part.t_min.append(float(t.min()) if t.size else math.inf)
                        part.t_max.append(float(t.max()) if t.size else -math.inf)

    # -- queries ------------------------------------------------------------------------------

    def num_rows(self, table: str) -> int:
        """Number of rows of ``table`` (0 for a table the log does not hold)."""
        self._check_table(table)
        return sum(p.pf.metadata.num_rows for p in self._parts[table])

    def time_range(self) -> tuple[float, float]:
        """``(first, last)`` timestamp over every timed table (s); ``(nan, nan)`` if empty."""
        lo = min((m for n in TIMED_TABLES for p in self._parts[n] for m in p.t_min), default=math.inf)
        hi = max((m for n in TIMED_TABLES for p in self._parts[n] for m in p.t_max), default=-math.inf)
        return (math.nan, math.nan) if lo > hi else (lo, hi)

    def _check_table(self, table):
        if table not in SCHEMAS:
            raise ValueError(f"table must be one of {list(TABLES)}, got {table!r}")

    def read(self, table: str, t0: float | None = None, t1: float | None = None):
        """Read ``table``, restricted to ``t0 <= t < t1`` (s) where given.

        Returns:
            the table's NumPy object (:class:`Ranges`, :class:`Poses`, ...).  Only row groups
            overlapping the window are read.

        Raises:
            ValueError: for an unknown table name.
            LogError: for a list column of the wrong length, or unreadable data.
        """
        self._check_table(table)
        if table == "sensors":
            return self.sensors
        lo = -math.inf if t0 is None else float(t0)
        hi = math.inf if t1 is None else float(t1)
        return _concat(table, list(self._iter_window(table, lo, hi, cache=None)))

    def _iter_window(self, table, lo, hi, cache):
        for k, part in enumerate(self._parts[table]):
            for g, row0 in enumerate(part.group_rows):
                if part.t_max[g] < lo or part.t_min[g] >= hi:
                    continue
                key = (k, g)
                obj = None if cache is None else cache.get(key)
                if obj is None:
                    tab = _read_group(part, g)
                    _check_nulls(tab, part.path, row0)
                    obj = _from_arrow(table, tab, file=part.path, row0=row0)
                    if cache is not None:
                        cache[key] = obj
                if cache is not None and part.t_max[g] < hi:
                    del cache[key]  # no later window needs this group
                yield _select(table, obj, lo, hi)

    def read_window(self, t0: float, t1: float, tables: Sequence[str] | None = None) -> LogChunk:
        """Every timed table (or only ``tables``; the others come back empty) with
        ``t0 <= t < t1`` (s), as a :class:`LogChunk`."""
        names = self._tables_arg(tables)
        got = {n: (self.read(n, t0, t1) if n in names else _empty(n)) for n in TIMED_TABLES}
        return LogChunk(t0=float(t0), t1=float(t1), **got)

    def _tables_arg(self, tables):
        if tables is None:
            return set(TIMED_TABLES)
        names = set(tables)
        for n in names:
            if n not in TIMED_TABLES:
                raise ValueError(f"tables must name timed tables {list(TIMED_TABLES)}, got {n!r}")
        return names

    def iter_chunks(self, duration: float, t0: float | None = None, t1: float | None = None,
                    tables: Sequence[str] | None = None) -> Iterator[LogChunk]:
        """Walk the log in consecutive windows ``[a, a + duration)`` (s).

        Starts at ``t0`` (default: the first timestamp) and stops at ``t1`` (default: just past
        the last timestamp).  Each row group is read once and dropped as soon as no later
        window needs it, so memory holds about one window plus one row group per table.
        """
        d = float(duration)
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"duration must be a finite number > 0, got {duration!r}")
        names = self._tables_arg(tables)
        first, last = self.time_range()
        if math.isnan(first):
            return
        a = first if t0 is None else float(t0)
        end = math.inf if t1 is None else float(t1)
        caches = {n: {} for n in names}
        k = 0
        while True:
            lo = a + k * d
            if lo > last or lo >= end:
                return
            hi = min(lo + d, end)
            got = {n: (_concat(n, list(self._iter_window(n, lo, hi, caches[n]))) if n in names
                       else _empty(n)) for n in TIMED_TABLES}
            yield LogChunk(t0=lo, t1=hi, **got)
            k += 1


def _check_span(part: _Part) -> None:
    """The time span the manifest gives a part must be that of its rows (a row added, lost or
    changed at either end after the log was written)."""
    lo, hi = part.entry.get("t_min"), part.entry.get("t_max")
    got = (min(part.t_min, default=math.inf), max(part.t_max, default=-math.inf))
    if (lo is not None and float(lo) != got[0]) or (hi is not None and float(hi) != got[1]):
        span = "no rows" if got[0] > got[1] else f"rows from t={got[0]!r} to t={got[1]!r} s"
        raise LogError(f"the manifest says this part spans t={lo!r} to t={hi!r} s, it holds {span} "
                       f"(rows added, lost or changed after the log was written)", file=part.path,
                       field="t")


def _select(table, obj, lo, hi):
    t = obj.t
    i0, i1 = int(np.searchsorted(t, lo, "left")), int(np.searchsorted(t, hi, "left"))
    if i0 == 0 and i1 == len(t):
        return obj
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if f.name == "offsets":
            continue
        if table in _LIST_COLUMNS and f.name == _LIST_COLUMNS[table]:
            o = obj.offsets
            out[f.name] = v[o[i0]:o[i1]]
            out["offsets"] = o[i0:i1 + 1] - o[i0]
        else:
            out[f.name] = v[i0:i1]
    return type(obj)(**out)


def open_log(path, *, validate: bool = True) -> Log:
    """Open the log directory ``path`` for reading.

    Args:
        path: the log directory (holding ``manifest.json``).
        validate: scan every table's scalar columns (see the module docs).  With False only
            the manifest and the schemas are checked (faster on very long logs).

    Raises:
        LogError: naming the file, field and row of the first problem.
    """
    return Log(path, validate=validate)


# ----------------------------------------------------------------------------------------------
# writing


def _col(name, value, n, dtype, file, row0):
    try:
        a = np.asarray(value)
        if dtype is object:
            if a.dtype.kind not in ("U", "O", "S"):
                raise TypeError(f"must be str, got dtype {a.dtype}")
            a = np.broadcast_to(a, (n,)).astype(object)
            if not all(isinstance(s, str) for s in a):
                raise TypeError("must hold str")
            return a
        if a.dtype.kind not in ("f", "i", "u"):
            raise TypeError(f"must be numeric, got dtype {a.dtype}")
        return np.broadcast_to(a, (n,)).astype(dtype)
    except (TypeError, ValueError) as e:
        raise LogError(f"bad value: {e}", file=file, field=name, row=row0) from None


class LogWriter:
    """Write (or append to) a log; use as a context manager.

    Rows are buffered per table and written as one Parquet row group whenever a table's buffer
    reaches ``row_group_rows`` rows or ``row_group_values`` list values; each writing session
    makes one new part file per table it writes.  Nothing is visible to readers until
    :meth:`close` (the end of the ``with`` block) commits: part files are moved into place and
    the manifest is replaced atomically.  If the block raises, :meth:`abort` deletes every
    temporary file and the log stays as it was (a new log directory is removed again).

    Args:
        path: the log directory.
        mode: ``"x"`` creates a new log (refused if ``path`` already holds one); ``"a"``
            appends to an existing log (or creates one).  Appended rows must not go back in
            time relative to the rows already in each table.
        metadata: JSON-serialisable dict stored in the manifest (merged into an existing log's
            metadata when appending).
        row_group_rows, row_group_values: row-group size limits (rows, list values).

    Raises:
        LogError: naming the table file, field and row of a rejected row (timestamps going
            backwards, NaN poses, unknown sensor type, ...); at :meth:`close`, a sensor id used
            by a data table with no mounting pose.
    """

    def __init__(self, path, *, mode: str = "x", metadata: Mapping | None = None,
                 row_group_rows: int = 65536, row_group_values: int = 1 << 22):
        if mode not in ("x", "a"):
            raise ValueError(f"mode must be 'x' (create) or 'a' (append), got {mode!r}")
        self.path = pathlib.Path(path)
        self._rg_rows = int(row_group_rows)
        self._rg_values = int(row_group_values)
        if self._rg_rows < 1 or self._rg_values < 1:
            raise ValueError("row_group_rows and row_group_values must be >= 1")
        meta = dict(metadata or {})
        try:
            json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"metadata must be JSON-serialisable: {e}") from None
        self._created_dir = False
        exists = (self.path / MANIFEST).exists()
        if exists and mode == "x":
            raise LogError("a log exists here already (use mode='a' to append)",
                           file=self.path / MANIFEST)
        if exists:
            old = Log(self.path, validate=True)
            self._manifest = old.manifest
            self._manifest.setdefault("metadata", {}).update(meta)
            self._sensors = {str(s): (old.sensors.type[i],) + old.sensors.pose(s)
                             for i, s in enumerate(old.sensors.sensor_id)}
            self._last_t = {n: max((m for p in old._parts[n] for m in p.t_max), default=-math.inf)
                            for n in TIMED_TABLES}
        else:
            if not self.path.exists():
                self.path.mkdir(parents=True)
                self._created_dir = True
            elif not self.path.is_dir():
                raise LogError("log path exists and is not a directory", file=self.path)
            self._manifest = {"format": FORMAT, "version": VERSION, "metadata": meta,
                              "tables": {}}
            self._sensors = {}
            self._last_t = {n: -math.inf for n in TIMED_TABLES}
        self._manifest["units"] = dict(UNITS)
        self._sensors_changed = not exists
        self._used_ids: dict[str, tuple[str, int]] = {}
        self._buf = {n: [] for n in TIMED_TABLES}   # lists of column dicts
        self._buf_rows = dict.fromkeys(TIMED_TABLES, 0)
        self._buf_values = dict.fromkeys(TIMED_TABLES, 0)
        self._writers: dict[str, pq.ParquetWriter] = {}
        self._tmp: dict[str, PendingFile] = {}
        self._final: dict[str, pathlib.Path] = {}
        self._rows_written = dict.fromkeys(TIMED_TABLES, 0)
        self._stats: dict[str, list[float]] = {}
        self._closed = False

    # -- context manager ----------------------------------------------------------------------

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- helpers ------------------------------------------------------------------------------

    def _part_name(self, table: str) -> pathlib.Path:
        if table not in self._final:
            used = {p["file"] for e in self._manifest["tables"].values() for p in e["parts"]}
            k = 0
            while f"{table}-{k:05d}.parquet" in used or (self.path / f"{table}-{k:05d}.parquet").exists():
                k += 1
            self._final[table] = self.path / f"{table}-{k:05d}.parquet"
        return self._final[table]

    def _check_open(self):
        if self._closed:
            raise ValueError("this LogWriter is closed")

    def _append(self, table: str, cols: dict, n: int, values: int = 0) -> None:
        file = self._part_name(table)
        row0 = self._rows_written[table] + self._buf_rows[table]
        scalars = {k: v for k, v in cols.items() if k != _LIST_COLUMNS.get(table)}
        self._last_t[table] = _check_scalars(table, scalars, file=file, row0=row0,
                                             last_t=self._last_t[table])
        if "sensor_id" in cols:
            for i, s in enumerate(cols["sensor_id"]):
                self._used_ids.setdefault(s, (file, row0 + i))
        self._buf[table].append(cols)
        self._buf_rows[table] += n
        self._buf_values[table] += values
        if self._buf_rows[table] >= self._rg_rows or self._buf_values[table] >= self._rg_values:
            self._flush_table(table)

    def _flush_table(self, table: str) -> None:
        chunks = self._buf[table]
        if not chunks:
            return
        schema = SCHEMAS[table]
        arrays = []
        lname = _LIST_COLUMNS.get(table)
        for f in schema:
            if f.name == lname:
                lists = [a for c in chunks for a in c[f.name]]
                lens = np.fromiter((a.size for a in lists), np.int64, len(lists))
                offs = np.concatenate([[0], np.cumsum(lens)]).astype(np.int32)
                vals = (np.concatenate(lists) if lists else np.zeros(0)).astype(np.float32)
                arrays.append(pa.ListArray.from_arrays(pa.array(offs, pa.int32()),
                                                       pa.array(vals, pa.float32())))
            else:
                v = np.concatenate([c[f.name] for c in chunks])
                arrays.append(pa.array(v.tolist() if v.dtype == object else v, type=f.type))
        tab = pa.Table.from_arrays(arrays, schema=schema)
        if table not in self._writers:
            self._tmp[table] = pending = PendingFile(self._part_name(table), fsync=True)
            self._writers[table] = pq.ParquetWriter(pending.tmp, schema)
        self._writers[table].write_table(tab, row_group_size=self._rg_rows)
        t = tab.column("t").to_numpy()
        st = self._stats.setdefault(table, [math.inf, -math.inf])
        st[0], st[1] = min(st[0], float(t[0])), max(st[1], float(t[-1]))
        self._rows_written[table] += len(tab)
        self._buf[table] = []
        self._buf_rows[table] = self._buf_values[table] = 0

    # -- public writing API -------------------------------------------------------------------

    def add_sensor(self, sensor_id: str, type: str, *, x: float, y: float, z: float = 0.0,
                   yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> None:
        """Declare a sensor and its mounting pose on the robot (m, rad).

        Declaring an id again with the same values is a no-op; with other values it is refused.
        """
        self._check_open()
        file = self._part_name("sensors")
        cols = {"sensor_id": _col("sensor_id", sensor_id, 1, object, file, len(self._sensors)),
                "type": _col("type", type, 1, object, file, len(self._sensors))}
        for k, v in (("x", x), ("y", y), ("z", z), ("yaw", yaw), ("pitch", pitch), ("roll", roll)):
            cols[k] = _col(k, v, 1, np.float64, file, len(self._sensors))
        _check_scalars("sensors", cols, file=file, row0=len(self._sensors), last_t=-math.inf)
        sid = cols["sensor_id"][0]
        rec = (cols["type"][0],) + tuple(float(cols[k][0]) for k in
                                         ("x", "y", "z", "yaw", "pitch", "roll"))
        if sid in self._sensors:
            if self._sensors[sid] != rec:
                raise LogError(f"sensor {sid!r} is declared already with another type or pose "
                               f"{self._sensors[sid]}", file=file, field="sensor_id")
            return
        self._sensors[sid] = rec
        self._sensors_changed = True

    def write_ranges(self, t, sensor_id, range, *, min_range, max_range, fov) -> None:
        """Append ``B`` range readings; every argument broadcasts to ``t``'s ``(B,)`` shape.

        Args:
            t: ``(B,)`` timestamps (s), non-decreasing and not before earlier rows.
            sensor_id: str or ``(B,)`` str.
            range, min_range, max_range: metres (``range`` may be NaN / +-inf).
            fov: full opening angle (rad).
        """
        self._check_open()
        file, row0 = self._part_name("ranges"), self._rows_written["ranges"] + self._buf_rows["ranges"]
        tt = np.atleast_1d(_col("t", t, np.size(t), np.float64, file, row0)).reshape(-1)
        n = tt.size
        cols = {"t": tt, "sensor_id": _col("sensor_id", sensor_id, n, object, file, row0)}
        for k, v in (("range", range), ("min_range", min_range), ("max_range", max_range),
                     ("fov", fov)):
            cols[k] = _col(k, v, n, np.float32, file, row0)
        self._append("ranges", cols, n)

    def write_poses(self, t, x, y, yaw, z=0.0) -> None:
        """Append ``P`` robot poses: ``t`` (s), ``x, y, z`` (m), ``yaw`` (rad), broadcast to
        ``t``'s shape."""
        self._check_open()
        file, row0 = self._part_name("poses"), self._rows_written["poses"] + self._buf_rows["poses"]
        tt = np.atleast_1d(_col("t", t, np.size(t), np.float64, file, row0)).reshape(-1)
        n = tt.size
        cols = {"t": tt}
        for k, v in (("x", x), ("y", y), ("z", z), ("yaw", yaw)):
            cols[k] = _col(k, v, n, np.float64, file, row0)
        self._append("poses", cols, n)

    def write_gps(self, t, lat, lon) -> None:
        """Append ``G`` GPS fixes: ``t`` (s), ``lat, lon`` (deg), broadcast to ``t``'s shape."""
        self._check_open()
        file, row0 = self._part_name("gps"), self._rows_written["gps"] + self._buf_rows["gps"]
        tt = np.atleast_1d(_col("t", t, np.size(t), np.float64, file, row0)).reshape(-1)
        n = tt.size
        cols = {"t": tt, "lat": _col("lat", lat, n, np.float64, file, row0),
                "lon": _col("lon", lon, n, np.float64, file, row0)}
        self._append("gps", cols, n)

    def _one(self, table, t, sensor_id):
        file, row0 = self._part_name(table), self._rows_written[table] + self._buf_rows[table]
        if np.ndim(t) != 0:
            raise LogError(f"t must be a scalar for one {table} row, got shape {np.shape(t)}",
                           file=file, field="t", row=row0)
        return file, row0, {"t": _col("t", t, 1, np.float64, file, row0),
                            "sensor_id": _col("sensor_id", sensor_id, 1, object, file, row0)}

    def write_cloud(self, t: float, sensor_id: str, points) -> None:
        """Append one point cloud: ``points`` ``(N, 3)`` (m, camera frame: x forward, y left,
        z up) seen by ``sensor_id`` at ``t`` (s)."""
        self._check_open()
        file, row0, cols = self._one("clouds", t, sensor_id)
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 3 or p.dtype.kind not in ("f", "i", "u"):
            raise LogError(f"points must be a numeric (N, 3) array, got shape {p.shape} dtype "
                           f"{p.dtype}", file=file, field="points", row=row0)
        cols["points"] = [p.astype(np.float32).reshape(-1)]
        self._append("clouds", cols, 1, p.size)

    def write_depth_image(self, t: float, sensor_id: str, depth, *, fx: float, fy: float,
                          cx: float, cy: float) -> None:
        """Append one depth image: ``depth`` ``(H, W)`` (m along the optical axis, 0 = no
        return) with pinhole intrinsics ``fx, fy, cx, cy`` (px)."""
        self._check_open()
        file, row0, cols = self._one("depth_images", t, sensor_id)
        d = np.asarray(depth)
        if d.ndim != 2 or d.dtype.kind not in ("f", "i", "u"):
            raise LogError(f"depth must be a numeric (H, W) array, got shape {d.shape} dtype "
                           f"{d.dtype}", file=file, field="depth", row=row0)
        cols["width"] = np.asarray([d.shape[1]], np.int32)
        cols["height"] = np.asarray([d.shape[0]], np.int32)
        for k, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
            cols[k] = _col(k, v, 1, np.float64, file, row0)
        cols["depth"] = [d.astype(np.float32).reshape(-1)]
        self._append("depth_images", cols, 1, d.size)

    def write_echo(self, t: float, sensor_id: str, samples, *, spacing: float) -> None:
        """Append one sonar echo profile: ``samples`` ``(S,)`` with ``spacing`` metres between
        samples."""
        self._check_open()
        file, row0, cols = self._one("echoes", t, sensor_id)
        s = np.asarray(samples)
        if s.ndim != 1 or s.dtype.kind not in ("f", "i", "u"):
            raise LogError(f"samples must be a numeric (S,) array, got shape {s.shape} dtype "
                           f"{s.dtype}", file=file, field="samples", row=row0)
        cols["spacing"] = _col("spacing", spacing, 1, np.float64, file, row0)
        cols["samples"] = [s.astype(np.float32)]
        self._append("echoes", cols, 1, s.size)

    def flush(self) -> None:
        """Write every buffered row as row groups of the (still temporary) part files."""
        self._check_open()
        for n in TIMED_TABLES:
            self._flush_table(n)

    # -- commit / abort -----------------------------------------------------------------------

    def close(self) -> None:
        """Commit: write the remaining rows, move the part files into place, then replace the
        manifest.  Refuses (and aborts) when a data row names a sensor with no mounting pose."""
        if self._closed:
            return
        try:
            self.flush()
            for sid, (file, row) in self._used_ids.items():
                if sid not in self._sensors:
                    raise LogError(f"sensor {sid!r} has no mounting pose (declare it with "
                                   f"add_sensor)", file=file, field="sensor_id", row=row)
            tables = self._manifest["tables"]
            if self._sensors_changed:
                self._tmp["sensors"] = pending = PendingFile(self._part_name("sensors"), fsync=True)
                ids = list(self._sensors)
                arrays = [pa.array(ids, _STR), pa.array([self._sensors[s][0] for s in ids], _STR)]
                arrays += [pa.array([self._sensors[s][k] for s in ids], _F64) for k in range(1, 7)]
                pq.write_table(pa.Table.from_arrays(arrays, schema=SCHEMAS["sensors"]), pending.tmp)
            for w in self._writers.values():
                w.close()
            self._writers = {}
            for pending in self._tmp.values():
                pending.commit()
            old_sensor_files = []
            if self._sensors_changed:
                old_sensor_files = [p["file"] for p in tables.get("sensors", {}).get("parts", [])]
                tables["sensors"] = {"parts": [{"file": self._final["sensors"].name,
                                                "rows": len(self._sensors)}]}
            for table, (lo, hi) in self._stats.items():
                tables.setdefault(table, {"parts": []})["parts"].append(
                    {"file": self._final[table].name, "rows": self._rows_written[table],
                     "t_min": lo, "t_max": hi})
            _write_json_atomic(self.path / MANIFEST, self._manifest)
        except BaseException:
            self.abort()
            raise
        self._tmp = {}
        self._closed = True
        for f in old_sensor_files:  # superseded by the new sensors part
            (self.path / f).unlink(missing_ok=True)

    def abort(self) -> None:
        """Drop everything written by this session; the log stays as it was before."""
        for w in self._writers.values():
            try:
                w.close()
            except Exception:  # the file is deleted below anyway
                pass
        self._writers = {}
        for pending in self._tmp.values():
            pending.discard()
        self._tmp = {}
        # part files already moved into place but not listed by the committed manifest
        committed = set()
        if (self.path / MANIFEST).exists():
            try:
                m = json.loads((self.path / MANIFEST).read_text(encoding="utf-8"))
                committed = {p["file"] for e in m["tables"].values() for p in e["parts"]}
            except (OSError, ValueError, KeyError, TypeError):
                committed = {f.name for f in self._final.values()}  # unsure: delete nothing
        for final in self._final.values():
            if final.name not in committed:
                final.unlink(missing_ok=True)
        if self._created_dir and self.path.is_dir() and not any(self.path.iterdir()):
            self.path.rmdir()
        self._closed = True


__all__ = ["FORMAT", "VERSION", "MANIFEST", "SENSOR_TYPES", "UNITS", "SCHEMAS", "TABLES",
           "TIMED_TABLES", "LogError", "Sensors", "Ranges", "Poses", "Clouds", "DepthImages",
           "Echoes", "Gps", "LogChunk", "Log", "LogWriter", "open_log"]
