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
rules of :mod:`jaxfusion._beams`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from jaxfusion._beams import Beams, make_beams
from jaxfusion._grid import Grid, make_grid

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
    """

    time: np.ndarray
    pose: np.ndarray
    range: np.ndarray
    raw_mm: np.ndarray
    bearing: np.ndarray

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

    def beams(self, fov: float = BEAM_WIDTH_RAD, index=None) -> Beams:
        """All readings (line-major, sensor-minor) as :class:`jaxfusion.Beams` (sensors at the
        robot's centre)."""
        sel = slice(None) if index is None else index
        pose, rng = self.pose[sel], self.range[sel]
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
                      bearing=np.radians(np.asarray(BEARINGS_DEG)))


def pioneer_grid() -> Grid:
    """The reference map's grid in the world frame: origin (-6, -10) m, 0.1 m, 150 x 300."""
    return make_grid(GRID_ORIGIN, RESOLUTION_M, GRID_SHAPE)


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

    The axes are located as the bounding box of the green ("unknown") pixels; each cell's
    colour is sampled at its centre.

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
    cx = np.clip((c0 + (np.arange(w) + 0.5) / w * (c1 - c0)).astype(int), 0, im.shape[1] - 1)
    # plot row j (y index, 0 at the bottom) at pixel r1 - (j + 0.5) / h * (r1 - r0)
    ry = np.clip((r1 - (np.arange(h) + 0.5) / h * (r1 - r0)).astype(int), 0, im.shape[0] - 1)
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


__all__ = ["BEARINGS_DEG", "NO_ECHO_MM", "MIN_RANGE_M", "MAX_RANGE_M", "BEAM_WIDTH_RAD", "THICKNESS_M",
           "PioneerLog", "read_pioneer", "pioneer_grid", "ReferenceMap", "reference_map", "occupied_iou"]
