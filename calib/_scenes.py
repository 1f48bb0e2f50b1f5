"""Seeded calibration runs from the simulators: what a calibration fits, with known truth.

* :func:`calibration_world`: a 6 x 4 m room with diffuse walls and three boxes, so that
  every sensor sees surfaces obliquely (the opening angle shows in the readings).
* :func:`srf08_calibration_log`: a run of an 8-sensor SRF08 array through that room with a
  chosen opening angle, range noise, range scale and bias, and optional random outliers.
* :func:`office_world` and :func:`office_calibration_log`: the glass-pane robot of Forouher et al.
  (the Fig. 5 array of :func:`jaxfusion.sim.indoor.ultrasound_array`) on a loop through an
  office with the glass-pane scenarios' surfaces (painted walls specular past 60 deg, a glass
  pane past 50 deg, boxes) in another layout: the logged run with a known map that the
  inverse model of that robot is fitted to before it maps the scenarios;
  :func:`office_holdout_route` is another loop through the same office (other waypoints, the
  other way round), whose run scores a fitted model on readings it was not fitted to;
  :func:`office_grid` is the map grid over that office.
* :func:`echo_intensity_log`: peak echo intensity against range of an 881L-like pencil-beam
  sonar over bottoms of Table 2 materials (two-way absorption, reflection, log-normal speckle,
  a noise floor), built from :mod:`jaxfusion.underwater.acoustics`.

Host NumPy; equal seeds give equal logs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxfusion.core.grid import Grid, make_grid
from jaxfusion.sim import indoor as I
from jaxfusion.underwater import acoustics as A

#: an 8-sensor ring (robot frame x, y, yaw), like a Pioneer's front array
SRF08_RING_YAWS = np.radians([-90.0, -50.0, -30.0, -10.0, 10.0, 30.0, 50.0, 90.0])
SRF08_RING = np.stack([0.2 * np.cos(SRF08_RING_YAWS), 0.2 * np.sin(SRF08_RING_YAWS), SRF08_RING_YAWS], axis=-1)


def calibration_world() -> I.World:
    """A 6 x 4 m room (diffuse walls) with three boxes."""
    return I.make_world([
        I.wall("room", [(0.0, 0.0), (6.0, 0.0), (6.0, 4.0), (0.0, 4.0)], closed=True),
        I.box("box_a", (1.8, 1.0), (0.6, 0.4), yaw=0.3, z_max=1.0),
        I.box("box_b", (4.2, 2.9), (0.5, 0.5), yaw=-0.4, z_max=1.0),
        I.box("box_c", (3.2, 1.2), (0.3, 0.3), z_max=1.0),
    ])


def calibration_route() -> I.Route:
    """A loop through the calibration room (about 16 m, 60 s at 0.3 m/s with the turns)."""
    return I.make_route([(0.8, 0.7), (0.8, 3.2), (3.0, 3.3), (5.3, 3.3), (5.3, 1.6), (4.6, 0.6),
                         (2.6, 2.2), (1.0, 2.0), (0.8, 0.8)], speed=0.3, turn_rate=0.8)


def _looped(route: I.Route, duration: float) -> I.Route:
    n = max(1, int(math.ceil(duration / route.duration)))
    w = np.concatenate([route.waypoints] + [route.waypoints[1:]] * (n - 1))
    return dataclasses.replace(route, waypoints=w)


def srf08_calibration_log(*, fov: float = math.radians(35.0), range_noise: float = 0.02, scale: float = 1.0,
                          bias: float = 0.0, duration: float = 60.0, seed: int = 0,
                          outlier_fraction: float = 0.0, mounts=None, max_range: float = 3.0) -> I.SimLog:
    """Simulate an SRF08 array's run through :func:`calibration_world`.

    The simulator gives ``true + N(0, range_noise)``; the log's readings are then
    ``scale * reading + bias`` (re-clipped to ``max_range``), and ``outlier_fraction`` of the
    readings are replaced by ranges uniform on ``[min_range, max_range]``.

    Args:
        fov: full opening angle (rad).
        range_noise: Gaussian range noise (m).
        scale, bias: range scale (-) and bias (m) applied to every echo.
        duration: seconds (8 Hz per sensor: ``8 * n * duration`` readings).
        seed: seeds the run (and the outliers).
        outlier_fraction: share of readings replaced by uniform outliers, in [0, 1).
        mounts: ``(n, 3)`` robot-frame sensor mounts (default :data:`SRF08_RING`).
        max_range: sensor range (m).
    """
    if not 0.0 <= float(outlier_fraction) < 1.0:
        raise ValueError(f"outlier_fraction must lie in [0, 1), got {outlier_fraction!r}")
    us = I.ultrasound_array(SRF08_RING if mounts is None else mounts, fov=fov, range_noise=range_noise,
                            max_range=max_range)
    log = I.simulate(calibration_world(), _looped(calibration_route(), duration), us, None, duration=duration,
                     seed=seed, name="srf08_calibration")
    r = log.us_range.astype(np.float64)
    fin = np.isfinite(r)
    r = np.where(fin, scale * np.where(fin, r, 0.0) + bias, r)
    r = np.where(np.isfinite(r) & (r > us.max_range), np.inf, r)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    if outlier_fraction > 0:
        pick = rng.random(r.shape) < outlier_fraction
        r = np.where(pick, rng.uniform(us.min_range, us.max_range, r.shape), r)
    return dataclasses.replace(log, us_range=r.astype(np.float32))


def office_world() -> I.World:
    """A 6 x 4 m office: painted walls (specular past
    :data:`jaxfusion.sim.scenarios.WALL_MAX_INCIDENCE`), a 1.4 m glass pane at 34 deg
    (specular past 50 deg) and two boxes."""
    from jaxfusion.sim.scenarios import WALL_MAX_INCIDENCE
    return I.make_world([
        I.wall("room", [(0.0, 0.0), (6.0, 0.0), (6.0, 4.0), (0.0, 4.0)], closed=True,
               max_incidence=WALL_MAX_INCIDENCE),
        I.pane("glass", (1.6, 3.0), (2.8, 2.2), z_max=1.0),
        I.box("box_a", (4.3, 1.0), (0.6, 0.4), yaw=0.3, z_max=1.0),
        I.box("box_b", (1.5, 1.2), (0.5, 0.5), yaw=-0.4, z_max=1.0),
    ])


def office_grid() -> Grid:
    """The 0.03 m grid over :func:`office_world` that the inverse model is fitted on and the
    held-out run is mapped on (``(148, 214)`` cells from ``(-0.2, -0.2)``)."""
    return make_grid((-0.2, -0.2), 0.03, (148, 214))


def office_route() -> I.Route:
    """A loop through :func:`office_world` (about 63 s at 0.3 m/s with the turns)."""
    return I.make_route([(0.6, 0.5), (3.2, 0.4), (5.4, 0.5), (5.5, 2.2), (5.2, 3.5), (3.4, 3.5),
                         (3.5, 1.8), (2.7, 1.6), (0.6, 2.0), (0.6, 0.6)], speed=0.3, turn_rate=0.8)


def office_holdout_route() -> I.Route:
    """A second loop through :func:`office_world`, for scoring a model fitted on
    :func:`office_route`: other waypoints, anticlockwise where that one runs clockwise, past
    the pane's other face and between the boxes (about 77 s)."""
    return I.make_route([(5.3, 3.4), (3.8, 3.5), (3.0, 2.9), (1.2, 3.5), (0.5, 2.6), (0.5, 0.5), (2.6, 0.5),
                         (2.4, 1.7), (4.0, 1.9), (5.4, 1.6), (5.5, 0.5), (5.6, 2.6), (5.3, 3.4)],
                        speed=0.3, turn_rate=0.8)


