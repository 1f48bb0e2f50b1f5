"""Tables of the jaxfusion log (:mod:`jaxfusion.io.log`): schemas, NumPy table types and the
row checks shared by the writer and the reader.

Private: everything public here is re-exported by :mod:`jaxfusion.io.log`, which documents the
format.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import pyarrow as pa

FORMAT = "jaxfusion-log"
VERSION = 1
MANIFEST = "manifest.json"
#: sensor types a ``sensors`` row may declare
SENSOR_TYPES = ("ultrasound", "sonar", "camera", "infrared")

# Bounds beyond which a value is damage, not data (checked on load)
MAX_STAMP_S = 1e10      # s: Unix time before the year 2286, or time since a run's start
MAX_POSITION_M = 2e7    # m: half the Earth's circumference (UTM northings reach 1e7)
MAX_MOUNT_M = 100.0     # m: a sensor's mounting offset on its robot
MAX_ANGLE_RAD = 100.0   # rad: angles are not normalised, but never this far wound

#: units of every column, written to the manifest
UNITS = {
    "t": "s",
    "x": "m", "y": "m", "z": "m",
    "yaw": "rad", "pitch": "rad", "roll": "rad",
    "range": "m", "min_range": "m", "max_range": "m", "fov": "rad (full opening angle)",
    "points": "m (camera frame: x forward, y left, z up; flattened x y z)",
    "depth": "m (along the optical axis; 0 = no return)",
    "fx": "px", "fy": "px", "cx": "px", "cy": "px", "width": "px", "height": "px",
    "spacing": "m", "samples": "sensor units",
    "lat": "deg (WGS-84)", "lon": "deg (WGS-84)",
}

_F64, _F32, _I32, _STR = pa.float64(), pa.float32(), pa.int32(), pa.string()
_LIST = pa.list_(pa.float32())

#: the Arrow schema of every table
SCHEMAS: dict[str, pa.Schema] = {
    "sensors": pa.schema([("sensor_id", _STR), ("type", _STR), ("x", _F64), ("y", _F64),
                          ("z", _F64), ("yaw", _F64), ("pitch", _F64), ("roll", _F64)]),
    "ranges": pa.schema([("t", _F64), ("sensor_id", _STR), ("range", _F32),
                         ("min_range", _F32), ("max_range", _F32), ("fov", _F32)]),
    "poses": pa.schema([("t", _F64), ("x", _F64), ("y", _F64), ("z", _F64), ("yaw", _F64)]),
    "clouds": pa.schema([("t", _F64), ("sensor_id", _STR), ("points", _LIST)]),
    "depth_images": pa.schema([("t", _F64), ("sensor_id", _STR), ("width", _I32),
                               ("height", _I32), ("fx", _F64), ("fy", _F64), ("cx", _F64),
                               ("cy", _F64), ("depth", _LIST)]),
    "echoes": pa.schema([("t", _F64), ("sensor_id", _STR), ("spacing", _F64),
                         ("samples", _LIST)]),
    "gps": pa.schema([("t", _F64), ("lat", _F64), ("lon", _F64)]),
}
TABLES = tuple(SCHEMAS)
#: tables with a time column, in the order a :class:`LogChunk` lists them
TIMED_TABLES = tuple(n for n in TABLES if n != "sensors")
_LIST_COLUMNS = {"clouds": "points", "depth_images": "depth", "echoes": "samples"}
_COLUMN_TYPES = {f.name: f.type for s in SCHEMAS.values() for f in s}


class LogError(ValueError):
    """A log that cannot be written or read as it stands.

    Attributes:
        file: path of the offending file (a part file or the manifest), or None.
        field: the column or manifest key at fault, or None.
        row: 0-based row within ``file``, or None.
    """

    def __init__(self, message: str, *, file=None, field: str | None = None,
                 row: int | None = None):
        self.file = None if file is None else str(file)
        self.field = field
        self.row = row
        where = [self.file or "<log>"]
        if field is not None:
            where.append(f"field {field!r}")
        if row is not None:
            where.append(f"row {row}")
        self.reason = message
        super().__init__(f"{', '.join(where)}: {message}")


# ----------------------------------------------------------------------------------------------
# in-memory tables (NumPy)


@dataclasses.dataclass(frozen=True)
class Sensors:
    """The sensors of a run and their mounting poses on the robot.  ``K`` sensors.

    Attributes:
        sensor_id: ``(K,)`` object array of str.
        type: ``(K,)`` object array of str, each one of :data:`SENSOR_TYPES`.
        x, y, z: ``(K,)`` float64 mounting position in the robot frame (m).
        yaw, pitch, roll: ``(K,)`` float64 mounting orientation (rad,
            ``R = Rz(yaw) Ry(pitch) Rx(roll)``).
    """

    sensor_id: np.ndarray
    type: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray

    def __len__(self) -> int:
        return len(self.sensor_id)

    def index(self, sensor_id: str) -> int:
        """Row of ``sensor_id``; ``KeyError`` naming it when absent."""
        hits = np.flatnonzero(self.sensor_id == sensor_id)
        if hits.size == 0:
            raise KeyError(f"no sensor {sensor_id!r}; sensors are {list(self.sensor_id)}")
        return int(hits[0])

    def pose(self, sensor_id: str) -> tuple[float, float, float, float, float, float]:
        """Mounting pose ``(x, y, z, yaw, pitch, roll)`` of ``sensor_id`` (m, rad)."""
        i = self.index(sensor_id)
        return tuple(float(getattr(self, f)[i]) for f in ("x", "y", "z", "yaw", "pitch", "roll"))


@dataclasses.dataclass(frozen=True)
class Ranges:
    """``B`` time-stamped range readings.

    Attributes:
        t: ``(B,)`` float64 (s).
        sensor_id: ``(B,)`` object array of str.
        range, min_range, max_range: ``(B,)`` float32 (m); ``range`` may be NaN or +/-inf.
        fov: ``(B,)`` float32 full opening angle (rad).
    """

    t: np.ndarray
    sensor_id: np.ndarray
    range: np.ndarray
    min_range: np.ndarray
    max_range: np.ndarray
    fov: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclasses.dataclass(frozen=True)
class Poses:
    """``P`` robot poses.  ``t`` (s), ``x, y, z`` (m), ``yaw`` (rad), each ``(P,)`` float64."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclasses.dataclass(frozen=True)
