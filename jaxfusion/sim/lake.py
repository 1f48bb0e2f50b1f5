"""A seeded surface-vehicle sonar survey of a lake, after the ECHO Park experiment of Lee et al.
("Development of Advanced Sonar Sensor Model for Underwater Terrain Mapping based on Occupancy
Grids").  It simulates only: the lake, the route and the pings; mapping them is
:func:`jaxfusion.underwater.pipeline.survey_terrain`'s job.

* :class:`Lake` (:func:`make_lake`): a bed 1-10 m deep, tilted gently toward the centre (a
  bowl), with features (a mound, a trench, boulders), and a bottom material per region from
  Table 2 (clay in the basin, sandstone on the slopes, granite boulders).  ``z`` is up, the
  water surface at ``z = 0``.
* :func:`lawnmower`: a lawnmower route of straight lines joined by half-turns, sampled at the
  ping rate, with GPS noise (a slow random walk plus white noise) and a noisy heading.
* :func:`simulate_pings`: for each ping of a :class:`jaxfusion.underwater.scan.MechanicalScan`
  head, an echo-strength profile along range.  The bottom return is the sum over sub-rays across
  the fan (the 20 deg along-track opening) of a pulse at each sub-ray's range, weighted by the
  beam pattern ``1 - (theta / W)^2``, the incidence, the material's ``|C|`` and the two-way
  absorption ``10^(-0.04 r)`` (675 kHz); speckle and a noise floor are added.  Spurious
  returns *below* the bottom (multipath / sub-bottom), which the paper's raw data show, are
  added to some pings, and the detector then sometimes reports them.  The detected range is
  the strongest sample after the blanking distance.

Everything is NumPy, vectorised over pings, and deterministic for a given seed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxfusion.underwater.acoustics import material
from jaxfusion.underwater.scan import MechanicalScan, beam_axis, scan_angles, scan_beam_poses

#: Region materials (Table 2 names): basin, slopes, boulders.
MATERIALS = ("Clay", "Sandstone", "Granite")


@dataclasses.dataclass(frozen=True)
class Lake:
    """A lake bed over ``[0, width] x [0, height]`` (m).

    Attributes:
        width, height: extent (m).
        d_min, d_max: shallowest and deepest nominal depth (m).
        mounds: ``(K, 4)`` feature bumps ``(x, y, radius, height)`` (m; height < 0 digs).
        boulders: ``(J, 3)`` ``(x, y, radius)`` of granite boulders (m), 0.4 m high.
    """

    width: float
    height: float
    d_min: float
    d_max: float
    mounds: np.ndarray
    boulders: np.ndarray

    def depth(self, x, y) -> np.ndarray:
        """Depth (m, positive down) of the bed at ``(x, y)``; clipped to ``[d_min, d_max]``."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        cx, cy = self.width / 2, self.height / 2
        # a bowl: shallow at the shores, deepest a little off the centre, gently tilted
        q = ((x - cx * 0.9) / (0.62 * self.width)) ** 2 + ((y - cy * 1.05) / (0.62 * self.height)) ** 2
        d = self.d_min + (self.d_max - self.d_min) * np.clip(1.0 - q, 0.0, 1.0) ** 0.8
        for mx, my, mr, mh in self.mounds:
            d = d - mh * np.exp(-((x - mx) ** 2 + (y - my) ** 2) / (2 * mr * mr))
        for bx, by, br in self.boulders:
            d = d - 0.4 * np.clip(1.0 - ((x - bx) ** 2 + (y - by) ** 2) / (br * br), 0.0, 1.0) ** 0.5
        return np.clip(d, self.d_min, self.d_max)

    def elevation(self, x, y) -> np.ndarray:
        """Bed elevation ``z = -depth`` (m)."""
        return -self.depth(x, y)

    def material_index(self, x, y) -> np.ndarray:
        """Index into :data:`MATERIALS` of the bottom at ``(x, y)``."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        d = self.depth(x, y)
        idx = np.where(d > self.d_min + 0.55 * (self.d_max - self.d_min), 0, 1)
        for bx, by, br in self.boulders:
            idx = np.where((x - bx) ** 2 + (y - by) ** 2 <= br * br, 2, idx)
        return idx

    def reflection(self, x, y) -> np.ndarray:
        """``|C|`` of the bottom material at ``(x, y)`` (Table 2)."""
        cs = np.array([abs(material(m).c) for m in MATERIALS])
        return cs[self.material_index(x, y)]


def make_lake(seed: int = 0, width: float = 30.0, height: float = 30.0, d_min: float = 1.0,
              d_max: float = 10.0) -> Lake:
    """A seeded :class:`Lake`.

    Raises:
        ValueError: for a non-positive extent or ``not 0 < d_min < d_max``.
    """
    if not (width > 0 and height > 0):
        raise ValueError(f"width and height must be > 0, got {width!r}, {height!r}")
    if not (0 < d_min < d_max):
        raise ValueError(f"d_min must satisfy 0 < d_min < d_max, got d_min={d_min!r}, d_max={d_max!r}")
    rng = np.random.default_rng(seed)
    s = min(width, height)
    mounds = np.array([[width * 0.3, height * 0.35, 0.08 * s, 1.5],
                       [width * 0.65, height * 0.6, 0.06 * s, -1.0],
                       [width * rng.uniform(0.3, 0.7), height * rng.uniform(0.3, 0.7), 0.05 * s, 0.8]])
    nb = 4
    boulders = np.stack([rng.uniform(0.2, 0.8, nb) * width, rng.uniform(0.2, 0.8, nb) * height,
                         rng.uniform(0.3, 0.7, nb)], -1)
    return Lake(width=float(width), height=float(height), d_min=float(d_min), d_max=float(d_max),
                mounds=mounds, boulders=boulders)


@dataclasses.dataclass(frozen=True)
class Route:
    """A sampled vehicle route (``P`` pings).

    Attributes:
        t: ``(P,)`` time (s).
        x, y, heading: ``(P,)`` true pose (m, m, rad counter-clockwise from +x).
        x_gps, y_gps, heading_meas: ``(P,)`` measured pose (GPS noise, compass noise).
        straight: ``(P,)`` bool, True on the straight lines (ground truth for the filter).
        line: ``(P,)`` int, the straight line each sample is on (-1 in turns and transits).
        heave_m, roll_rad: ``(P,)`` the boat's true heave (m, up) and roll (rad), or None.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    x_gps: np.ndarray
    y_gps: np.ndarray
    heading_meas: np.ndarray
    straight: np.ndarray
    line: np.ndarray | None = None
    heave_m: np.ndarray | None = None
    roll_rad: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class SurveyErrors:
    """Error sources of a real small-boat survey, each off (0) by default; none is compensated
    for by the mapper (it sees the measured pose and the nominal sound speed).

    Attributes:
        heave_m: amplitude (m) of the boat's heave, the transducer moving up and down on the
            waves; 0.05-0.2 m for a small boat in a lake's chop.
        roll_deg: amplitude (deg) of roll, which turns the across-track scan; 2-5 deg.
        wave_period_s: period (s) of heave and roll (each the sum of two waves near it).
        gnss_m: standard deviation (m) of a slowly wandering horizontal GNSS error (first-order
            Gauss-Markov, time constant ``gnss_tau_s``), on top of the route's small noise;
            0.5-2 m for code-phase GNSS without corrections.
        gnss_tau_s: its correlation time (s).
        sound_speed: relative error of the sound speed the sounder assumes (every range is
            scaled by ``1 + sound_speed``); 0.01-0.02 for a profile that was not measured.
    """

    heave_m: float = 0.0
    roll_deg: float = 0.0
    wave_period_s: float = 4.0
    gnss_m: float = 0.0
    gnss_tau_s: float = 60.0
    sound_speed: float = 0.0

    def __post_init__(self):
        for f in ("heave_m", "roll_deg", "gnss_m"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f} must be finite and >= 0, got {v!r}")
        for f in ("wave_period_s", "gnss_tau_s"):
            if not (math.isfinite(getattr(self, f)) and getattr(self, f) > 0):
                raise ValueError(f"{f} must be finite and > 0, got {getattr(self, f)!r}")
        if not (math.isfinite(self.sound_speed) and abs(self.sound_speed) < 0.2):
            raise ValueError(f"sound_speed must be a fraction within (-0.2, 0.2), got {self.sound_speed!r}")

    @classmethod
    def realistic(cls) -> SurveyErrors:
        """The middle of each range above: heave 0.1 m, roll 3 deg, GNSS 1 m, sound speed 1.5 %."""
        return cls(heave_m=0.1, roll_deg=3.0, gnss_m=1.0, sound_speed=0.015)


