"""Reader for Humminbird recordings: ``.DAT`` header, ``.SON`` ping records, ``.IDX`` index.

Format (900-series layout, as in the Lake Powell test recording; learned from the PyHum and
PING-Mapper documentation, re-implemented here):

* ``.DAT``: a 64-byte big-endian header starting with ``0xC1``: water type (byte 1; 0 fresh,
  1 deep salt, 2 shallow salt), recording start as Unix time (i32 at byte 20), start position
  as Humminbird easting / northing (i32 at bytes 24 and 28), the recording name (10 ASCII bytes
  at 32), number of records (i32 at 44) and length in ms (i32 at 48).
* ``.SON``: one file per beam (``B000`` 50/83 kHz down, ``B001`` 200 kHz down, ``B002`` /
  ``B003`` side scan).  Each ping record starts with the magic ``C0 DE AB 21`` followed by
  tagged big-endian fields.  A tag in ``0x80..0xBF`` carries 4 bytes, a tag in ``0x40..0x7F``
  one byte, and ``0x21`` ends the header; the 4-byte value of tag ``0xA0`` is the number of
  uint8 echo-amplitude samples that follow.  Tags used here: ``0x80`` record number (i32),
  ``0x81`` time since the start (ms, i32), ``0x82`` / ``0x83`` easting / northing (i32, m),
  ``0x84`` (i16 GPS flag, i16 heading in 0.1 deg), ``0x85`` (i16 GPS flag, i16 speed in
  0.1 m/s), ``0x87`` depth (i32, 0.1 m), ``0x50`` beam number (u8), ``0x92`` frequency (Hz).
* ``.IDX``: pairs of big-endian u32 (time ms, byte offset of the record in the ``.SON``).

Coordinates: Humminbird stores positions as Mercator easting / northing on a *sphere* of radius
``R = 6378388 m`` (the International 1924 semi-major axis), not EPSG:3395.  We invert it as PyHum
does: ``lon = x / R`` (rad); the spherical (conformal) latitude is ``2 atan(exp(y / R)) - pi/2``,
and ``lat = atan(tan(that) * 1.0067642927)``, the factor mapping it onto the ellipsoid (about
``1 / (1 - e^2)``), which agrees with a full ellipsoidal inversion to a few metres at 37 deg N.

Sample spacing: the records carry no range scale.  By default the reader *estimates* it per
beam from the data (:func:`estimate_sample_spacing`: the spacing that lines up the leading edge
of the bottom echo with the depth the unit reports, over all pings); pass ``sample_spacing_m``
to override.  For the Lake Powell recording the estimate is 0.0178 m per sample on both beams
(about 27 m over 1,495 samples).

Robustness: records are walked in order using their own lengths.  Records whose number or time
does not advance are dropped and listed in ``skipped``; holes in the record numbers are counted
in ``gaps``; an ``.IDX`` beside a ``.SON`` is checked against it (``index_problems``).  A record whose header cannot
be decoded, whose length runs past the end of the file, or whose end does not land on the next
record's magic is skipped and listed in ``skipped`` as ``(byte_offset, reason)``; the walk then
resumes at the next magic.  Bytes between records are reported the same way.  A file with no
decodable record raises ``ValueError`` naming the file and the offset.  The records carry no
checksum; one whose fields no recording holds (a position off the map, a speed over 100 m/s, a
depth outside [0, 11000] m, a negative time) is dropped and listed in ``skipped``.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import struct

import numpy as np

MAGIC = b"\xc0\xde\xab\x21"
#: Radius (m) of the sphere on which Humminbird computes its Mercator coordinates.
HUMMINBIRD_RADIUS_M = 6378388.0
_LAT_FACTOR = 1.0067642927
_MAX_SAMPLES = 1 << 16
_MAX_DEPTH_DM = 110_000  # 11,000 m: the deepest sea
_MAX_SPEED_DM_S = 1000  # 100 m/s in the records' 0.1 m/s: no boat; -1 is "no speed"
_REQUIRED = (0x81, 0x82, 0x83, 0x87, 0xA0)
BEAM_NAMES = {0: "down_low", 1: "down_high", 2: "side_port", 3: "side_starboard", 4: "down_mega"}


def humminbird_to_latlon(easting, northing) -> tuple[np.ndarray, np.ndarray]:
    """Convert Humminbird Mercator easting / northing (m) to WGS84-ish latitude, longitude (deg).

    See the module docstring for the model (sphere R = 6378388 m, then the PyHum latitude
    factor 1.0067642927).
    """
    x = np.asarray(easting, np.float64)
    y = np.asarray(northing, np.float64)
    lon = np.degrees(x / HUMMINBIRD_RADIUS_M)
    lat_sph = 2.0 * np.arctan(np.exp(y / HUMMINBIRD_RADIUS_M)) - np.pi / 2.0
    lat = np.degrees(np.arctan(np.tan(lat_sph) * _LAT_FACTOR))
    return lat, lon


@dataclasses.dataclass(frozen=True)
class HumminbirdBeam:
    """One beam (one ``.SON`` file) of a recording.  ``P`` pings, up to ``S`` samples each.

    Attributes:
        path: the ``.SON`` file.
        beam: beam number from the records (0 = 83 kHz down, 1 = 200 kHz down, ...).
        name: ``BEAM_NAMES`` entry for ``beam``.
        frequency_hz: ``(P,)`` int, transmit frequency (Hz).
        record_number: ``(P,)`` int, Humminbird record counter.
        offset: ``(P,)`` int, byte offset of each record in the file.
        time_s: ``(P,)`` float64, time since the start of the recording (s).
        easting_m, northing_m: ``(P,)`` float64 raw Humminbird Mercator coordinates (m).
        latitude_deg, longitude_deg: ``(P,)`` float64 (deg), via :func:`humminbird_to_latlon`.
        heading_rad: ``(P,)`` float64, heading clockwise from north (rad).
        speed_m_s: ``(P,)`` float64, speed over ground (m/s).
        depth_m: ``(P,)`` float64, depth below the transducer reported by the unit (m).
        amplitude: ``(P, S)`` uint8 echo amplitude, zero-padded past ``n_samples``.
        mask: ``(P, S)`` bool, True on real samples.
        n_samples: ``(P,)`` int, samples in each ping.
        sample_spacing_m: range between consecutive samples (m); sample ``i`` is at ``i * spacing``.
        spacing_estimated: True when ``sample_spacing_m`` was estimated from the data.
        skipped: ``[(byte_offset, reason), ...]`` for records or bytes that were not decoded,
            and for records out of order (a record number or a time not after the previous
            record's), which are dropped.
        gaps: ``[(byte_offset, reason), ...]``, one per hole in the record numbers (more than
            the file's usual step between two records kept: records lost in recording or cut
            out of the file), with how many records are missing.
        n_missing_records: the records those gaps miss, summed.
        index_problems: ``[(byte_offset, reason), ...]`` where the ``.IDX`` beside the file
            disagrees with the records read (set by :func:`read_recording`; empty without an
            ``.IDX``).
    """

    path: pathlib.Path
    beam: int
    name: str
    frequency_hz: np.ndarray
    record_number: np.ndarray
    offset: np.ndarray
    time_s: np.ndarray
    easting_m: np.ndarray
    northing_m: np.ndarray
    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    heading_rad: np.ndarray
    speed_m_s: np.ndarray
    depth_m: np.ndarray
    amplitude: np.ndarray
    mask: np.ndarray
    n_samples: np.ndarray
    sample_spacing_m: float
    spacing_estimated: bool
    skipped: list
    gaps: list = dataclasses.field(default_factory=list)
    n_missing_records: int = 0
    index_problems: list = dataclasses.field(default_factory=list)

    @property
    def n_pings(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def sample_ranges_m(self) -> np.ndarray:
        """``(S,)`` range (m) of each sample column."""
        return np.arange(self.amplitude.shape[1]) * self.sample_spacing_m


@dataclasses.dataclass(frozen=True)
class HumminbirdRecording:
    """A ``.DAT`` header and its beams.

    Attributes:
        header: dict from :func:`read_dat` (``None`` where no ``.DAT`` was found).
        beams: ``{"B000": HumminbirdBeam, ...}`` keyed by ``.SON`` file stem.
    """

    header: dict | None
    beams: dict


def read_dat(path) -> dict:
    """Read a Humminbird ``.DAT`` header.

    Returns:
        dict with ``water_code``, ``water_type``, ``unix_time_s``, ``easting_m``,
        ``northing_m``, ``latitude_deg``, ``longitude_deg``, ``name``, ``n_records``,
        ``length_ms`` and ``problems``: ``[(byte_offset, reason), ...]`` for fields no recording
        holds (a position off the map, before 1970, a negative record count or length); the
        header carries no checksum, so these are the damage it lets a reader see.

    Raises:
        ValueError: naming the file and offset 0 if it is shorter than 52 bytes or does not
            start with ``0xC1``.
    """
    p = pathlib.Path(path)
    b = p.read_bytes()
    if len(b) < 52 or b[0] != 0xC1:
        raise ValueError(f"{p}: not a Humminbird .DAT header at offset 0 "
                         f"(length {len(b)}, first byte {b[:1].hex() or 'none'})")
    t, x, y = struct.unpack(">iii", b[20:32])
    name = b[32:42].split(b"\x00")[0].decode("ascii", "replace")
    n_rec, length_ms = struct.unpack(">ii", b[44:52])
    lat, lon = humminbird_to_latlon(x, y)
    water = {0: "fresh", 1: "deep salt", 2: "shallow salt"}.get(b[1], "unknown")
    edge = math.pi * HUMMINBIRD_RADIUS_M  # 180 deg of longitude; northing past it is beyond 85 deg
    problems = [(off, f"{what} {v} {why}") for off, what, v, bad, why in (
        (20, "start time", t, t < 0, "s is before 1970"),
        (24, "easting", x, abs(x) > edge, f"m is off the map (|easting| <= {edge:.0f} m)"),
        (28, "northing", y, abs(y) > edge, f"m is off the map (|northing| <= {edge:.0f} m)"),
        (44, "record count", n_rec, n_rec < 0, "is negative"),
        (48, "length", length_ms, length_ms < 0, "ms is negative")) if bad]
    return {"water_code": int(b[1]), "water_type": water, "unix_time_s": int(t),
            "easting_m": float(x), "northing_m": float(y), "latitude_deg": float(lat),
            "longitude_deg": float(lon), "name": name, "n_records": int(n_rec),
            "length_ms": int(length_ms), "problems": problems}


def read_idx(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a ``.IDX`` index: ``(time_ms, byte_offset)`` as int64 arrays.

    A trailing partial entry is ignored.

    Raises:
        ValueError: naming the file and offset 0 if it holds no complete entry.
    """
    p = pathlib.Path(path)
    b = p.read_bytes()
    n = len(b) // 8
    if n == 0:
        raise ValueError(f"{p}: no complete (time, offset) entry at offset 0 (length {len(b)})")
    a = np.frombuffer(b[: n * 8], dtype=">u4").reshape(n, 2).astype(np.int64)
    return a[:, 0], a[:, 1]


def _parse_header(b: bytes, pos: int):
    """Decode the tagged header of the record at ``pos`` (which holds the magic).

    Returns ``(fields, data_start)`` or raises ``_Corrupt`` with a reason.
    """
    fields: dict[int, bytes] = {}
    i = pos + 4
    end = len(b)
    while True:
        if i >= end:
            raise _Corrupt("truncated header")
        tag = b[i]
        if tag == 0x21:
            i += 1
            break
        if 0x80 <= tag <= 0xBF:
            width = 4
        elif 0x40 <= tag <= 0x7F:
            width = 1
        else:
            raise _Corrupt(f"unknown tag 0x{tag:02x} at offset {i}")
        if i + 1 + width > end:
            raise _Corrupt("truncated header")
        fields[tag] = b[i + 1:i + 1 + width]
        i += 1 + width
        if i - pos > 512:
            raise _Corrupt("header longer than 512 bytes")
    missing = [t for t in _REQUIRED if t not in fields]
    if missing:
        raise _Corrupt("missing tag " + ", ".join(f"0x{t:02x}" for t in missing))
    return fields, i


class _Corrupt(Exception):
    pass


def _i32(v: bytes) -> int:
    return struct.unpack(">i", v)[0]


def _pair(v: bytes | None) -> tuple[int, int]:
    if v is None:
        return 0, -1
    return struct.unpack(">hh", v)


def read_son(path, *, sample_spacing_m: float | None = None) -> HumminbirdBeam:
    """Read one Humminbird ``.SON`` file into a :class:`HumminbirdBeam`.

    Args:
        path: the ``.SON`` file.
        sample_spacing_m: range between samples (m), > 0; ``None`` estimates it with
            :func:`estimate_sample_spacing`.

    Raises:
        ValueError: naming the file and the offset where no record could be decoded at all, or
            naming the file when ``sample_spacing_m`` is None and the records do not let it be
            estimated, or naming ``sample_spacing_m`` if it is not a positive number.
    """
    p = pathlib.Path(path)
    if sample_spacing_m is not None:
        try:
            ok = math.isfinite(float(sample_spacing_m)) and float(sample_spacing_m) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"sample_spacing_m must be a positive number (m), got {sample_spacing_m!r}")
    b = p.read_bytes()
    if not b:
        raise ValueError(f"{p}: empty file, no Humminbird record at offset 0")
    skipped: list[tuple[int, str]] = []
    rows = []
    profiles = []
    first_error: tuple[int, str] | None = None
    pos = b.find(MAGIC)
    if pos < 0:
        raise ValueError(f"{p}: no Humminbird record magic C0DEAB21 found from offset 0")
    if pos > 0:
        skipped.append((0, f"{pos} bytes before the first record"))
    n = len(b)
    while 0 <= pos < n:
        try:
            fields, data = _parse_header(b, pos)
            count = struct.unpack(">I", fields[0xA0])[0]
            if count > _MAX_SAMPLES:
                raise _Corrupt(f"implausible sample count {count}")
            stop = data + count
            if stop > n:
                raise _Corrupt(f"truncated record: {count} samples announced, {n - data} bytes left")
            if stop < n and b[stop:stop + 4] != MAGIC:
                raise _Corrupt("record length does not reach the next record")
        except _Corrupt as exc:
            reason = str(exc)
            skipped.append((pos, reason))
            if first_error is None:
                first_error = (pos, reason)
            pos = b.find(MAGIC, pos + 1)
            continue
        g1, hd = _pair(fields.get(0x84))
        g2, sp = _pair(fields.get(0x85))
        bad = _implausible(_i32(fields[0x82]), _i32(fields[0x83]), sp, _i32(fields[0x87]), _i32(fields[0x81]))
        if bad:  # the records carry no checksum: a field no recording holds is damage
            skipped.append((pos, f"implausible record: {bad} (dropped)"))
            first_error = first_error or (pos, bad)
            pos = stop if stop < n else -1
            continue
        rows.append((_i32(fields.get(0x80, b"\xff\xff\xff\xff")), pos, _i32(fields[0x81]),
                     _i32(fields[0x82]), _i32(fields[0x83]), hd, sp, _i32(fields[0x87]),
                     fields.get(0x50, b"\xff")[0], _i32(fields.get(0x92, b"\x00\x00\x00\x00")),
                     count))
        profiles.append(b[data:stop])
        pos = stop if stop < n else -1
    if not rows:
        off, why = first_error if first_error else (0, "no record")
        raise ValueError(f"{p}: no decodable Humminbird record; first failure at offset {off}: {why}")
    a = np.asarray(rows, dtype=np.int64)
    keep, gaps, n_missing = _check_order(a, skipped)
    a = a[keep]
    profiles = [pr for pr, k in zip(profiles, keep) if k]
    width = int(a[:, 10].max())
    amp = np.zeros((len(a), width), np.uint8)  # the records kept, not every record decoded
    mask = np.zeros((len(a), width), bool)
    for k, prof in enumerate(profiles):
        amp[k, :len(prof)] = np.frombuffer(prof, np.uint8)
        mask[k, :len(prof)] = True
    east = a[:, 3].astype(np.float64)
    north = a[:, 4].astype(np.float64)
    lat, lon = humminbird_to_latlon(east, north)
    depth = a[:, 7].astype(np.float64) / 10.0
    beams = np.unique(a[:, 8])
    beam = int(beams[0]) if len(beams) == 1 else int(np.bincount(a[:, 8].clip(0, 255)).argmax())
    if sample_spacing_m is None:
        try:
            spacing, estimated = estimate_sample_spacing(depth, amp, mask), True
        except ValueError as e:
            raise ValueError(f"{p}: cannot estimate the sample spacing of its {len(a)} records: {e}") from None
    else:
        spacing, estimated = float(sample_spacing_m), False
    return HumminbirdBeam(
        path=p, beam=beam, name=BEAM_NAMES.get(beam, "unknown"), frequency_hz=a[:, 9],
        record_number=a[:, 0], offset=a[:, 1], time_s=a[:, 2] / 1000.0, easting_m=east,
        northing_m=north, latitude_deg=lat, longitude_deg=lon,
        heading_rad=np.radians(a[:, 5] / 10.0), speed_m_s=a[:, 6] / 10.0, depth_m=depth,
        amplitude=amp, mask=mask, n_samples=a[:, 10], sample_spacing_m=spacing,
        spacing_estimated=estimated, skipped=sorted(skipped), gaps=gaps, n_missing_records=n_missing)


