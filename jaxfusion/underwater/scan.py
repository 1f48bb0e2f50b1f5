"""Where a mechanically scanned pencil-beam sonar points, ping by ping, and how much each ping
is worth (Lee et al., "Development of Advanced Sonar Sensor Model for Underwater Terrain Mapping
based on Occupancy Grids").

* :class:`MechanicalScan`, :func:`scan_angles`, :func:`scan_beam_poses`: the head steps
  2.4 deg at 0.013 s per degree, sweeping back and forth across track; each ping's axis is
  turned from straight down toward starboard by the scan angle.  The fan's wide opening
  (20 deg at 675 kHz, the Imagenex 881L) lies along track, the narrow one (1.8 deg) in the
  scan plane, so the beam's ``fov`` (across its yaw direction) is the 20 deg and ``fov_v`` the
  1.8 deg.
* :func:`beam_axis` and :func:`raw_points`: a beam's unit axis, and each ping's detected
  range along it (the raw sonar points of the paper's Table 3).
* :func:`ping_confidence`: ``p_confidence`` per ping from its echo profile, through
  :func:`jaxfusion.underwater.acoustics.sonar_confidence` (``I_evidence / I_acoustic`` clipped
  to [0, 1]).

Frames: ``x`` east, ``y`` north, ``z`` up (m), the water surface at ``z = 0``; depth is ``-z``.
Everything but :func:`ping_confidence` is NumPy on the host.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxfusion import _validate as V
from jaxfusion.underwater.acoustics import AbsorptionModel, material, paper_absorption, sonar_confidence


@dataclasses.dataclass(frozen=True)
class MechanicalScan:
    """A mechanically scanned pencil-beam sonar head, as the paper's Imagenex 881L at 675 kHz.

    Attributes:
        step_deg: angle between consecutive pings (deg), 2.4 in the paper.
        s_per_deg: head rotation time (s per deg), 0.013 in the paper.
        half_sector_deg: the head sweeps ``[-half, +half]`` across track (deg).
        fov_deg: opening along track (deg), the beam's ``fov``; 20 at 675 kHz.
        fov_v_deg: opening in the scan plane (deg), the beam's ``fov_v``; 1.8 at 675 kHz.
        mount_depth_m: transducer depth below the surface (m).
        max_range_m: the range the sonar is set to (m).
        min_range_m: blanking distance (m).
    """

    step_deg: float = 2.4
    s_per_deg: float = 0.013
    half_sector_deg: float = 30.0
    fov_deg: float = 20.0
    fov_v_deg: float = 1.8
    mount_depth_m: float = 0.2
    max_range_m: float = 12.0
    min_range_m: float = 0.3

    def __post_init__(self):
        for f in ("step_deg", "s_per_deg", "fov_deg", "fov_v_deg", "max_range_m"):
            V.positive(f, getattr(self, f))
        if not (0.0 <= self.half_sector_deg < 80.0):
            raise ValueError(f"half_sector_deg must lie in [0, 80), got {self.half_sector_deg!r}")
        if not (0.0 <= self.min_range_m < self.max_range_m):
            raise ValueError(f"min_range_m must lie in [0, max_range_m), got {self.min_range_m!r}")
        if not (math.isfinite(self.mount_depth_m) and self.mount_depth_m >= 0):
            raise ValueError(f"mount_depth_m must be >= 0, got {self.mount_depth_m!r}")

    @property
    def ping_interval_s(self) -> float:
        """Time between pings (s): one step of ``step_deg`` at ``s_per_deg``."""
        return self.step_deg * self.s_per_deg

    @property
    def steps_per_sweep(self) -> int:
        return max(int(math.floor(2 * self.half_sector_deg / self.step_deg)), 1)

    @property
    def max_tilt(self) -> float:
        """Largest angle of a beam axis from the vertical (rad)."""
        return math.radians(self.half_sector_deg)


def scan_angles(scan: MechanicalScan, n_pings: int, phase: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Scan angle (rad, + toward starboard) and time (s) of ``n_pings`` consecutive pings.

    The head sweeps back and forth (ping-pong) between ``-half_sector`` and ``+half_sector`` in
    steps of ``step_deg``, one ping per step, ``ping_interval_s`` apart; ``phase`` shifts the
    start along the sweep.

    Raises:
        ValueError: for a negative ``n_pings``.
    """
    if int(n_pings) != n_pings or n_pings < 0:
        raise ValueError(f"n_pings must be a non-negative int, got {n_pings!r}")
    n = scan.steps_per_sweep
    k = (np.arange(int(n_pings)) + int(phase)) % (2 * n)
    pos = np.where(k <= n, k, 2 * n - k)
    ang = np.radians(-scan.half_sector_deg + pos * scan.step_deg)
    return ang, np.arange(int(n_pings)) * scan.ping_interval_s