def _lines(width, height, spacing_m, margin_m, step_m):
    """Lines along x over ``[0, width] x [0, height]`` joined by half-turns, sampled every
    ``step_m`` of path: ``(x, y, heading, straight, line)``; ``line`` numbers the straight
    lines from 0 (-1 in the turns)."""
    x0, x1 = margin_m, width - margin_m - spacing_m / 2
    if x1 <= x0:
        raise ValueError(f"margin_m {margin_m!r} leaves no room for a line in a lake {width} m wide")
    ys = np.arange(margin_m, height - margin_m + 1e-9, spacing_m)
    seg = []  # (kind, params) pieces: ("line", xa, xb, y) or ("turn", cx, cy, direction)
    for i, y in enumerate(ys):
        xa, xb = (x0, x1) if i % 2 == 0 else (x1, x0)
        seg.append(("line", xa, xb, y))
        if i + 1 < len(ys):
            seg.append(("turn", xb, y + spacing_m / 2, 1.0 if i % 2 == 0 else -1.0))
    r_turn = spacing_m / 2
    lengths = np.array([abs(s[2] - s[1]) if s[0] == "line" else math.pi * r_turn for s in seg])
    total = lengths.sum()
    s_all = np.arange(0.0, total, step_m)
    which = np.minimum(np.searchsorted(np.cumsum(lengths), s_all, side="right"), len(seg) - 1)
    local = s_all - np.concatenate([[0.0], np.cumsum(lengths)])[which]
    x = np.empty_like(s_all)
    y = np.empty_like(s_all)
    hd = np.empty_like(s_all)
    straight = np.zeros(s_all.shape, bool)
    line = np.full(s_all.shape, -1, np.int64)
    for k, sg in enumerate(seg):
        m = which == k
        if not m.any():
            continue
        if sg[0] == "line":
            _, xa, xb, yy = sg
            d = 1.0 if xb > xa else -1.0
            x[m], y[m], hd[m] = xa + d * local[m], yy, 0.0 if d > 0 else math.pi
            straight[m] = True
            line[m] = k // 2
        else:
            _, cx, cy, d = sg
            ang = local[m] / r_turn  # 0..pi
            # start at (cx, cy - r): a left (counter-clockwise) half-turn at the east end, a
            # right (clockwise) one at the west end
            phi = -math.pi / 2 + d * ang
            x[m], y[m] = cx + r_turn * np.cos(phi), cy + r_turn * np.sin(phi)
            hd[m] = phi + d * math.pi / 2
    return x, y, hd, straight, line