def _implausible(east: int, north: int, speed_dm_s: int, depth_dm: int, t_ms: int) -> str:
    """Why a record's fields cannot be a recording's (empty when they can)."""
    edge = math.pi * HUMMINBIRD_RADIUS_M
    if abs(east) > edge or abs(north) > edge:
        return f"position {east}, {north} m is off the map"
    if speed_dm_s > _MAX_SPEED_DM_S or speed_dm_s < -1:
        return f"speed {speed_dm_s / 10} m/s"
    if not 0 <= depth_dm <= _MAX_DEPTH_DM:
        return f"depth {depth_dm / 10} m outside [0, {_MAX_DEPTH_DM // 10}] m"
    if t_ms < 0:
        return f"negative time {t_ms} ms"
    return ""


def _check_order(a: np.ndarray, skipped: list) -> tuple[np.ndarray, list, int]:
    """Records (rows of ``a``: record number, offset, time ms, ...) in file order: drop those
    whose record number or time is not after the last record kept (listed in ``skipped``) and
    find the holes in the record numbers.  Returns ``(keep, gaps, n_missing)``."""
    keep = np.ones(len(a), bool)
    last_n, last_t = None, None
    for k, (num, off, t) in enumerate(a[:, :3]):
        if last_n is not None and (num <= last_n or t < last_t):
            keep[k] = False
            skipped.append((int(off), f"out of order: record {int(num)} at {int(t)} ms after record {last_n} at "
                                      f"{last_t} ms (dropped)"))
            continue
        last_n, last_t = int(num), int(t)
    num = a[keep, 0]
    if len(num) < 3:
        return keep, [], 0
    step = np.diff(num)
    usual = int(np.median(step))
    gaps, missing = [], 0
    for i in np.nonzero(step > usual)[0]:
        m = int(round(step[i] / usual)) - 1 if usual > 0 else int(step[i]) - 1
        if m <= 0:
            continue
        missing += m
        gaps.append((int(a[keep, 1][i + 1]), f"{m} record(s) missing between record {int(num[i])} and "
                                             f"{int(num[i + 1])} (usual step {usual})"))
    return keep, gaps, missing