class Clouds:
    """``F`` depth point clouds stored flat.

    Attributes:
        t: ``(F,)`` float64 (s).
        sensor_id: ``(F,)`` object array of str.
        points: ``(P, 3)`` float32, all frames' points one after another (m, camera frame).
        offsets: ``(F + 1,)`` int64; frame ``i`` is ``points[offsets[i]:offsets[i + 1]]``.
    """

    t: np.ndarray
    sensor_id: np.ndarray
    points: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def cloud(self, i: int) -> np.ndarray:
        """``(N_i, 3)`` float32 points of frame ``i``."""
        return self.points[self.offsets[i]:self.offsets[i + 1]]


@dataclasses.dataclass(frozen=True)
class DepthImages:
    """``F`` depth images with their pinhole intrinsics.

    Attributes:
        t: ``(F,)`` float64 (s).
        sensor_id: ``(F,)`` object array of str.
        width, height: ``(F,)`` int32 (pixels).
        fx, fy, cx, cy: ``(F,)`` float64 (pixels).
        depth: ``(sum H W,)`` float32, every image row-major one after another (m; 0 = none).
        offsets: ``(F + 1,)`` int64 into ``depth``.
    """

    t: np.ndarray
    sensor_id: np.ndarray
    width: np.ndarray
    height: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    depth: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def image(self, i: int) -> np.ndarray:
        """``(height, width)`` float32 depth image ``i`` (m)."""
        return self.depth[self.offsets[i]:self.offsets[i + 1]].reshape(
            int(self.height[i]), int(self.width[i]))


@dataclasses.dataclass(frozen=True)
class Echoes:
    """``F`` sonar echo profiles.

    Attributes:
        t: ``(F,)`` float64 (s).
        sensor_id: ``(F,)`` object array of str.
        spacing: ``(F,)`` float64 range between samples (m).
        samples: ``(S,)`` float32, every profile one after another.
        offsets: ``(F + 1,)`` int64 into ``samples``.
    """

    t: np.ndarray
    sensor_id: np.ndarray
    spacing: np.ndarray
    samples: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def profile(self, i: int) -> np.ndarray:
        """``(S_i,)`` float32 samples of profile ``i``."""
        return self.samples[self.offsets[i]:self.offsets[i + 1]]


@dataclasses.dataclass(frozen=True)
class Gps:
    """``G`` GPS fixes: ``t`` (s), ``lat, lon`` (deg), each ``(G,)`` float64."""

    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


_CLASSES = {"sensors": Sensors, "ranges": Ranges, "poses": Poses, "clouds": Clouds,
            "depth_images": DepthImages, "echoes": Echoes, "gps": Gps}