def _waves(rng, t, amplitude, period):
    """Two waves near ``period`` with random phases, scaled so the peak is about ``amplitude``."""
    if amplitude == 0:
        return np.zeros_like(t)
    w1, w2 = 2 * math.pi / period, 2 * math.pi / (period * 1.37)
    p1, p2 = rng.uniform(0, 2 * math.pi, 2)
    return amplitude * (0.7 * np.sin(w1 * t + p1) + 0.3 * np.sin(w2 * t + p2))


def lawnmower(lake: Lake, *, spacing_m: float = 3.0, margin_m: float = 2.0, speed_m_s: float = 1.0,
              dt_s: float = 0.0312, gps_sigma_m: float = 0.05, gps_walk_m: float = 0.02,
              heading_sigma_rad: float = 0.01, seed: int = 0, crossing: bool = False,
              errors: SurveyErrors | None = None) -> Route:
    """Lines along x, ``spacing_m`` apart, joined by half-turns of diameter ``spacing_m``; with
    ``crossing``, then a second set of lines along y over the same lake (the crossing lines a
    surveyor runs to check a survey), reached by a straight transit.  ``errors`` adds a
    wandering GNSS error to the measured positions and the boat's heave and roll to the route
    (:class:`SurveyErrors`); ``Route.line`` numbers the straight lines (x lines first).

    Raises:
        ValueError: for non-positive spacing, speed or time step, or a margin that leaves no
            room for a line.
    """
    for n, v in (("spacing_m", spacing_m), ("speed_m_s", speed_m_s), ("dt_s", dt_s)):
        if not v > 0:
            raise ValueError(f"{n} must be > 0, got {v!r}")
    step = speed_m_s * dt_s
    x, y, hd, straight, line = _lines(lake.width, lake.height, spacing_m, margin_m, step)
    if crossing:
        # the same pattern along y: swap the axes (a reflection, so heading h becomes pi/2 - h)
        y2, x2, h2, s2, l2 = _lines(lake.height, lake.width, spacing_m, margin_m, step)
        h2 = math.pi / 2 - h2
        gap = math.hypot(x2[0] - x[-1], y2[0] - y[-1])
        n_tr = max(int(gap / step), 1)
        f = np.arange(1, n_tr + 1) / (n_tr + 1)
        tx, ty = x[-1] + f * (x2[0] - x[-1]), y[-1] + f * (y2[0] - y[-1])
        th = np.full(n_tr, math.atan2(y2[0] - y[-1], x2[0] - x[-1]))
        n1 = int(line.max()) + 1
        x = np.concatenate([x, tx, x2])
        y = np.concatenate([y, ty, y2])
        hd = np.concatenate([hd, th, h2])
        straight = np.concatenate([straight, np.zeros(n_tr, bool), s2])
        line = np.concatenate([line, np.full(n_tr, -1), np.where(l2 >= 0, l2 + n1, -1)])
    rng = np.random.default_rng(seed)
    n = len(x)
    t = (np.arange(n) * step) / speed_m_s  # as the path's sample positions over the speed
    walk = np.cumsum(rng.normal(0, gps_walk_m * math.sqrt(dt_s), (n, 2)), axis=0)
    xg = x + walk[:, 0] + rng.normal(0, gps_sigma_m, n)
    yg = y + walk[:, 1] + rng.normal(0, gps_sigma_m, n)
    hm = hd + rng.normal(0, heading_sigma_rad, n)
    heave = roll = None
    if errors is not None:
        erng = np.random.default_rng([seed, 1])
        if errors.gnss_m > 0:  # first-order Gauss-Markov: stationary std gnss_m, time constant tau
            phi = math.exp(-dt_s / errors.gnss_tau_s)
            q = errors.gnss_m * math.sqrt(1 - phi * phi)
            e = np.empty((n, 2))
            e[0] = erng.normal(0, errors.gnss_m, 2)
            drive = erng.normal(0, q, (n, 2))
            for k in range(1, n):  # a recursion over time samples (host, not a kernel)
                e[k] = phi * e[k - 1] + drive[k]
            xg, yg = xg + e[:, 0], yg + e[:, 1]
        heave = _waves(erng, t, errors.heave_m, errors.wave_period_s)
        roll = _waves(erng, t, math.radians(errors.roll_deg), errors.wave_period_s * 0.8)
    return Route(t=t, x=x, y=y, heading=np.mod(hd + np.pi, 2 * np.pi) - np.pi, x_gps=xg,
                 y_gps=yg, heading_meas=np.mod(hm + np.pi, 2 * np.pi) - np.pi, straight=straight, line=line,
                 heave_m=heave, roll_rad=roll)


