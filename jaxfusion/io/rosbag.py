"""Convert ROS 1 ``.bag`` and ROS 2 (``.db3`` sqlite3, ``.mcap``) recordings to a jaxfusion log.

Reading is done by ``rosbags.highlevel.AnyReader`` (message definitions come from the bag, or
from the ROS 1 Noetic / ROS 2 Humble typestores when the bag has none).  :func:`convert` maps:

==============================  =============================================================
``sensor_msgs/Range``           ``ranges`` rows (``range, min_range, max_range,
                                field_of_view``); the sensor type is ``"ultrasound"`` or
                                ``"infrared"`` from ``radiation_type`` (override per topic with
                                ``sensor_types``, e.g. ``{"/sonar": "sonar"}``).
``sensor_msgs/PointCloud2``     ``clouds`` rows: fields ``x, y, z`` (FLOAT32 or FLOAT64, either
                                byte order, any ``point_step`` / ``row_step``); points with a
                                non-finite coordinate are dropped.
``sensor_msgs/Image`` (depth)   ``depth_images`` rows: ``16UC1`` / ``mono16`` (mm) or ``32FC1``
                                (m), converted to float32 metres (0 stays "no return"), with
                                ``fx, fy, cx, cy`` from the matching ``sensor_msgs/CameraInfo``
                                (same namespace, e.g. ``/cam/depth/image_raw`` and
                                ``/cam/depth/camera_info``, else same ``frame_id``; the latest
                                one received at or before the image, else the first one).
``nav_msgs/Odometry``           ``poses`` rows (``x, y, z`` and the yaw of the quaternion).
``tf2_msgs/TFMessage``          ``/tf_static`` and ``/tf`` build the transform tree.  Each
                                sensor's mounting pose is its ``frame_id`` relative to
                                ``base_frame``, composed through the tree (static transforms,
                                then the latest dynamic ones).  Without an Odometry topic the
                                robot pose is ``base_frame`` in the root of its tree (for
                                example ``odom -> base_link``, or ``map -> odom -> base_link``),
                                one row per dynamic transform whose child is ``base_frame``.
``sensor_msgs/NavSatFix``       ``gps`` rows (messages with status ``NO_FIX`` are not used).
==============================  =============================================================

A sensor is a ``(topic, header.frame_id)`` pair.  Its id in the log is the topic name when the
topic carries one ``frame_id`` (the usual case), else ``topic:frame_id`` for each of its frames
(drivers that publish every sonar of a ring on one topic).  Mounting poses given to
:func:`convert` (``mounts=``, from Python or a file read by :func:`load_mounts`) take precedence
over /tf_static for their sensor.  Frames: a Range sensor's beam axis is the ``x`` axis of its
frame.  Images use the optical convention (``z`` forward, ``x`` right, ``y`` down), as
``sensor_msgs/Image`` specifies: the mounting pose stored for a depth camera is that of the
camera body frame (x forward, y left, z up) with the same origin, so
:func:`jaxfusion.indoor.preprocess.depth_to_points` applies unchanged.  A point cloud whose ``frame_id``
contains ``"optical"`` (REP 103) is rotated into the body convention the same way; any roll of
a cloud's frame is then applied to its points, so a cloud's mounting pose has ``roll = 0``.

Timestamps are the message ``header.stamp`` (``stamp="header"``, the bag time when the stamp is
zero) or the bag's receive time (``stamp="bag"``), in seconds.  Rows are re-ordered per table
within a sliding window of ``reorder_s`` seconds, so header stamps slightly out of order are
fine; a row older than the rows already written is not.

Nothing is dropped silently: every message that is not converted (it cannot be deserialised,
its payload is malformed, its frame has no transform to ``base_frame``, its image has no
CameraInfo, ...) is listed in :attr:`ConversionReport.failed` as ``(topic, timestamp, reason)``.
A bag that cannot be opened or read raises :class:`BagError` naming the file, and no log is
written (the log writer commits only at the end).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from jaxfusion.frames import OPTICAL_FROM_BODY, invert_transform, quat_to_matrix, rotation_x, yaw_pitch_roll
from jaxfusion.io.log import SENSOR_TYPES, LogError, LogWriter

#: message types :func:`convert` reads, and what it makes of them
SUPPORTED_TYPES = {
    "sensor_msgs/msg/Range": "range",
    "sensor_msgs/msg/PointCloud2": "cloud",
    "sensor_msgs/msg/Image": "image",
    "sensor_msgs/msg/CameraInfo": "camera_info",
    "nav_msgs/msg/Odometry": "odometry",
    "tf2_msgs/msg/TFMessage": "tf",
    "tf/msg/tfMessage": "tf",
    "sensor_msgs/msg/NavSatFix": "gps",
}
_TABLE_OF = {"range": "ranges", "cloud": "clouds", "image": "depth_images",
             "odometry": "poses", "gps": "gps"}

class BagError(ValueError):
    """A bag that cannot be opened or read.  ``file`` is its path; ``topic`` and
    ``timestamp`` (ns) name the last message read before the failure, when there is one."""

    def __init__(self, message: str, *, file, topic: str | None = None,
                 timestamp: int | None = None):
        self.file, self.topic, self.timestamp = str(file), topic, timestamp
        where = self.file
        if topic is not None:
            where += f", after message on {topic!r} at t={timestamp} ns"
        super().__init__(f"{where}: {message}")


class FailedMessage(NamedTuple):
    """A message that was not converted: its topic, bag timestamp (ns) and why.  ``frame`` is
    the ``frame_id`` that has no mounting pose, when that is why (else None)."""

    topic: str
    timestamp: int
    reason: str
    frame: str | None = None


class Cause(NamedTuple):
    """Messages of one topic that failed for one reason (:meth:`ConversionReport.causes`)."""

    topic: str
    reason: str
    count: int
    frame: str | None = None


class MountsError(ValueError):
    """A mounting pose that is not usable: ``file`` (None for a Python mapping), ``frame`` (the
    key of the entry) and ``field`` (None when the whole entry or file is at fault) say where."""

    def __init__(self, message: str, *, file=None, frame: str | None = None,
                 field: str | None = None):
        self.file = None if file is None else str(file)
        self.frame, self.field = frame, field
        where = [self.file] if self.file is not None else ["mounts"]
        if frame is not None:
            where.append(f"frame {frame!r}")
        if field is not None:
            where.append(f"field {field!r}")
        super().__init__(f"{': '.join(where)}: {message}")


class Mount(NamedTuple):
    """A sensor's mounting pose on the robot (``base_frame``): metres and radians,
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``.  ``fov`` (rad, full opening angle), ``min_range`` and
    ``max_range`` (m), when not None, replace the values of the sensor's Range messages."""

    x: float
    y: float
    z: float
    yaw: float
    pitch: float = 0.0
    roll: float = 0.0
    fov: float | None = None
    min_range: float | None = None
    max_range: float | None = None