def check_index(beam: HumminbirdBeam, time_ms, offset) -> list:
    """Where a ``.IDX`` index (:func:`read_idx`) disagrees with the records of ``beam``:
    ``[(byte_offset, reason), ...]`` for index entries that point at no record read, records
    the index does not list, and entries whose time differs from the record's."""
    rec = dict(zip(beam.offset.tolist(), np.round(beam.time_s * 1000).astype(np.int64).tolist()))
    idx = dict(zip(np.asarray(offset).tolist(), np.asarray(time_ms).tolist()))
    out = [(o, f"the .IDX lists a record here ({idx[o]} ms) that was not read") for o in idx if o not in rec]
    out += [(o, "a record the .IDX does not list") for o in rec if o not in idx]
    out += [(o, f"the .IDX gives {idx[o]} ms, the record {rec[o]} ms") for o in idx if o in rec and idx[o] != rec[o]]
    return sorted(out)


def estimate_sample_spacing(depth_m, amplitude, mask, *, min_m: float = 0.002,
                            max_m: float = 0.2) -> float:
    """Estimate the range between samples (m) from the unit's depth and the bottom echo.

    The records carry no range scale, but each carries the unit's own bottom depth.  For a
    candidate spacing ``s`` the bottom of ping ``k`` lies at sample ``i_k = depth_k / s``; the
    score of ``s`` is the mean over pings of the rise of the echo there (mean amplitude of
    samples ``i_k .. i_k + 2`` minus that of ``i_k - 4 .. i_k - 2``).  The true spacing lines
    up the leading edges of all bottom echoes, so the score peaks there; candidates are a
    0.2 %-step geometric grid over ``[min_m, max_m]``.  Depths vary from ping to ping, which is
    what makes the peak unique.

    Args:
        depth_m: ``(P,)`` depth reported by the unit (m).
        amplitude: ``(P, S)`` echo amplitude.
        mask: ``(P, S)`` True on real samples.
        min_m, max_m: search range for the spacing (m).

    Raises:
        ValueError: naming ``depth_m`` if fewer than two pings have a positive finite depth, and
            ``amplitude`` if the pings hold no samples.
    """
    d = np.asarray(depth_m, np.float64)
    amp = np.where(mask, np.asarray(amplitude, np.float64), 0.0)
    good = np.isfinite(d) & (d > 0)
    if good.sum() < 2:
        raise ValueError("depth_m needs at least two pings with a positive depth to estimate "
                         "the sample spacing; pass sample_spacing_m")
    d, amp = d[good], amp[good]
    n_s = amp.shape[1]
    if n_s == 0:
        raise ValueError("amplitude holds no echo samples (every ping's sample count is 0); pass sample_spacing_m")
    cands = np.exp(np.arange(np.log(min_m), np.log(max_m), np.log1p(0.002)))
    rows = np.arange(len(d))[None, :, None]
    after = np.arange(0, 3)[None, None, :]
    before = np.arange(-4, -1)[None, None, :]
    need = max(2, good.sum() // 2)
    best, best_s = -np.inf, float("nan")
    block = max(1, (1 << 20) // (len(d) * 3))  # candidates per block: about 1 M gathered samples
    for b0 in range(0, len(cands), block):
        s = cands[b0:b0 + block]
        i = np.rint(d[None, :] / s[:, None]).astype(np.int64)[:, :, None]  # (C, P, 1)
        ok = ((i + before) >= 0).all(2) & ((i + after) < n_s).all(2)      # (C, P)
        ia = np.clip(i + after, 0, n_s - 1)
        ib = np.clip(i + before, 0, n_s - 1)
        rise = amp[rows, ia].mean(2) - amp[rows, ib].mean(2)              # (C, P)
        n_ok = ok.sum(1)
        score = np.where(ok, rise, 0.0).sum(1) / np.maximum(n_ok, 1)
        score = np.where(n_ok >= need, score, -np.inf)
        k = int(np.argmax(score))  # the first best, as a loop with a strict > keeps
        if score[k] > best:
            best, best_s = float(score[k]), float(s[k])
    if not np.isfinite(best_s):
        raise ValueError("depth_m does not fit inside the profiles for any spacing in "
                         f"[{min_m}, {max_m}] m; pass sample_spacing_m")
    return best_s


def read_recording(path, *, sample_spacing_m: float | None = None) -> HumminbirdRecording:
    """Read a recording: a ``.DAT`` file (its ``.SON`` files beside it, or in the folder named
    after it) or a folder holding ``.DAT`` / ``.SON`` files.

    Raises:
        ValueError: naming ``path`` if it does not exist or no ``.SON`` file is found, and as :func:`read_son` /
            :func:`read_dat` for unreadable files.
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise ValueError(f"path {p} does not exist")
    if p.is_dir():
        folder, dats = p, sorted(p.glob("*.DAT")) + sorted(p.glob("*.dat"))
        dat = dats[0] if dats else None
    else:
        folder, dat = p.parent, p
        sub = p.with_suffix("")
        if sub.is_dir():
            folder = sub
    sons = sorted(set(folder.glob("*.SON")) | set(folder.glob("*.son")))
    if not sons:
        raise ValueError(f"path {p} has no .SON files (looked in {folder})")
    for s in sons:
        if not s.is_file():
            raise ValueError(f"{s}: not a file (a .SON beam file must be a file)")
    header = read_dat(dat) if dat is not None and dat.is_file() else None
    beams = {}
    for s in sons:
        b = read_son(s, sample_spacing_m=sample_spacing_m)
        idx = next((i for i in (s.with_suffix(".IDX"), s.with_suffix(".idx")) if i.is_file()), None)
        if idx is not None:
            try:
                t, off = read_idx(idx)
                problems = check_index(b, t, off)
            except ValueError as e:
                problems = [(0, str(e))]
            b = dataclasses.replace(b, index_problems=problems)
        beams[s.stem] = b
    return HumminbirdRecording(header=header, beams=beams)


__all__ = ["HumminbirdBeam", "HumminbirdRecording", "read_recording", "read_son", "read_dat",
           "read_idx", "check_index", "humminbird_to_latlon", "estimate_sample_spacing", "HUMMINBIRD_RADIUS_M",
           "BEAM_NAMES", "MAGIC"]