@dataclasses.dataclass(frozen=True)
class Pings:
    """Simulated pings (``P`` of them, ``N`` samples each).

    Attributes:
        bx, by, bz, yaw, pitch: ``(P,)`` beam poses from the *measured* vehicle pose.
        scan_angle: ``(P,)`` head angle (rad).
        range_m: ``(P,)`` detected range (m); ``+inf`` where nothing rose above the noise.
        true_range_m: ``(P,)`` range to the bed along the axis (m).
        profile: ``(P, N)`` float32 echo strength, sample ``i`` at ``i * spacing_m``.
        spacing_m: sample spacing (m).
        reflection_c: ``(P,)`` ``|C|`` of the bottom at the footprint (the survey's material map).
        spurious: ``(P,)`` bool, the reported range is a spurious return below the bottom.
        source_level: the calibration constant ``p`` for :func:`jaxfusion.underwater.scan.ping_confidence`.
    """

    bx: np.ndarray
    by: np.ndarray
    bz: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    scan_angle: np.ndarray
    range_m: np.ndarray
    true_range_m: np.ndarray
    profile: np.ndarray
    spacing_m: float
    reflection_c: np.ndarray
    spurious: np.ndarray
    source_level: float


def _ray_bed_range(lake: Lake, p0, d, max_range, step=0.05):
    """First range along rays ``p0 + r d`` (``(P, 3)``) where they meet the bed (inf if none)."""
    rs = np.arange(0.0, max_range + step, step)
    z = p0[:, None, 2] + rs[None, :] * d[:, None, 2]
    bed = lake.elevation(p0[:, None, 0] + rs[None, :] * d[:, None, 0], p0[:, None, 1] + rs[None, :] * d[:, None, 1])
    below = z <= bed
    hit = below.any(axis=1)
    k = np.argmax(below, axis=1)
    k0 = np.maximum(k - 1, 0)
    f0 = (z - bed)[np.arange(len(k)), k0]
    f1 = (z - bed)[np.arange(len(k)), k]
    frac = np.where(f0 - f1 > 1e-12, f0 / np.maximum(f0 - f1, 1e-12), 0.0)
    r = rs[k0] + np.clip(frac, 0, 1) * step
    return np.where(hit, r, np.inf)