_MOUNT_REQUIRED = ("x", "y", "z", "yaw")
_MOUNT_FIELDS = _MOUNT_REQUIRED + ("pitch", "roll", "fov", "min_range", "max_range")


def _mount_from(key, value, file=None) -> Mount:
    """The one check of a mounting pose: a mapping of :data:`_MOUNT_FIELDS` (from a file or
    Python), a :class:`Mount`, or a sequence ``(x, y, z, yaw[, pitch[, roll]])``."""
    if isinstance(value, Mount):
        value = value._asdict()
    if isinstance(value, Mapping):
        bad = [k for k in value if k not in _MOUNT_FIELDS]
        if bad:
            raise MountsError(f"unknown field (allowed: {', '.join(_MOUNT_FIELDS)})",
                              file=file, frame=key, field=str(bad[0]))
        for k in _MOUNT_REQUIRED:
            if k not in value:
                raise MountsError("missing (every entry needs x, y, z in metres and yaw in "
                                  "radians; roll and pitch default to 0)",
                                  file=file, frame=key, field=k)
        got = {}
        for k, v in value.items():
            if v is None and k in ("fov", "min_range", "max_range"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise MountsError(f"must be a number, got {v!r}", file=file, frame=key, field=k)
            if not math.isfinite(float(v)):
                raise MountsError(f"must be finite, got {v!r}", file=file, frame=key, field=k)
            got[k] = float(v)
        m = Mount(**got)
    elif isinstance(value, Sequence) and not isinstance(value, str):
        try:
            vals = tuple(float(x) for x in value)
        except (TypeError, ValueError):
            vals = ()
        if not 4 <= len(vals) <= 6 or not all(math.isfinite(x) for x in vals):
            raise MountsError(f"must be 4 to 6 finite numbers (x, y, z, yaw[, pitch[, roll]]), "
                              f"got {value!r}", file=file, frame=key)
        m = Mount(*vals)
    else:
        raise MountsError(f"must be a mapping of {', '.join(_MOUNT_FIELDS)}, got {value!r}",
                          file=file, frame=key)
    if m.fov is not None and not 0.0 < m.fov < 2 * math.pi:
        raise MountsError(f"must be in (0, 2 pi) radians, got {m.fov!r}", file=file, frame=key,
                          field="fov")
    if m.min_range is not None and m.min_range < 0:
        raise MountsError(f"must be >= 0 m, got {m.min_range!r}", file=file, frame=key,
                          field="min_range")
    lo = 0.0 if m.min_range is None else m.min_range
    if m.max_range is not None and not m.max_range > lo:
        raise MountsError(f"must be > min_range ({lo} m), got {m.max_range!r}", file=file,
                          frame=key, field="max_range")
    return m


def load_mounts(path) -> dict[str, Mount]:
    """Read mounting poses from a JSON (``.json``) or YAML (any other suffix) file.

    The file maps each ``frame_id`` (or topic, or ``topic:frame_id`` sensor id) to ``x, y, z``
    (m), ``yaw`` (rad) and optionally ``pitch, roll`` (rad, default 0) and ``fov`` (rad),
    ``min_range``, ``max_range`` (m) overrides::

        sonar_front: {x: 0.2, y: 0.1, z: 0.05, roll: 0, pitch: 0, yaw: 0.3}
        sonar_rear:  {x: -0.2, y: 0.0, z: 0.05, yaw: 3.14159, fov: 0.5, max_range: 3.0}

    Raises:
        MountsError: a missing or unparsable file, or an entry with a missing, unknown or
            non-numeric field; the message names the file, the frame and the field.
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MountsError("no such mounts file", file=path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise MountsError(f"cannot read: {e}", file=path) from None
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise MountsError(f"line {e.lineno} column {e.colno}: {e.msg}", file=path) from None
    else:
        from ruamel.yaml import YAML
        from ruamel.yaml.error import YAMLError

        try:
            doc = YAML(typ="safe", pure=True).load(text)
        except YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            at = f"line {mark.line + 1} column {mark.column + 1}: " if mark is not None else ""
            problem = getattr(e, "problem", None) or str(e).splitlines()[0]
            raise MountsError(f"{at}{problem}", file=path) from None
    if not isinstance(doc, Mapping) or not doc:
        raise MountsError(f"expected a mapping of frame_id -> {{x, y, z, roll, pitch, yaw}}, "
                          f"got {type(doc).__name__}", file=path)
    out = {}
    for k, v in doc.items():
        if not isinstance(k, str):
            raise MountsError(f"frame_id must be a string, got {k!r}", file=path)
        if not isinstance(v, Mapping):
            raise MountsError(f"expected a mapping of {', '.join(_MOUNT_FIELDS)}, got {v!r}",
                              file=path, frame=k)
        out[k] = _mount_from(k, v, path)
    return out


@dataclasses.dataclass
class ConversionReport:
    """What :func:`convert` did.

    Attributes:
        bag: the bag path.
        log: the log directory written.
        topics: ``{topic: message type}`` of every topic read (data, tf and CameraInfo).
        messages: ``{topic: messages read}``.
        converted: ``{topic: rows written}`` for the data topics.
        failed: every message not converted, as :class:`FailedMessage`.
        ignored_topics: ``{topic: message type}`` present in the bag but not read.
        sensors: ``{sensor id: frame_id}``.
        pose_source: the Odometry topic, ``"tf"``, ``"static"`` (``static_pose``), or None
            when the log has no robot pose.
        notes: anything else worth knowing (e.g. several Odometry topics).
        written: False when no log was written (nothing converted and ``keep_empty=False``).
    """

    bag: pathlib.Path
    log: pathlib.Path
    topics: dict = dataclasses.field(default_factory=dict)
    messages: dict = dataclasses.field(default_factory=dict)
    converted: dict = dataclasses.field(default_factory=dict)
    failed: list = dataclasses.field(default_factory=list)
    ignored_topics: dict = dataclasses.field(default_factory=dict)
    sensors: dict = dataclasses.field(default_factory=dict)
    pose_source: str | None = None
    notes: list = dataclasses.field(default_factory=list)
    written: bool = True

    @property
    def n_failed(self) -> int:
        """Number of messages not converted."""
        return len(self.failed)

    def failed_by_topic(self) -> dict[str, int]:
        """``{topic: number of failed messages}``."""
        out: dict[str, int] = {}
        for f in self.failed:
            out[f.topic] = out.get(f.topic, 0) + 1
        return out

    @property
    def n_sensor_rows(self) -> int:
        """Rows written to the sensor tables (ranges, clouds, depth images)."""
        return sum(n for t, n in self.converted.items()
                   if _TABLE_OF.get(SUPPORTED_TYPES.get(self.topics.get(t, ""), ""))
                   in ("ranges", "clouds", "depth_images"))

    def causes(self) -> list[Cause]:
        """The failed messages grouped by topic and reason, most frequent first."""
        counts: dict[tuple, int] = {}
        for f in self.failed:
            key = (f.topic, f.reason, f.frame)
            counts[key] = counts.get(key, 0) + 1
        return [Cause(t, r, n, fr) for (t, r, fr), n in
                sorted(counts.items(), key=lambda kv: (-kv[1], kv[0][0], kv[0][1]))]

    def summary(self, hint=None) -> str:
        """A few human-readable lines (the failed messages as one line per cause).

        Args:
            hint: optional ``hint(cause) -> str | None``, appended to that cause's line
                (the command line uses it to name the flag that fixes the cause).
        """
        lines = [f"{self.bag} -> {self.log}"]
        for t, n in sorted(self.messages.items()):
            lines.append(f"  {t} ({self.topics.get(t, '?')}): {n} read, "
                         f"{self.converted.get(t, 0)} rows, "
                         f"{self.failed_by_topic().get(t, 0)} failed")
        if self.sensors:
            lines.append("  sensors: " + ", ".join(f"{sid} (frame {fr!r})"
                                                   for sid, fr in sorted(self.sensors.items())))
        lines.append(f"  robot pose from: {self.pose_source}")
        lines += [f"  note: {n}" for n in self.notes]
        causes = self.causes()
        for c in causes[:20]:
            extra = hint(c) if hint is not None else None
            lines.append(f"  failed: {c.count} message{'s' if c.count != 1 else ''} on {c.topic}: "
                         f"{c.reason}" + (f"; {extra}" if extra else ""))
        if len(causes) > 20:
            lines.append(f"  ... and {sum(c.count for c in causes[20:])} more failed messages "
                         f"for {len(causes) - 20} other reasons")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# transforms (the rotation maths is :mod:`jaxfusion.frames`)


def _transform(msg_tf) -> np.ndarray:
    tr, q = msg_tf.translation, msg_tf.rotation
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(q.x, q.y, q.z, q.w)
    t[:3, 3] = (tr.x, tr.y, tr.z)
    if not np.all(np.isfinite(t)):
        raise ValueError("non-finite translation")
    return t


def _frame(name: str) -> str:
    return name.lstrip("/")


class _TfTree:
    """Latest transforms parent -> child (static ones take precedence)."""

    def __init__(self):
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        self.dynamic: dict[str, tuple[str, np.ndarray]] = {}

    def edge(self, child):
        return self.static.get(child) or self.dynamic.get(child)

    def to_root(self, frame) -> tuple[list[str], list[np.ndarray]]:
        """Ancestors of ``frame`` (itself first) and ``T_ancestor_frame`` for each."""
        chain, mats, t, f = [frame], [np.eye(4)], np.eye(4), frame
        while (e := self.edge(f)) is not None and e[0] not in chain:
            f, t = e[0], e[1] @ t
            chain.append(f)
            mats.append(t)
        return chain, mats

    def lookup(self, target, source) -> np.ndarray | None:
        """``T_target_source`` (maps ``source``-frame points into ``target``), or None."""
        if target == source:
            return np.eye(4)
        ca, ma = self.to_root(target)
        cb, mb = self.to_root(source)
        common = next((f for f in cb if f in ca), None)
        if common is None:
            return None
        return invert_transform(ma[ca.index(common)]) @ mb[cb.index(common)]


# ----------------------------------------------------------------------------------------------
# message decoding


_PF_DTYPES = {7: "f4", 8: "f8"}  # PointField FLOAT32, FLOAT64


def pointcloud2_xyz(msg) -> np.ndarray:
    """``(N, 3)`` float32 ``x, y, z`` of a ``sensor_msgs/PointCloud2``, non-finite points dropped.

    Raises:
        ValueError: a missing or non-float ``x``/``y``/``z`` field, or data shorter than
            ``height * row_step``.
    """
    fields = {f.name: f for f in msg.fields}
    h, w, ps, rs = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if h * w == 0:
        return np.zeros((0, 3), np.float32)
    need = (h - 1) * rs + w * ps
    if data.size < need or rs < w * ps:
        raise ValueError(f"data holds {data.size} bytes, need {need} for {h} x {w} points "
                         f"(point_step {ps}, row_step {rs})")
    end = ">" if msg.is_bigendian else "<"
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, w * ps), strides=(rs, 1))
    pts = rows.reshape(h * w, ps)
    cols = []
    for name in ("x", "y", "z"):
        f = fields.get(name)
        if f is None:
            raise ValueError(f"no field {name!r} (fields are {sorted(fields)})")
        if f.datatype not in _PF_DTYPES:
            raise ValueError(f"field {name!r} has datatype {f.datatype}, expected FLOAT32 (7) "
                             f"or FLOAT64 (8)")
        dt = np.dtype(end + _PF_DTYPES[f.datatype])
        if f.offset + dt.itemsize > ps:
            raise ValueError(f"field {name!r} at offset {f.offset} overruns point_step {ps}")
        raw = np.ascontiguousarray(pts[:, f.offset:f.offset + dt.itemsize])
        cols.append(raw.view(dt).reshape(-1).astype(np.float32))
    xyz = np.stack(cols, axis=-1)
    return xyz[np.all(np.isfinite(xyz), axis=1)]


def depth_image_metres(msg) -> np.ndarray:
    """``(H, W)`` float32 depth (m) of a ``16UC1``/``mono16`` (mm) or ``32FC1`` (m) image.

    Raises:
        ValueError: another encoding, or data shorter than ``height * step``.
    """
    enc = str(msg.encoding).upper()
    if enc in ("16UC1", "MONO16"):
        base, scale = "u2", 1e-3
    elif enc == "32FC1":
        base, scale = "f4", None
    else:
        raise ValueError(f"unsupported depth encoding {msg.encoding!r} (expected 16UC1, mono16 "
                         f"or 32FC1)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dt = np.dtype((">" if msg.is_bigendian else "<") + base)
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if step < w * dt.itemsize or data.size < h * step:
        raise ValueError(f"data holds {data.size} bytes, need height * step = {h} * {step} "
                         f"with step >= {w * dt.itemsize}")
    rows = data[:h * step].reshape(h, step)[:, :w * dt.itemsize]
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w)
    return (img.astype(np.float32) * np.float32(scale)) if scale else img.astype(np.float32)


def _intrinsics(info) -> tuple[float, float, float, float]:
    k = getattr(info, "k", None)
    if k is None:
        k = info.K  # ROS 1 field name
    k = np.asarray(k, np.float64).reshape(-1)
    if k.size != 9:
        raise ValueError(f"CameraInfo K has {k.size} values, expected 9")
    return float(k[0]), float(k[4]), float(k[2]), float(k[5])


def _stamp_s(msg, bag_ns: int, mode: str) -> float:
    if mode == "header":
        st = msg.header.stamp
        sec = getattr(st, "sec", None)
        nsec = getattr(st, "nanosec", None)
        if sec is not None and (sec or nsec):
            return float(sec) + float(nsec) * 1e-9
    return bag_ns * 1e-9


def _norm_type(name: str) -> str:
    parts = name.strip("/").split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


# ----------------------------------------------------------------------------------------------
# the converter


def _open_reader(path: pathlib.Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise BagError("no such bag", file=path)
    if path.is_file() and path.suffix in (".db3", ".mcap"):
        if not (path.parent / "metadata.yaml").is_file():
            raise BagError("a ROS 2 storage file needs the metadata.yaml of its bag directory "
                           "next to it", file=path)
        path = path.parent
    elif path.is_file() and path.suffix != ".bag":
        raise BagError("not a ROS bag: expected a ROS 1 .bag file or a ROS 2 bag directory "
                       "(.db3 / .mcap with metadata.yaml)", file=path)
    store = Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except Exception as e:  # rosbags raises several types; all mean "cannot read this bag"
        raise BagError(f"cannot open bag: {type(e).__name__}: {e}", file=path) from None
    for c in reader.connections:  # rosbags takes a damaged metadata.yaml's empty fields as None
        if not (isinstance(c.topic, str) and c.topic and isinstance(c.msgtype, str) and c.msgtype):
            reader.close()
            raise BagError(f"cannot open bag: connection {c.id} has topic {c.topic!r} and message type "
                           f"{c.msgtype!r} (a damaged metadata.yaml or connection record)", file=path)
    return reader, path


def _select(connections, topics, report):
    """Data connections to convert, by topic name or message type."""
    by_topic: dict[str, list] = {}
    for c in connections:
        by_topic.setdefault(c.topic, []).append(c)
    types = {t: _norm_type(cs[0].msgtype) for t, cs in by_topic.items()}
    if topics is None:
        chosen = {t for t, ty in types.items() if ty in SUPPORTED_TYPES}
    else:
        if isinstance(topics, str):
            topics = [topics]
        chosen = set()
        for entry in topics:
            if entry in by_topic:
                if types[entry] not in SUPPORTED_TYPES:
                    raise ValueError(f"topic {entry!r} has type {types[entry]!r}, which convert "
                                     f"does not read (supported: {sorted(SUPPORTED_TYPES)})")
                chosen.add(entry)
                continue
            ty = _norm_type(entry)
            hits = {t for t, tt in types.items() if tt == ty}
            if ty not in SUPPORTED_TYPES or not hits:
                raise ValueError(f"topics: {entry!r} is neither a topic of this bag nor a "
                                 f"supported message type present in it; topics are "
                                 f"{ {t: types[t] for t in sorted(types)} }")
            chosen |= hits
    # tf topics and camera infos are always read for the transform tree and intrinsics
    always = {t for t, ty in types.items() if SUPPORTED_TYPES.get(ty) in ("tf", "camera_info")}
    for t, ty in types.items():
        if t in chosen or t in always:
            report.topics[t] = ty
            report.messages[t] = 0
        else:
            report.ignored_topics[t] = ty
    return by_topic, types, chosen


class _Pending:
    """Per-table reorder buffer: rows are written in time order, ``slack`` seconds behind the
    newest row seen."""

    def __init__(self, writer: LogWriter, report: ConversionReport, slack: float):
        self.w, self.report, self.slack = writer, report, slack
        self.rows: dict[str, list] = {}
        self.newest: dict[str, float] = {}
        self.last: dict[str, float] = {}
        self.values: dict[str, int] = {}
        self.seq = 0
        self.span: tuple[float, float] | None = None  # first and last sensor row written

    def add(self, table, t, topic, bag_ns, fn, args, kwargs, values=1):
        self.rows.setdefault(table, []).append((t, self.seq, topic, bag_ns, fn, args, kwargs))
        self.seq += 1
        self.newest[table] = max(self.newest.get(table, -math.inf), t)
        self.values[table] = self.values.get(table, 0) + values
        if len(self.rows[table]) >= 4096 or self.values[table] >= (1 << 22):
            self.flush(table, self.newest[table] - self.slack)

    def flush(self, table, before=math.inf):
        rows = sorted(self.rows.get(table, []), key=lambda r: (r[0], r[1]))
        k = len(rows) if before == math.inf else int(np.searchsorted([r[0] for r in rows], before))
        if k == 0 and self.values.get(table, 0) >= (1 << 24):  # do not hold unbounded memory
            k = len(rows)
        for t, _, topic, bag_ns, fn, args, kwargs in rows[:k]:
            if t < self.last.get(table, -math.inf):
                self.report.failed.append(FailedMessage(
                    topic, bag_ns, f"timestamp {t!r} s is earlier than rows already written to "
                                   f"table {table!r} (out of order by more than "
                                   f"{self.slack} s)"))
                continue
            try:
                fn(*args, **kwargs)
            except LogError as e:
                self.report.failed.append(FailedMessage(topic, bag_ns, f"refused: {e.reason}"))
                continue
            self.last[table] = t
            if table in ("ranges", "clouds", "depth_images"):
                self.span = (t, t) if self.span is None else (min(self.span[0], t),
                                                              max(self.span[1], t))
            self.report.converted[topic] = self.report.converted.get(topic, 0) + 1
        self.rows[table] = rows[k:]
        self.values[table] = 0 if k == len(rows) else self.values[table]

    def flush_all(self):
        for table in list(self.rows):
            self.flush(table)


def convert(bag_path, out_log, *, topics: Sequence[str] | None = None,
            base_frame: str = "base_link", stamp: str = "header",
            sensor_types: Mapping[str, str] | None = None,
            mounts=None, static_pose: Sequence[float] | None = None,
            reorder_s: float = 2.0, metadata: Mapping | None = None,
            keep_empty: bool = True) -> ConversionReport:
    """Convert a ROS 1 or ROS 2 bag into a new jaxfusion log directory.

    Args:
        bag_path: a ROS 1 ``.bag`` file, a ROS 2 bag directory, or the ``.db3`` / ``.mcap``
            file inside one.
        out_log: the log directory to create (must not hold a log yet).
        topics: topic names and/or message types (``"sensor_msgs/msg/Range"`` or
            ``"sensor_msgs/Range"``, meaning every topic of that type) to convert; None
            converts every topic of a supported type.  TF and CameraInfo topics are always
            read, for mounting poses and intrinsics.
        base_frame: the robot frame that mounting poses are relative to.
        stamp: ``"header"`` (message header stamps) or ``"bag"`` (receive times).
        sensor_types: ``{topic or sensor id: type}`` overriding the sensor type of a topic
            or of one sensor (one of :data:`jaxfusion.io.log.SENSOR_TYPES`).
        mounts: mounting poses that replace /tf_static for their sensors: a path to a JSON or
            YAML file (:func:`load_mounts`), or ``{frame_id, topic or sensor id: pose}`` where
            a pose is a :class:`Mount`, a mapping of its fields, or ``(x, y, z, yaw[, pitch[,
            roll]])``.  A key is looked up as the sensor id, then the topic, then the frame;
            a key that names no converted sensor is refused.
        static_pose: ``(x, y, yaw)`` (m, rad): the robot stood still there for the whole
            recording; written as the robot pose in place of Odometry or /tf.
        reorder_s: rows whose stamps are out of order by up to this many seconds are sorted.
        metadata: extra manifest metadata (the bag path and ``base_frame`` are added).
        keep_empty: when False and no sensor row was converted, no log is written
            (:attr:`ConversionReport.written` is False), so the same command can be run
            again once the cause is fixed.

    Returns:
        a :class:`ConversionReport`.

    Raises:
        BagError: the bag cannot be opened or read (naming the file and the last message).
        MountsError: a bad mounting pose, or one whose key names no converted sensor.
        ValueError: a ``topics`` entry that matches nothing, or a bad argument.
    """
    bag = pathlib.Path(bag_path)
    out = pathlib.Path(out_log)
    if stamp not in ("header", "bag"):
        raise ValueError(f"stamp must be 'header' or 'bag', got {stamp!r}")
    sensor_types = dict(sensor_types or {})
    for k, v in sensor_types.items():
        if v not in SENSOR_TYPES:
            raise ValueError(f"sensor_types[{k!r}] must be one of {SENSOR_TYPES}, got {v!r}")
    mounts_file = None
    if isinstance(mounts, (str, os.PathLike)):
        mounts_file = pathlib.Path(mounts)
        mounts = load_mounts(mounts_file)
    if mounts is not None and not isinstance(mounts, Mapping):
        raise ValueError(f"mounts must be a file path or a mapping, got {type(mounts).__name__}")
    mounts = {k: _mount_from(k, v) for k, v in (mounts or {}).items()}
    if static_pose is not None:
        try:
            static_pose = tuple(float(v) for v in static_pose)
        except (TypeError, ValueError):
            static_pose = ()
        if len(static_pose) != 3 or not all(math.isfinite(v) for v in static_pose):
            raise ValueError("static_pose must be 3 finite numbers (x, y, yaw), got "
                             f"{static_pose!r}")
    base_frame = _frame(base_frame)

    reader, bag_dir = _open_reader(bag)
    report = ConversionReport(bag=bag, log=out)
    try:
        by_topic, types, chosen = _select(reader.connections, topics, report)
        kind_of = {t: SUPPORTED_TYPES.get(ty) for t, ty in types.items()}
        tf_topics = [t for t in report.topics if kind_of[t] == "tf"]
        info_topics = [t for t in report.topics if kind_of[t] == "camera_info"]
        odom_topics = sorted(t for t in chosen if kind_of[t] == "odometry")
        if len(odom_topics) > 1:
            keep = "/odom" if "/odom" in odom_topics else odom_topics[0]
            report.notes.append(f"several Odometry topics {odom_topics}: robot poses from "
                                f"{keep!r} only")
            for t in odom_topics:
                if t != keep:
                    chosen.discard(t)
                    report.topics.pop(t)
                    report.messages.pop(t)
                    report.ignored_topics[t] = types[t]
            odom_topics = [keep]

        # pass 0: the frames of every sensor topic, so that a topic carrying several frames
        # gets one sensor id per frame from its first message on
        sensor_topics = sorted(t for t in chosen if kind_of[t] in ("range", "cloud", "image"))
        frames_of = _scan_frames(reader, [c for t in sensor_topics for c in by_topic[t]], bag)
        sensor_ids = {(t, f): (t if len(frames_of[t]) == 1 else f"{t}:{f}")
                      for t in sensor_topics for f in frames_of.get(t, [])}
        sensor_mounts = _match_mounts(mounts, sensor_ids, mounts_file)

        # pass 1: transform tree, robot pose from tf, camera intrinsics
        tree = _TfTree()
        tf_poses: list[tuple[float, np.ndarray]] = []
        infos: dict[str, list] = {t: [] for t in info_topics}
        conns = [c for t in tf_topics + info_topics for c in by_topic[t]]
        for conn, bag_ns, msg in _messages(reader, conns, report, bag):
            if kind_of[conn.topic] == "camera_info":
                try:
                    fx, fy, cx, cy = _intrinsics(msg)
                    if not (fx > 0 and fy > 0 and math.isfinite(cx) and math.isfinite(cy)):
                        raise ValueError(f"intrinsics fx={fx}, fy={fy}, cx={cx}, cy={cy} "
                                         f"are not usable")
                except (ValueError, AttributeError) as e:
                    report.failed.append(FailedMessage(conn.topic, bag_ns, str(e)))
                    continue
                infos[conn.topic].append((bag_ns, _frame(msg.header.frame_id),
                                          int(msg.width), int(msg.height), (fx, fy, cx, cy)))
                continue
            static = conn.topic.rstrip("/").endswith("tf_static")
            for tr in msg.transforms:
                parent, child = _frame(tr.header.frame_id), _frame(tr.child_frame_id)
                try:
                    mat = _transform(tr.transform)
                except (ValueError, AttributeError) as e:
                    report.failed.append(FailedMessage(
                        conn.topic, bag_ns, f"transform {parent!r} -> {child!r}: {e}"))
                    continue
                (tree.static if static else tree.dynamic)[child] = (parent, mat)
                if not static and child == base_frame:
                    _, mats = tree.to_root(base_frame)
                    tf_poses.append((_stamp_s(tr, bag_ns, stamp), mats[-1]))

        meta = {"source": str(bag), "converter": "jaxfusion.io.rosbag.convert",
                "base_frame": base_frame, "stamp": stamp}
        meta.update(dict(metadata or {}))
        with LogWriter(out, mode="x", metadata=meta) as writer:
            pending = _Pending(writer, report, float(reorder_s))
            if static_pose is not None:
                report.pose_source = "static"
                report.notes.append(f"robot poses: standing at x={static_pose[0]} m, "
                                    f"y={static_pose[1]} m, yaw={static_pose[2]} rad")
                unused = odom_topics + (["/tf"] if tf_poses else [])
                if unused:
                    report.notes.append(f"static_pose given: robot poses of {unused} not used")
                for t in odom_topics:
                    chosen.discard(t)
                    report.topics.pop(t)
                    report.messages.pop(t)
                    report.ignored_topics[t] = types[t]
            elif odom_topics:
                report.pose_source = odom_topics[0]
            elif tf_poses:
                report.pose_source = "tf"
                tf_poses.sort(key=lambda p: p[0])
                for t, m in tf_poses:
                    yaw, _, _ = yaw_pitch_roll(m[:3, :3])
                    writer.write_poses(t, m[0, 3], m[1, 3], yaw, z=m[2, 3])
                report.notes.append(f"robot poses: {len(tf_poses)} rows from /tf "
                                    f"({base_frame!r} in {tree.to_root(base_frame)[0][-1]!r})")
            else:
                report.notes.append(f"no robot pose: no Odometry topic and no dynamic "
                                    f"transform to {base_frame!r}")

            conv = _Converter(writer, pending, report, tree, infos, kind_of, base_frame,
                              stamp, sensor_types, sensor_ids, sensor_mounts)
            data = [c for t in sorted(chosen) if kind_of[t] not in ("tf", "camera_info")
                    for c in by_topic[t]]
            for conn, bag_ns, msg in _messages(reader, data, report, bag):
                conv.handle(conn.topic, bag_ns, msg)
            pending.flush_all()
            if static_pose is not None and pending.span is not None:
                for t in sorted(set(pending.span)):
                    writer.write_poses(t, static_pose[0], static_pose[1], static_pose[2])
            if not keep_empty and report.n_sensor_rows == 0:
                raise _NothingConverted
    except _NothingConverted:
        report.written = False
    finally:
        reader.close()
    return report


class _NothingConverted(Exception):
    """Raised inside the log writer's block to discard an empty log (``keep_empty=False``)."""


def _scan_frames(reader, conns, bag) -> dict[str, list[str]]:
    """``{topic: [frame_id, ...]}`` in order of first appearance; undecodable messages are
    skipped here (the conversion pass reports them)."""
    out: dict[str, list[str]] = {}
    if not conns:
        return out
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, _, raw = next(it)
        except StopIteration:
            return out
        except Exception as e:  # a corrupt chunk or index: the bag itself is unreadable
            raise BagError(f"cannot read bag: {type(e).__name__}: {e}", file=bag) from None
        try:
            frame = _frame(reader.deserialize(raw, conn.msgtype).header.frame_id)
        except Exception:  # noqa: BLE001 -- counted when the message is converted
            continue
        frames = out.setdefault(conn.topic, [])
        if frame not in frames:
            frames.append(frame)


def _match_mounts(mounts, sensor_ids, file) -> dict[str, Mount]:
    """``{sensor id: Mount}``: each key of ``mounts`` as a sensor id, a topic or a frame."""
    out: dict[str, Mount] = {}
    used = set()
    for (topic, frame), sid in sensor_ids.items():
        for key in (sid, topic, frame, "/" + frame):
            if key in mounts:
                out[sid] = mounts[key]
                used.add(key)
                break
    for key in mounts:
        if key not in used:
            frames = sorted({f for _, f in sensor_ids})
            raise MountsError(f"no converted sensor has this frame_id, topic or id (the "
                              f"sensors' frames are {frames})", file=file, frame=key)
    return out


def _messages(reader, conns, report, bag):
    """Deserialised messages of ``conns``; undecodable ones go to ``report.failed``."""
    if not conns:
        return
    last = (None, None)
    it = reader.messages(connections=conns)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as e:  # a corrupt chunk or index: the bag itself is unreadable
            raise BagError(f"cannot read bag: {type(e).__name__}: {e}", file=bag,
                           topic=last[0], timestamp=last[1]) from None
        conn, bag_ns, raw = item
        last = (conn.topic, bag_ns)
        report.messages[conn.topic] = report.messages.get(conn.topic, 0) + 1
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as e:  # noqa: BLE001 -- named in the report, never dropped silently
            report.failed.append(FailedMessage(conn.topic, bag_ns,
                                               f"cannot deserialise: {type(e).__name__}: {e}"))
            continue
        yield conn, bag_ns, msg


class _NoMount(ValueError):
    """A sensor frame with no transform to the base frame and no mounting pose given."""

    def __init__(self, message, frame):
        super().__init__(message)
        self.frame = frame


class _Converter:
    def __init__(self, writer, pending, report, tree, infos, kind_of, base_frame, stamp,
                 sensor_types, sensor_ids, mounts):
        self.w, self.p, self.r, self.tree, self.infos = writer, pending, report, tree, infos
        self.kind_of, self.base, self.stamp = kind_of, base_frame, stamp
        self.sensor_types, self.sensor_ids, self.mounts = sensor_types, sensor_ids, mounts
        self.mount_cache: dict[str, object] = {}  # sensor id -> points rotation or FailedMessage
        self.info_for: dict[str, str | None] = {}
        self.noted: set[str] = set()

    def fail(self, topic, bag_ns, reason, frame=None):
        self.r.failed.append(FailedMessage(topic, bag_ns, reason, frame))

    def handle(self, topic, bag_ns, msg):
        kind = self.kind_of[topic]
        try:
            t = _stamp_s(msg, bag_ns, self.stamp)
            if kind == "odometry":
                self._odometry(topic, bag_ns, t, msg)
            elif kind == "gps":
                self._gps(topic, bag_ns, t, msg)
            else:
                frame = _frame(msg.header.frame_id)
                sid = self.sensor_ids.get((topic, frame))
                if sid is None:  # not seen when the frames were scanned: cannot happen
                    raise ValueError(f"frame_id {frame!r} was not seen when the bag was scanned")
                getattr(self, "_" + kind)(topic, bag_ns, t, msg, frame, sid)
        except _NoMount as e:
            self.fail(topic, bag_ns, str(e), e.frame)
        except (ValueError, AttributeError, TypeError, IndexError) as e:
            self.fail(topic, bag_ns, str(e) or type(e).__name__)

    # -- sensors ------------------------------------------------------------------------------

    def _mount(self, sid, frame, kind, sensor_type):
        """Declare sensor ``sid`` (once); return the rotation to apply to its points."""
        key = sid
        if key in self.mount_cache:
            got = self.mount_cache[key]
            if isinstance(got, _NoMount):
                raise got
            return got
        manual = self.mounts.get(sid)
        if manual is not None:
            x, y, z, yaw, pitch, roll = manual[:6]
            fix = np.eye(3)
        else:
            tmat = self.tree.lookup(self.base, frame)
            if tmat is None:
                err = _NoMount(f"no transform from {self.base!r} to frame {frame!r} in /tf or "
                               f"/tf_static, and no mounting pose given for it", frame)
                self.mount_cache[key] = err
                raise err
            rot = tmat[:3, :3]
            optical = kind == "image" or (kind == "cloud" and "optical" in frame)
            fix = OPTICAL_FROM_BODY.T if optical else np.eye(3)  # points: frame -> body convention
            if optical:
                rot = rot @ OPTICAL_FROM_BODY
            yaw, pitch, roll = yaw_pitch_roll(rot)
            if kind == "cloud":  # bake the roll into the points
                fix = rotation_x(roll) @ fix
                roll = 0.0
            x, y, z = (float(v) for v in tmat[:3, 3])
        self.w.add_sensor(sid, sensor_type, x=x, y=y, z=z, yaw=yaw, pitch=pitch, roll=roll)
        self.r.sensors[sid] = frame
        self.mount_cache[key] = fix
        return fix

    def _sensor_type(self, topic, sid, default):
        return self.sensor_types.get(sid, self.sensor_types.get(topic, default))

    def _range(self, topic, bag_ns, t, msg, frame, sid):
        default = "infrared" if int(msg.radiation_type) == 1 else "ultrasound"
        self._mount(sid, frame, "range", self._sensor_type(topic, sid, default))
        m = self.mounts.get(sid)
        over = {} if m is None else {k: getattr(m, k) for k in ("fov", "min_range", "max_range")
                                     if getattr(m, k) is not None}
        self.p.add("ranges", t, topic, bag_ns, self.w.write_ranges,
                   (t, sid, float(msg.range)),
                   {"min_range": over.get("min_range", float(msg.min_range)),
                    "max_range": over.get("max_range", float(msg.max_range)),
                    "fov": over.get("fov", float(msg.field_of_view))})

    def _cloud(self, topic, bag_ns, t, msg, frame, sid):
        fix = self._mount(sid, frame, "cloud", self._sensor_type(topic, sid, "camera"))
        pts = pointcloud2_xyz(msg)
        if not np.array_equal(fix, np.eye(3)):
            pts = (pts.astype(np.float64) @ fix.T).astype(np.float32)
        self.p.add("clouds", t, topic, bag_ns, self.w.write_cloud, (t, sid, pts), {},
                   values=pts.size)

    def _image(self, topic, bag_ns, t, msg, frame, sid):
        depth = depth_image_metres(msg)
        fx, fy, cx, cy = self._camera_info(topic, bag_ns, frame, depth.shape)
        self._mount(sid, frame, "image", self._sensor_type(topic, sid, "camera"))
        self.p.add("depth_images", t, topic, bag_ns, self.w.write_depth_image, (t, sid, depth),
                   {"fx": fx, "fy": fy, "cx": cx, "cy": cy}, values=depth.size)

    def _camera_info(self, topic, bag_ns, frame, shape):
        if topic not in self.info_for:
            ns = topic.rsplit("/", 1)[0]
            cand = [t for t in self.infos if t.rsplit("/", 1)[0] == ns]
            if not cand:
                cand = [t for t, rows in self.infos.items() if any(r[1] == frame for r in rows)]
            self.info_for[topic] = sorted(cand)[0] if cand else None
        src = self.info_for[topic]
        rows = self.infos.get(src) or []
        if not rows:
            raise ValueError(f"no sensor_msgs/CameraInfo for this image (looked for one in the "
                             f"same namespace or with frame_id {frame!r})")
        before = [r for r in rows if r[0] <= bag_ns]
        row = before[-1] if before else rows[0]
        h, w = shape
        if (row[2], row[3]) not in ((0, 0), (w, h)):
            raise ValueError(f"image is {w} x {h} but CameraInfo on {src!r} is "
                             f"{row[2]} x {row[3]}")
        return row[4]

    def _odometry(self, topic, bag_ns, t, msg):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        yaw, _, _ = yaw_pitch_roll(quat_to_matrix(q.x, q.y, q.z, q.w))
        child = _frame(msg.child_frame_id)
        if child and child != self.base and topic not in self.noted:
            self.r.notes.append(f"{topic}: Odometry child_frame_id is {child!r}, not "
                                f"{self.base!r}; used as the robot pose anyway")
            self.noted.add(topic)
        self.p.add("poses", t, topic, bag_ns, self.w.write_poses,
                   (t, float(p.x), float(p.y), yaw), {"z": float(p.z)})

    def _gps(self, topic, bag_ns, t, msg):
        if int(msg.status.status) < 0:
            raise ValueError("NavSatFix status is NO_FIX")
        self.p.add("gps", t, topic, bag_ns, self.w.write_gps,
                   (t, float(msg.latitude), float(msg.longitude)), {})


__all__ = ["SUPPORTED_TYPES", "BagError", "FailedMessage", "Cause", "ConversionReport", "Mount",
           "MountsError", "convert", "load_mounts", "pointcloud2_xyz", "depth_image_metres"]
