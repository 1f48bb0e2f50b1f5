"""Reader for the real 8-sonar Pioneer log (``shared/data/pioneer-8-sonar``) and its reference map.

Per the folder's README (Udacity RoboND occupancy-grid quiz data):

* ``measurement.txt``: ``t_ms r1 ... r8`` per line, ranges in mm, 5110 = no echo;
* ``poses.txt``: ``t_ms x_mm y_mm theta_decideg`` (odometry, starting at 0 0 0; the same
  timestamps);
* sensor bearings ``[-90, -37.5, -22.5, -7.5, 7.5, 22.5, 37.5, 90]`` deg (r1 .. r8), all at
  the robot's centre; ``Zmin`` 170 mm, ``Zmax`` 5000 mm, beam width 20 deg, obstacle
  thickness 200 mm; the map 30 x 15 m at 100 mm.
* ``Map_reference_output.png``: Udacity's result drawn by matplotlib: 300 x 150 cells,
  black occupied, red free, green unknown.  Udacity's solution places cell ``(i, j)`` of
  that plot at ``x = 100 i + 50 - 6000`` mm, ``y = -(100 j + 50) + 5000`` mm (the robot
  starts at one fifth of the width and one third of the height, and the plot's y axis runs
  against the world's).  :func:`reference_map` returns it in the world frame on
  :func:`pioneer_grid` (origin (-6, -10) m, 0.1 m, 150 x 300).

Ranges become metres with 5110 mm as ``+inf`` (no echo: the cone is cleared out to
``Zmax``); readings above ``Zmax`` otherwise, or below ``Zmin``, are ignored by the reading
rules of :mod:`jaxfusion.core.beams`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from jaxfusion.core.beams import Beams, make_beams
from jaxfusion.core.grid import Grid, make_grid

BEARINGS_DEG = (-90.0, -37.5, -22.5, -7.5, 7.5, 22.5, 37.5, 90.0)
NO_ECHO_MM = 5110
MIN_RANGE_M = 0.17
MAX_RANGE_M = 5.0
BEAM_WIDTH_RAD = math.radians(20.0)
THICKNESS_M = 0.2
RESOLUTION_M = 0.1
GRID_ORIGIN = (-6.0, -10.0)
GRID_SHAPE = (150, 300)


@dataclasses.dataclass(frozen=True)
class PioneerLog:
    """The 8-sonar log.

    Attributes:
        time: ``(T,)`` float64 seconds from the first line.
        pose: ``(T, 3)`` float64 robot ``(x, y, yaw)`` (m, m, rad).
        range: ``(T, 8)`` float64 readings (m; ``+inf`` no echo).
        raw_mm: ``(T, 8)`` int readings as logged (mm).
        bearing: ``(8,)`` float64 sensor bearings (rad).
        raw_pose: ``(T, 3)`` int poses as logged (x mm, y mm, heading in 0.1 deg, 0..3599).
    """

    time: np.ndarray
    pose: np.ndarray
    range: np.ndarray
    raw_mm: np.ndarray
    bearing: np.ndarray
    raw_pose: np.ndarray

    @property
    def n_readings(self) -> int:
        return int(self.range.size)

    def counts(self) -> dict[str, int]:
        """Readings by kind: ``echo`` (within [Zmin, Zmax]), ``no_echo`` (5110), ``out_of_range``."""
        no = self.raw_mm == NO_ECHO_MM
        r = self.raw_mm / 1000.0
        echo = ~no & (r >= MIN_RANGE_M) & (r < MAX_RANGE_M)
        return {"lines": int(self.time.size), "readings": self.n_readings, "echo": int(echo.sum()),
                "no_echo": int(no.sum()), "out_of_range": int((~no & ~echo).sum())}

    def beams(self, fov: float = BEAM_WIDTH_RAD, index=None, *, no_echo: str = "clear") -> Beams:
        """All readings (line-major, sensor-minor) as :class:`jaxfusion.Beams` (sensors at the
        robot's centre).

        Args:
            fov: the cones' opening angle (rad).
            index: an index or slice of lines (None: all).
            no_echo: what a 5110 mm reading does: ``"clear"`` (``+inf``, REP-117: the cone is
                cleared out to ``Zmax``) or ``"ignore"`` (NaN, skipped, as ROS
                range_sensor_layer's ``clear_on_max_reading=False`` and Udacity's solution do).

        Raises:
            ValueError: for another ``no_echo``.
        """
        if no_echo not in ("clear", "ignore"):
            raise ValueError(f"no_echo must be 'clear' or 'ignore', got {no_echo!r}")
        sel = slice(None) if index is None else index
        pose, rng = self.pose[sel], self.range[sel]
        if no_echo == "ignore":
            rng = np.where(np.isposinf(rng), np.nan, rng)
        t, n = rng.shape
        x = np.repeat(pose[:, 0], n)
        y = np.repeat(pose[:, 1], n)
        yaw = (pose[:, 2][:, None] + self.bearing[None, :]).reshape(-1)
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        return make_beams(x, y, yaw, rng.reshape(-1), min_range=MIN_RANGE_M, max_range=MAX_RANGE_M, fov=fov)

    def sensor_index(self) -> np.ndarray:
        """``(T * 8,)`` sensor index of each beam of :meth:`beams`."""
        return np.tile(np.arange(self.range.shape[1], dtype=np.int32), self.range.shape[0])


def _read_table(path: pathlib.Path, ncols: int) -> np.ndarray:
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):  # a loop over lines (host I/O)
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != ncols:
            raise ValueError(f"{path}: line {lineno}: expected {ncols} numbers, got {len(parts)}")
        try:
            rows.append([int(p) for p in parts])
        except ValueError:
            raise ValueError(f"{path}: line {lineno}: not an integer in {line.strip()!r}") from None
    if not rows:
        raise ValueError(f"{path}: no data lines")
    return np.asarray(rows, np.int64)


def read_pioneer(folder) -> PioneerLog:
    """Read ``measurement.txt`` and ``poses.txt`` from ``folder``.

    Raises:
        FileNotFoundError: when a file is missing.
        ValueError: naming the file and line, for a malformed line, different line counts or
            mismatched timestamps.
    """
    d = pathlib.Path(folder)
    meas = _read_table(d / "measurement.txt", 9)
    poses = _read_table(d / "poses.txt", 4)
    if meas.shape[0] != poses.shape[0]:
        raise ValueError(f"{d}: measurement.txt has {meas.shape[0]} lines but poses.txt {poses.shape[0]}")
    bad = np.nonzero(meas[:, 0] != poses[:, 0])[0]
    if bad.size:
        raise ValueError(f"{d / 'poses.txt'}: line {bad[0] + 1}: timestamp {poses[bad[0], 0]} differs from "
                         f"measurement.txt's {meas[bad[0], 0]}")
    raw = meas[:, 1:]
    rng = np.where(raw == NO_ECHO_MM, np.inf, raw / 1000.0)
    yaw = np.radians(poses[:, 3] / 10.0)
    pose = np.stack([poses[:, 1] / 1000.0, poses[:, 2] / 1000.0, (yaw + np.pi) % (2 * np.pi) - np.pi], axis=-1)
    return PioneerLog(time=(meas[:, 0] - meas[0, 0]) / 1000.0, pose=pose, range=rng, raw_mm=raw,
                      bearing=np.radians(np.asarray(BEARINGS_DEG)), raw_pose=poses[:, 1:].copy())


#: the sensor ids :func:`write_pioneer_log` gives the eight sonars (r1 .. r8)
SONAR_IDS = tuple(f"sonar{k + 1}" for k in range(len(BEARINGS_DEG)))


def write_pioneer_log(folder, out, *, reference_out=None) -> dict:
    """Convert the Pioneer folder (``measurement.txt``, ``poses.txt`` and, where present,
    ``Map_reference_output.png``) into a jaxfusion log, and its reference map into a ``.map.npz``.

    The log holds eight ``ultrasound`` sensors ``sonar1`` .. ``sonar8`` at the robot's centre
    with the bearings :data:`BEARINGS_DEG` as mounting yaw, the poses (odometry frame, ``t`` the
    logged milliseconds / 1000) and every reading (``Zmin`` 0.17 m, ``Zmax`` 5 m, 20 deg
    cones; 5110 mm as ``+inf``, no echo).  The reference (:func:`reference_map`, Udacity's
    result) is written with :func:`jaxfusion.io.maps.save_map`: occupied 254, free 0, unknown 255
    on :func:`pioneer_grid`, to ``reference_out`` (default ``<out>.reference.map.npz``).

    Returns:
        ``{"log": path, "reference": path or None, "readings": n, "lines": n}``.

    Raises:
        FileNotFoundError, ValueError: as :func:`read_pioneer`; ``FileExistsError`` when ``out`` exists.
    """
    from jaxfusion.io.log import LogWriter
    from jaxfusion.io.maps import save_map

    d = pathlib.Path(folder)
    log = read_pioneer(d)
    meas = _read_table(d / "measurement.txt", 9)
    t = meas[:, 0] / 1000.0
    out = pathlib.Path(out)
    with LogWriter(out, metadata={"source": str(d), "converter": "calib.write_pioneer_log",
                                  "note": "Udacity RoboND 8-sonar log; poses are odometry"}) as w:
        for sid, b in zip(SONAR_IDS, BEARINGS_DEG):
            w.add_sensor(sid, "ultrasound", x=0.0, y=0.0, z=0.0, yaw=math.radians(b))
        w.write_poses(t, log.pose[:, 0], log.pose[:, 1], log.pose[:, 2])
        n = len(SONAR_IDS)
        ids = np.tile(np.asarray(SONAR_IDS, dtype=object), len(t))
        w.write_ranges(np.repeat(t, n), ids, log.range.reshape(-1).astype(np.float32), min_range=MIN_RANGE_M,
                       max_range=MAX_RANGE_M, fov=BEAM_WIDTH_RAD)
    ref_path = None
    png = d / "Map_reference_output.png"
    if png.is_file():
        from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION

        ref = reference_map(png)
        cm = np.where(ref.occupied, LETHAL, np.where(ref.free, FREE_COST, NO_INFORMATION)).astype(np.uint8)
        ref_path = pathlib.Path(reference_out) if reference_out else out.with_name(out.name + ".reference.map.npz")
        save_map(ref_path, costmap=cm, origin=GRID_ORIGIN, resolution=RESOLUTION_M)
    return {"log": out, "reference": ref_path, "readings": int(log.range.size), "lines": int(t.size)}


def pioneer_grid() -> Grid:
    """The reference map's grid in the world frame: origin (-6, -10) m, 0.1 m, 150 x 300."""
    return make_grid(GRID_ORIGIN, RESOLUTION_M, GRID_SHAPE)


_PHASE_X = -0.75  # see reference_map
_PHASE_Y = -0.25


@dataclasses.dataclass(frozen=True)
class ReferenceMap:
    """Udacity's reference result on :func:`pioneer_grid` (row ``i`` at ``y = -10 + 0.1 (i + 0.5)``).

    Attributes:
        occupied, free, unknown: ``(150, 300)`` bool.
    """

    occupied: np.ndarray
    free: np.ndarray
    unknown: np.ndarray


def reference_map(path) -> ReferenceMap:
    """Read ``Map_reference_output.png`` (a matplotlib figure) into cells.

    The axes are located as the bounding box of the green ("unknown") pixels (it ends at the
    axes' spines).  The figure is not an image of cells but one dot marker per cell, centred
    on the cell's integer index, on axes that run from 0 to 300 (150): the first column's
    dots are half cut off by the spine, and each dot is partly painted over by the next one
    drawn.  A cell's visible colour therefore lies before the middle of its 1/300 (1/150) of
    the axes: it is sampled at ``(i - 0.75) / 300`` across and ``(j - 0.25) / 150`` up.  Those
    phases were measured, not derived: sampling at the middle, ``(i + 0.5)``, reads every cell
    one cell to the side in x and in y (occupied IoU 0.45 with :func:`udacity_reference_map`,
    0.95 after a one-cell shift); over phases in quarter cells the chosen ones agree best with
    that re-implementation (99.8 % of cells, occupied IoU 0.97).

    Raises:
        ValueError: naming the file when it is not an image with the expected colours.
    """
    try:
        from PIL import Image
    except ImportError as e:  # pragma: no cover - PIL is a dependency of rerun/matplotlib stacks
        raise ValueError(f"{path}: reading the reference map needs Pillow ({e})") from None
    p = pathlib.Path(path)
    try:
        im = np.asarray(Image.open(p).convert("RGB")).astype(np.int32)
    except OSError as e:
        raise ValueError(f"{p}: not a readable image ({e})") from None
    green = (im[..., 0] < 40) & (im[..., 1] > 100) & (im[..., 1] < 160) & (im[..., 2] < 40)
    rows, cols = np.nonzero(green)
    if rows.size < 1000:
        raise ValueError(f"{p}: found no green (unknown) plot area")
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    h, w = GRID_SHAPE
    # cell i of plot column (j of plot row, 0 at the bottom) at pixel c0 + (i + PHASE_X) / w (c1 - c0)
    cx = np.clip(np.round(c0 + (np.arange(w) + _PHASE_X) / w * (c1 - c0)).astype(int), 0, im.shape[1] - 1)
    ry = np.clip(np.round(r1 - (np.arange(h) + _PHASE_Y) / h * (r1 - r0)).astype(int), 0, im.shape[0] - 1)
    px = im[ry[:, None], cx[None, :]]  # (h plot rows, w), plot row 0 at the bottom
    black = px.max(-1) < 60
    red = (px[..., 0] > 150) & (px[..., 1] < 80) & (px[..., 2] < 80)
    unk = ~black & ~red
    # plot y index j is world y = 5 - 0.1 (j + 0.5): grid row i = 149 - j
    flip = lambda a: a[::-1].copy()  # noqa: E731
    return ReferenceMap(occupied=flip(black), free=flip(red), unknown=flip(unk))


def occupied_iou(a, b, *, max_shift: int = 0) -> tuple[float, tuple[int, int]]:
    """IoU of two occupied masks, best over integer shifts of ``a`` by up to ``max_shift``
    cells in each direction.  Returns ``(iou, (dy, dx))``."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    best, arg = -1.0, (0, 0)
    for dy in range(-max_shift, max_shift + 1):  # a small alignment search
        for dx in range(-max_shift, max_shift + 1):
            s = np.zeros_like(a)
            ys, yd = (slice(0, a.shape[0] - dy), slice(dy, None)) if dy >= 0 else (slice(-dy, None), slice(0, dy))
            xs, xd = (slice(0, a.shape[1] - dx), slice(dx, None)) if dx >= 0 else (slice(-dx, None), slice(0, dx))
            s[yd, xd] = a[ys, xs]
            union = np.sum(s | b)
            iou = float(np.sum(s & b) / union) if union else 0.0
            if iou > best:
                best, arg = iou, (dy, dx)
    return best, arg


def udacity_reference_map(log: PioneerLog, *, theta_scale: float = math.pi / 1800.0, half_angle: float | None = None,
                          no_echo: str = "ignore") -> tuple[ReferenceMap, np.ndarray]:
    """A NumPy re-implementation of the rules by which Udacity's quiz solution drew
    ``Map_reference_output.png``, on :func:`pioneer_grid`; it checks our reader and frames.

    What that solution does, in our words:

    * the map is 300 x 150 cells of 100 mm; cell ``(i, j)`` has its centre at
      ``x = 100 i + 50 - 6000`` mm, ``y = 5000 - (100 j + 50)`` mm (so plot row ``j`` is our
      grid row ``149 - j``);
    * for every log line, every cell whose centre lies within ``Zmax`` = 5000 mm of the robot
      gets the inverse model's log-odds added (prior 0, no clamping);
    * the inverse model takes the cell's distance ``r`` and its bearing ``phi = atan2(dy, dx) -
      theta`` relative to the heading ``theta`` (the logged 0.1 deg units taken to radians),
      without wrapping ``phi`` into ``[-pi, pi]``, and picks the one sensor whose bearing is
      nearest to ``phi`` (the first on a tie);
    * it adds nothing when ``r > min(Zmax, Z + alpha / 2)`` (``alpha`` = 200 mm), or the
      reading ``Z`` is above ``Zmax`` or below ``Zmin`` = 170 mm.  Its angular test compares
      ``|phi - theta_k|`` with a beam width of 20 written in degrees against radians, so it
      never rejects a cell: every cell belongs to its nearest bearing, with no cone edge;
    * otherwise it adds ``+0.4`` when ``Z < Zmax`` and ``|r - Z| < alpha / 2``, and ``-0.4``
      when ``r <= Z``.  A no-echo reading (5110 mm > ``Zmax``) therefore adds nothing at all:
      it clears no cell;
    * the plot is black where ``l > 0``, red where ``l < 0`` and green where ``l == 0``.

    Args:
        log: the log from :func:`read_pioneer` (its ``raw_mm`` readings are used).
        theta_scale: radians per logged heading unit (default 0.1 deg; exposed to test the
            frame, not to be changed).
        half_angle: None for the reference's behaviour; a half opening angle (rad) adds the
            angular limit it meant to have (``|phi - theta_k| <= half_angle``), to measure
            what the nearest-bearing sectors contribute.
        no_echo: ``"ignore"`` for the reference's behaviour; ``"clear"`` treats 5110 mm as a
            reading at ``Zmax`` that clears out to it (REP-117 ``+inf``), to measure that rule.

    Raises:
        ValueError: for another ``no_echo``.

    Returns:
        ``(ReferenceMap, logodds)``: the classes and the ``(150, 300)`` float64 log-odds sums,
        both in the world frame of :func:`pioneer_grid` (row ``k`` at ``y = -10 + 0.1 (k + 0.5)``).
    """
    if no_echo not in ("clear", "ignore"):
        raise ValueError(f"no_echo must be 'clear' or 'ignore', got {no_echo!r}")
    h, w = GRID_SHAPE
    zmax, zmin, alpha = 1000 * MAX_RANGE_M, 1000 * MIN_RANGE_M, 1000 * THICKNESS_M
    xs = 100.0 * np.arange(w) + 50 - 6000  # (W,) mm, plot column i
    ys = 5000 - (100.0 * np.arange(h) + 50)  # (H,) mm, plot row j
    cx, cy = np.meshgrid(xs, ys)  # (H, W) plot frame
    bearing = np.radians(np.asarray(BEARINGS_DEG))
    pose = np.asarray(log.raw_pose, np.float64)
    lo = np.zeros((h, w))
    raw = log.raw_mm.astype(np.float64)
    if no_echo == "clear":
        raw = np.where(log.raw_mm == NO_ECHO_MM, zmax, raw)
    for (x, y, th), z in zip(pose, raw):  # a loop over the 413 lines (host)
        dx, dy = cx - x, cy - y
        r = np.hypot(dx, dy)
        near = r <= zmax
        phi = np.arctan2(dy, dx) - th * theta_scale
        k = np.argmin(np.abs(phi[..., None] - bearing), axis=-1)  # first wins a tie
        zk = z[k]
        skip = (r > np.minimum(zmax, zk + alpha / 2)) | (zk > zmax) | (zk < zmin)
        if half_angle is not None:
            skip |= np.abs(phi - bearing[k]) > half_angle
        occ = (zk < zmax) & (np.abs(r - zk) < alpha / 2)
        free = ~occ & (r <= zk)
        lo += np.where(near & ~skip, np.where(occ, 0.4, np.where(free, -0.4, 0.0)), 0.0)
    lo = lo[::-1].copy()  # plot row j -> grid row 149 - j
    return ReferenceMap(occupied=lo > 0, free=lo < 0, unknown=lo == 0), lo


def class_agreement(a: ReferenceMap, b: ReferenceMap) -> dict[str, float]:
    """IoU of each class (occupied, free, unknown) between two maps, and the fraction of all
    cells whose class agrees."""
    out = {}
    for name in ("occupied", "free", "unknown"):
        x, y = np.asarray(getattr(a, name), bool), np.asarray(getattr(b, name), bool)
        union = np.sum(x | y)
        out[name] = float(np.sum(x & y) / union) if union else 1.0
    cls = lambda m: np.where(m.occupied, 1, np.where(m.free, -1, 0))  # noqa: E731
    out["cells_agreeing"] = float(np.mean(cls(a) == cls(b)))
    return out


__all__ = ["BEARINGS_DEG", "NO_ECHO_MM", "MIN_RANGE_M", "MAX_RANGE_M", "BEAM_WIDTH_RAD", "THICKNESS_M",
           "PioneerLog", "read_pioneer", "pioneer_grid", "ReferenceMap", "reference_map", "occupied_iou",
           "udacity_reference_map", "class_agreement", "SONAR_IDS", "write_pioneer_log"]