def simulate_pings(lake: Lake, route: Route, scan: MechanicalScan, *, seed: int = 0,
                   spacing_m: float = 0.05, pulse_m: float = 0.06, noise: float = 0.004,
                   p_spurious: float = 0.25, p_report_spurious: float = 0.6, n_subrays: int = 9,
                   absorption_db_per_m: float = 0.2, sound_speed_error: float = 0.0) -> Pings:
    """Echo profiles and detected ranges of one ping per route sample (see the module docs).

    Spurious returns: with probability ``p_spurious`` a ping carries a weak echo 0.3-3 m below
    the bottom; with probability ``p_report_spurious`` the detector then reports it (so about
    ``p_spurious * p_report_spurious`` of the raw points lie below the bed, as in the paper's
    Table 3).  Their echo evidence is low, so their ``p_confidence`` is low.

    The route's heave and roll (:func:`lawnmower` with ``errors``) move the true transducer
    and turn the true scan; the beams the mapper gets do not know it.  ``sound_speed_error``
    (a fraction, :attr:`SurveyErrors.sound_speed`) scales every reported range and the
    profile's range axis.
    """
    rng = np.random.default_rng(seed)
    n = len(route.t)
    ang, _ = scan_angles(scan, n)
    roll = np.zeros(n) if route.roll_rad is None else np.asarray(route.roll_rad)
    heave = np.zeros(n) if route.heave_m is None else np.asarray(route.heave_m)
    # the true beam (for the echoes) and the beam as the mapper sees it (measured pose)
    tx, ty, tz, tyaw, tpitch = scan_beam_poses(route.x, route.y, route.heading, ang + roll,
                                               mount_depth_m=scan.mount_depth_m)
    tz = tz + heave
    bx, by, bz, yaw, pitch = scan_beam_poses(route.x_gps, route.y_gps, route.heading_meas, ang,
                                             mount_depth_m=scan.mount_depth_m)
    a = beam_axis(tyaw, tpitch)
    fwd = np.stack([np.cos(route.heading), np.sin(route.heading), np.zeros(n)], -1)
    p0 = np.stack([tx, ty, tz], -1)
    half = math.radians(scan.fov_deg) / 2
    n_samp = int(math.ceil(scan.max_range_m / spacing_m)) + 1
    rs = np.arange(n_samp) * spacing_m
    prof = np.zeros((n, n_samp), np.float32)
    two_way = lambda r: 10.0 ** (-2 * absorption_db_per_m * r / 10.0)  # noqa: E731
    true_r = _ray_bed_range(lake, p0, a, scan.max_range_m)
    c_axis = lake.reflection(p0[:, 0] + np.nan_to_num(true_r, posinf=0) * a[:, 0],
                             p0[:, 1] + np.nan_to_num(true_r, posinf=0) * a[:, 1])
    # p: a clean return on a perfect reflector at zero range sums to about this many units
    source_level = float(np.sqrt(2 * np.pi) * pulse_m / spacing_m * 1.0)
    for th in np.linspace(-half, half, n_subrays):
        d = np.cos(th) * a + np.sin(th) * fwd
        r = _ray_bed_range(lake, p0, d, scan.max_range_m)
        ok = np.isfinite(r)
        hx = p0[:, 0] + np.where(ok, r, 0) * d[:, 0]
        hy = p0[:, 1] + np.where(ok, r, 0) * d[:, 1]
        cref = lake.reflection(hx, hy)
        w = (1.0 - (th / half) ** 2) / n_subrays * 3.0  # beam pattern, normalised to ~1 in total
        amp = np.where(ok, cref * two_way(np.where(ok, r, 0)) * w, 0.0)
        prof += (amp[:, None] * np.exp(-0.5 * ((rs[None, :] - np.where(ok, r, 0)[:, None]) / pulse_m) ** 2)).astype(np.float32)
    speckle = rng.gamma(4.0, 0.25, prof.shape).astype(np.float32)
    prof *= speckle
    spur = rng.random(n) < p_spurious
    r_sp = np.where(np.isfinite(true_r), true_r, 0) + rng.uniform(0.3, 3.0, n)
    amp_sp = rng.uniform(0.1, 0.3, n) * np.where(np.isfinite(true_r), two_way(r_sp), 0) * c_axis
    prof += (np.where(spur, amp_sp, 0)[:, None]
             * np.exp(-0.5 * ((rs[None, :] - r_sp[:, None]) / pulse_m) ** 2)).astype(np.float32)
    prof += np.abs(rng.normal(0, noise, prof.shape)).astype(np.float32)
    blank = rs < scan.min_range_m
    pk = np.argmax(np.where(blank[None, :], 0, prof), axis=1)
    det = rs[pk]
    peak = prof[np.arange(n), pk]
    det = np.where(peak > 6 * noise, det, np.inf)
    report_sp = spur & (rng.random(n) < p_report_spurious) & np.isfinite(true_r)
    det = np.where(report_sp, r_sp + rng.normal(0, 0.02, n), det)
    if sound_speed_error:
        # the sounder converts two-way time with the wrong speed: every range (and the profile's
        # sample spacing) is off by the same factor
        det = det * (1.0 + sound_speed_error)
        spacing_m = spacing_m * (1.0 + sound_speed_error)
    det = np.where(det > scan.max_range_m, np.inf, det)
    return Pings(bx=bx, by=by, bz=bz, yaw=yaw, pitch=pitch, scan_angle=ang, range_m=det, true_range_m=true_r,
                 profile=prof, spacing_m=float(spacing_m), reflection_c=c_axis, spurious=report_sp,
                 source_level=source_level)


__all__ = ["Lake", "make_lake", "Route", "SurveyErrors", "lawnmower", "Pings", "simulate_pings", "MATERIALS"]