def office_calibration_log(*, duration: float | None = None, seed: int = 11, route: I.Route | None = None) -> I.SimLog:
    """Simulate the glass-pane robot's ultrasound array (no camera) on a loop through :func:`office_world`.

    Args:
        duration: seconds (default one loop; longer runs repeat the loop).
        seed: seeds the run.
        route: the loop (default :func:`office_route`, about 63 s; :func:`office_holdout_route`
            for a held-out run).

    Raises:
        ValueError: for a route that is not a :class:`jaxfusion.sim.indoor.Route` or a
            non-positive duration.
    """
    if route is None:
        route = office_route()
    if not isinstance(route, I.Route):
        raise ValueError(f"route must be a jaxfusion.sim.indoor.Route, got {type(route).__name__}")
    if duration is None:
        duration = route.duration
    if not float(duration) > 0:
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    return I.simulate(office_world(), _looped(route, float(duration)), I.ultrasound_array(), None,
                      duration=float(duration), seed=seed, name="office_calibration")


@dataclasses.dataclass(frozen=True)
class EchoLog:
    """Peak echo intensities of pings over known bottoms.

    Attributes:
        range: ``(K,)`` float64 slant range to the bottom (m).
        intensity: ``(K,)`` float64 echo intensity (linear, the ``p`` units).
        material: ``(K,)`` int index into ``materials``.
        materials: Table 2 names of the bottoms.
        absorption_db_per_m, reflection: the true one-way absorption (dB/m) and ``|C|`` per
            material used to simulate.
        source_level: the calibration constant ``p``.
    """

    range: np.ndarray
    intensity: np.ndarray
    material: np.ndarray
    materials: tuple[str, ...]
    absorption_db_per_m: float
    reflection: tuple[float, ...]
    source_level: float


def echo_intensity_log(*, n: int = 2000, absorption_db_per_m: float = 0.2,
                       materials=("Clay", "Sandstone", "Granite"), range_m=(1.0, 10.0),
                       source_level: float = 1.0, speckle_db: float = 1.5, noise_floor: float = 1e-3,
                       seed: int = 0) -> EchoLog:
    """Simulate ``n`` pings: ``I = |C| p 10^(-2 a r / 10) * 10^(speckle / 10) + |N(0, floor)|``.

    ``C`` comes from Table 2 (:func:`jaxfusion.underwater.acoustics.material`), the two-way factor from
    :class:`jaxfusion.underwater.acoustics.ConstantAbsorption`; the speckle is log-normal with a
    standard deviation of ``speckle_db`` dB (median 1).
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 881]))
    names = tuple(materials)
    cs = tuple(abs(A.material(m).c) for m in names)
    r = rng.uniform(range_m[0], range_m[1], n)
    k = rng.integers(0, len(names), n)
    mean = np.asarray(A.acoustic_intensity(r.astype(np.float32), reflection_c=np.asarray(cs, np.float32)[k],
                                           absorption=A.ConstantAbsorption(absorption_db_per_m),
                                           source_level=source_level), np.float64)
    inten = mean * 10.0 ** (rng.normal(0.0, speckle_db, n) / 10.0) + np.abs(rng.normal(0.0, noise_floor, n))
    return EchoLog(range=r, intensity=inten, material=k.astype(np.int32), materials=names,
                   absorption_db_per_m=float(absorption_db_per_m), reflection=cs, source_level=float(source_level))


__all__ = ["SRF08_RING", "calibration_world", "calibration_route", "srf08_calibration_log", "EchoLog",
           "echo_intensity_log"]