def scan_beam_poses(x, y, heading, scan_angle, *, mount_depth_m=0.2):
    """Beam poses of a down-looking head on a surface vehicle, turned across track.

    Args:
        x, y: ``(P,)`` vehicle positions (m).
        heading: ``(P,)`` vehicle heading (rad, counter-clockwise from +x).
        scan_angle: ``(P,)`` head angle from straight down (rad, + toward starboard).
        mount_depth_m: transducer depth below the surface (m).

    Returns:
        ``(bx, by, bz, yaw, pitch)`` NumPy float64 arrays: the beam axis is
        ``cos(s) (0, 0, -1) + sin(s) starboard`` with ``starboard = (sin psi, -cos psi, 0)``;
        its ``h`` direction (``fov``) is along track, ``b`` (``fov_v``) in the scan plane.
    """
    x, y, psi, s = (np.asarray(v, np.float64) for v in (x, y, heading, scan_angle))
    yaw = np.where(s >= 0, psi - np.pi / 2, psi + np.pi / 2)
    pitch = -(np.pi / 2 - np.abs(s))
    z = np.full(np.broadcast(x, y).shape, -float(mount_depth_m))
    return x, y, z, yaw, pitch


def beam_axis(yaw, pitch) -> np.ndarray:
    """``(..., 3)`` unit axis of beams with heading ``yaw`` and elevation ``pitch`` (rad)."""
    yaw, pitch = np.asarray(yaw, np.float64), np.asarray(pitch, np.float64)
    return np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)


def raw_points(bx, by, bz, yaw, pitch, range_m) -> np.ndarray:
    """``(P, 3)`` raw sonar points: each ping's detected range along its beam axis (m);
    rows of non-finite readings are NaN."""
    ax = beam_axis(yaw, pitch)
    r = np.asarray(range_m, np.float64)[:, None]
    p = np.stack([np.asarray(bx, np.float64), np.asarray(by, np.float64), np.asarray(bz, np.float64)], -1) + r * ax
    return np.where(np.isfinite(r), p, np.nan)


def ping_confidence(profile, range_m, *, spacing_m, bottom="Clay", frequency_hz=675e3,
                    absorption: AbsorptionModel | None = None, source_level=1.0, alpha_m=0.1,
                    beta_m=0.2, start_m=0.0):
    """Lee et al.'s ``p_confidence`` of each ping from its echo-strength profile, eq. (11)-(16).

    Args:
        profile: ``(P, N)`` echo strength (linear, arbitrary units) along range.
        range_m: ``(P,)`` detected range R (m).
        spacing_m: range between samples (m).
        bottom: a Table 2 material name, or reflection coefficients C (scalar or ``(P,)``).
        frequency_hz: 675e3 or 1000e3 for the paper's absorption (ignored with ``absorption``).
        absorption: optional :class:`jaxfusion.underwater.acoustics.AbsorptionModel`.
        source_level: the calibration constant ``p``.
        alpha_m, beta_m: evidence window before / after R (m).

    Returns:
        ``(P,)`` float32 confidence in [0, 1] (0 where the range is not usable).
    """
    c = material(bottom).c if isinstance(bottom, str) else jnp.asarray(bottom, jnp.float32)
    absorb = absorption if absorption is not None else paper_absorption(frequency_hz)
    conf, _ = sonar_confidence(jnp.asarray(profile, jnp.float32), jnp.asarray(range_m, jnp.float32),
                               spacing_m=spacing_m, reflection_c=c, absorption=absorb,
                               source_level=source_level, alpha_m=alpha_m, beta_m=beta_m, start_m=start_m)
    return conf


__all__ = ["MechanicalScan", "scan_angles", "scan_beam_poses", "beam_axis", "raw_points", "ping_confidence"]