@dataclasses.dataclass(frozen=True)
class LogChunk:
    """Everything a log holds with ``t0 <= t < t1`` (s), one attribute per timed table."""

    t0: float
    t1: float
    ranges: Ranges
    poses: Poses
    clouds: Clouds
    depth_images: DepthImages
    echoes: Echoes
    gps: Gps


# ----------------------------------------------------------------------------------------------
# checks shared by the writer and the reader


def _np_dtype(t: pa.DataType):
    return {pa.float64(): np.float64, pa.float32(): np.float32, pa.int32(): np.int32}.get(t, object)


def _first_bad(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return None if idx.size == 0 else int(idx[0])


def _check_scalars(table: str, cols: Mapping[str, np.ndarray], *, file, row0: int,
                   last_t: float) -> float:
    """Check the scalar columns of ``rows`` of ``table``; return the last timestamp.

    ``row0`` is the file row of the first row here, ``last_t`` the last timestamp before it.
    """

    def bad(field, mask, what):
        i = _first_bad(mask)
        if i is not None:
            v = cols[field][i]
            v = v.item() if hasattr(v, "item") else v
            raise LogError(f"{what} (got {v!r})", file=file, field=field, row=row0 + i)

    if "t" in cols:
        t = cols["t"]
        bad("t", ~np.isfinite(t), "timestamp must be finite")
        bad("t", np.abs(t) > MAX_STAMP_S, f"timestamp must lie within +/-{MAX_STAMP_S:.0e} s (Unix time before "
            f"the year 2286; a larger stamp is damage)")
        if t.size:
            prev = np.concatenate([[last_t], t[:-1]])
            i = _first_bad(t < prev)
            if i is not None:
                raise LogError(f"timestamps go backwards in table {table!r}: t={float(t[i])!r} "
                               f"after t={float(prev[i])!r}", file=file, field="t", row=row0 + i)
            last_t = float(t[-1])
    if table in ("sensors", "poses"):
        names = ("x", "y", "z", "yaw") + (("pitch", "roll") if table == "sensors" else ())
        kind = "mounting pose" if table == "sensors" else "robot pose"
        for f in names:
            bad(f, ~np.isfinite(cols[f]), f"{kind} must be finite")
        limit = MAX_MOUNT_M if table == "sensors" else MAX_POSITION_M
        for f in ("x", "y", "z"):
            bad(f, np.abs(cols[f]) > limit, f"{kind} {f} must lie within +/-{limit:g} m")
        for f in names[3:]:
            bad(f, np.abs(cols[f]) > MAX_ANGLE_RAD, f"{kind} {f} must lie within +/-{MAX_ANGLE_RAD:g} rad")
    if table == "sensors":
        bad("type", ~np.isin(cols["type"], np.asarray(SENSOR_TYPES, dtype=object)),
            f"sensor type must be one of {SENSOR_TYPES}")
        bad("sensor_id", np.asarray([not s for s in cols["sensor_id"]], bool),
            "sensor id must be a non-empty string")
    elif table == "ranges":
        bad("min_range", ~(np.isfinite(cols["min_range"]) & (cols["min_range"] >= 0)),
            "min_range must be finite and >= 0")
        bad("max_range", ~(np.isfinite(cols["max_range"]) & (cols["max_range"] >= cols["min_range"])),
            "max_range must be finite and >= min_range")
        bad("fov", ~(np.isfinite(cols["fov"]) & (cols["fov"] >= 0)), "fov must be finite and >= 0")
    elif table == "depth_images":
        for f in ("width", "height"):
            bad(f, ~(cols[f] > 0), f"{f} must be > 0")
        for f in ("fx", "fy"):
            bad(f, ~(np.isfinite(cols[f]) & (cols[f] > 0)), f"{f} must be finite and > 0")
        for f in ("cx", "cy"):
            bad(f, ~np.isfinite(cols[f]), f"{f} must be finite")
    elif table == "echoes":
        bad("spacing", ~(np.isfinite(cols["spacing"]) & (cols["spacing"] > 0)),
            "spacing must be finite and > 0")
    elif table == "gps":
        bad("lat", ~(np.abs(cols["lat"]) <= 90.0), "latitude must be in [-90, 90]")
        bad("lon", ~(np.abs(cols["lon"]) <= 180.0), "longitude must be in [-180, 180]")
    return last_t


def _check_sensor_ids(ids: np.ndarray, known: set, *, file, row0: int) -> None:
    i = _first_bad(~np.isin(ids, np.asarray(sorted(known), dtype=object)))
    if i is not None:
        s = ids[i]
        raise LogError(f"sensor {s!r} has no mounting pose (it is not in the sensors table)",
                       file=file, field="sensor_id", row=row0 + i)


def _check_list_lengths(table: str, lengths: np.ndarray, cols, *, file, row0: int) -> None:
    if table == "clouds":
        i = _first_bad(lengths % 3 != 0)
        if i is not None:
            raise LogError(f"points holds {lengths[i]} values, not a multiple of 3", file=file,
                           field="points", row=row0 + i)
    elif table == "depth_images":
        want = cols["width"].astype(np.int64) * cols["height"].astype(np.int64)
        i = _first_bad(lengths != want)
        if i is not None:
            raise LogError(f"depth holds {lengths[i]} values, expected height * width = "
                           f"{want[i]}", file=file, field="depth", row=row0 + i)


def _type_ok(actual: pa.DataType, expected: pa.DataType) -> bool:
    if pa.types.is_string(expected):
        return pa.types.is_string(actual) or pa.types.is_large_string(actual)
    if pa.types.is_list(expected):
        return ((pa.types.is_list(actual) or pa.types.is_large_list(actual))
                and actual.value_type == expected.value_type)
    return actual == expected


def _check_schema(table: str, schema: pa.Schema, file) -> None:
    want = SCHEMAS[table]
    for f in want:
        if f.name not in schema.names:
            raise LogError(f"missing column (table {table!r} needs {want.names})", file=file,
                           field=f.name)
    for f in schema:
        if f.name not in want.names:
            raise LogError(f"unexpected column in table {table!r} (columns are {want.names})",
                           file=file, field=f.name)
        exp = want.field(f.name).type
        if not _type_ok(f.type, exp):
            raise LogError(f"column has type {f.type}, expected {exp}", file=file, field=f.name)


def _scalar_numpy(tab: pa.Table, name: str, *, file=None, row0: int = 0) -> np.ndarray:
    col = tab.column(name)
    dt = _np_dtype(_COLUMN_TYPES[name])
    if dt is object:
        try:
            return np.asarray(col.to_pylist(), dtype=object)
        except UnicodeDecodeError:  # a damaged string page: Parquet keeps no checksum by default
            row = next((i for i in range(len(col)) if not _decodes(col, i)), 0)
            raise LogError("string is not UTF-8 text (damaged data)", file=file, field=name,
                           row=row0 + row) from None
    return col.to_numpy().astype(dt, copy=False)


def _decodes(col, i: int) -> bool:
    try:
        col[i].as_py()
    except UnicodeDecodeError:
        return False
    return True



def _check_nulls(tab: pa.Table, file, row0: int) -> None:
    for name in tab.column_names:
        col = tab.column(name)
        if col.null_count:
            mask = col.is_null().to_numpy(zero_copy_only=False)
            raise LogError("null value (every column is non-null)", file=file, field=name,
                           row=row0 + int(np.flatnonzero(mask)[0]))


def _list_parts(col) -> tuple[np.ndarray, np.ndarray]:
    """Flat float32 values and int64 offsets (starting at 0) of a list column."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if len(arr) == 0:
        return np.zeros(0, np.float32), np.zeros(1, np.int64)
    offs = arr.offsets.to_numpy().astype(np.int64)
    values = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    return values, offs - offs[0]


def _from_arrow(table: str, tab: pa.Table, *, file=None, row0: int = 0):
    """Build the NumPy table object of ``table`` from an Arrow table (checks list lengths)."""
    out = {}
    for f in SCHEMAS[table]:
        if table in _LIST_COLUMNS and f.name == _LIST_COLUMNS[table]:
            continue
        out[f.name] = _scalar_numpy(tab, f.name, file=file, row0=row0)
    if table in _LIST_COLUMNS:
        lname = _LIST_COLUMNS[table]
        values, offs = _list_parts(tab.column(lname))
        _check_list_lengths(table, np.diff(offs), out, file=file, row0=row0)
        if table == "clouds":
            values, offs = values.reshape(-1, 3), offs // 3
        out[lname] = values
        out["offsets"] = offs
    return _CLASSES[table](**out)


def _empty(table: str):
    return _from_arrow(table, SCHEMAS[table].empty_table())


def _concat(table: str, parts: list):
    if not parts:
        return _empty(table)
    if len(parts) == 1:
        return parts[0]
    out = {}
    for f in dataclasses.fields(_CLASSES[table]):
        vals = [getattr(p, f.name) for p in parts]
        if f.name == "offsets":
            acc, pieces = 0, [np.zeros(1, np.int64)]
            for o in vals:
                pieces.append(o[1:] + acc)
                acc += int(o[-1])
            out[f.name] = np.concatenate(pieces)
        else:
            out[f.name] = np.concatenate(vals)
    return _CLASSES[table](**out)
