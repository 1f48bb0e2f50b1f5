"""Underwater terrain mapping in 3D with seed 001's pencil-beam model (Lee, Kim & Tokuta).

The pipeline, one small stage each:

1. **Beam poses** of a mechanically scanned sonar (:class:`MechanicalScan`,
   :func:`scan_angles`, :func:`scan_beam_poses`): the head steps 2.4 deg at 0.013 s per degree,
   sweeping back and forth across track; each ping's axis is turned from straight down toward
   starboard by the scan angle.  The fan's wide opening (20 deg at 675 kHz, the Imagenex 881L)
   lies along track, the narrow one (1.8 deg) in the scan plane, so the beam's ``fov`` (across
   its yaw direction) is the 20 deg and ``fov_v`` the 1.8 deg.
2. **Confidence** per ping from its echo profile (:func:`ping_confidence`, through
   :func:`jaxfusion.underwater.acoustics.sonar_confidence`: ``I_evidence / I_acoustic`` clipped to [0, 1]).
3. **Log-odds update** (:func:`integrate_batched_3d`, :func:`integrate_sequential_3d`):
   rasterise into the 3D window (:mod:`jaxfusion.core.raster3d`), evaluate
   :class:`jaxfusion.LeeSonarModel` on ``(r, a2)`` with the ping's confidence, add
   ``logit(p) - logit(prior)``, clamp.  Batched sums all increments then clamps (order-free);
   sequential clamps after every ping.  Each cell changes at most once per ping.
4. **Terrain** (:func:`terrain_from_grid`): per ``(x, y)`` column the elevation of the
   occupied surface, and **metrics** as the paper's Table 4 (:func:`depth_std_and_coverage`).

Frames: ``x`` east, ``y`` north, ``z`` up (m), the water surface at ``z = 0``; depth is ``-z``.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxfusion import _validate as V
from jaxfusion.underwater.acoustics import AbsorptionModel, material, paper_absorption, sonar_confidence
from jaxfusion.core.beams import IGNORED, Beams, ReadingCounts, classify_readings, count_kinds
from jaxfusion.core.grid import Grid
from jaxfusion.core.models import LeeSonarModel, SensorModel, check_model
from jaxfusion.core.raster2d import CLEARING, MARKING, beam_limits
from jaxfusion.core.raster3d import (ALL_TILTS, ConeWindow3D, cells_3d, columns_3d, cone_segments_3d, cone_window_3d, rasterise_3d,
                        run_buffer_size_3d, runs_to_grid, scatter_runs_into, segments_needed_3d)
from jaxfusion.core.update import logit

# ---------------------------------------------------------------------------------------------
# Scanning geometry
# ---------------------------------------------------------------------------------------------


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


def ping_confidence(profile, range_m, *, spacing_m, bottom="Clay", frequency_hz=675e3,
                    absorption: AbsorptionModel | None = None, source_level=1.0, alpha_m=0.1,
                    beta_m=0.2, start_m=0.0):
    """Seed 001's ``p_confidence`` of each ping from its echo-strength profile, eq. (11)-(16).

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


# ---------------------------------------------------------------------------------------------
# The 3D log-odds update
# ---------------------------------------------------------------------------------------------


class Sonar3DConfig(eqx.Module):
    """Static settings of a 3D update.

    Attributes:
        window: the static per-beam window (:func:`jaxfusion.core.raster3d.cone_window_3d`).
        prior: prior occupancy probability; clamp_min, clamp_max: log-odds bounds.
        chunk: beams rasterised together inside the scan over a batch (memory vs overhead).
        group: kept for compatibility (a positive multiple of ``chunk``); the segmented update
            computes per-column values per chunk and segment.
        segments: the window split along the beam axis (:func:`cone_segments_3d`); each chunk
            of beams sorted by reach runs only the leading segments it reaches.
    """

    window: ConeWindow3D
    prior: float = eqx.field(static=True, default=0.5)
    clamp_min: float = eqx.field(static=True, default=-2.0)
    clamp_max: float = eqx.field(static=True, default=3.5)
    chunk: int = eqx.field(static=True, default=128)
    group: int = eqx.field(static=True, default=256)
    segments: tuple[ConeWindow3D, ...] = ()


def make_sonar_config(resolution: float, max_range: float, fov: float, fov_v: float,
                      model: SensorModel, *, prior: float = 0.5, clamp_min: float = -2.0,
                      clamp_max: float = 3.5, max_tilt: float | None = None, chunk: int = 128,
                      group: int = 256, segments: int = 12) -> Sonar3DConfig:
    """Build a :class:`Sonar3DConfig` for beams up to ``max_range`` (m) and openings ``fov``
    (across) x ``fov_v`` (vertical) (rad), with ``model``'s marking band.

    Args:
        max_tilt: largest angle (rad) of a beam axis from its dominant grid axis (see
            :func:`jaxfusion.core.raster3d.cone_window_3d`); ``None`` = any orientation.
        chunk: beams per step of the scan over a batch.
        segments: how many segments of growing cross-section the window is split into along
            the beam axis (1 = one window); more cut the cells evaluated per beam (12: 2.3x
            fewer for a full-range beam, ~5x on ranges spread over [0, max]) at the cost of
            compile time.

    Raises:
        ValueError: naming the argument, for a prior outside (0, 1), ``clamp_min >= clamp_max``,
            a prior whose log-odds lie outside the clamp, a non-positive ``chunk`` / ``group``
            or one that does not divide the other, or bad window settings.
    """
    p = V.probability("prior", prior)
    lo, hi = float(clamp_min), float(clamp_max)
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo >= hi:
        raise ValueError(f"clamp_min must be < clamp_max, got clamp_min={clamp_min} >= clamp_max={clamp_max}")
    l0 = float(np.log(p) - np.log1p(-p))
    if not lo <= l0 <= hi:
        raise ValueError(f"prior {prior} has log-odds {l0:.3f} outside the clamp [{lo}, {hi}]")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    if int(group) != group or group < chunk or group % chunk:
        raise ValueError(f"group must be a positive multiple of chunk ({chunk}), got {group!r}")
    check_model(model)
    res = V.positive("resolution", resolution)
    band = model.max_band(V.positive("max_range", max_range), res)
    win = cone_window_3d(res, max_range, fov, fov_v, band, max_tilt)
    segs = cone_segments_3d(win, segments)
    return Sonar3DConfig(window=win, prior=p, clamp_min=lo, clamp_max=hi, chunk=int(chunk), group=int(group),
                         segments=segs)


class BeamUpdates3D(eqx.Module):
    """Per-cell log-odds increments of ``B`` beams (window ``U x Wn x V``).

    Attributes:
        start: ``(B, U, Wn)`` int32 run-buffer offsets.
        flat: ``(B, U, Wn, V)`` int32 flat cell index (``D * H * W`` where not touched).
        delta: ``(B, U, Wn, V)`` float32 log-odds increment (0 where not touched).
        marking, clearing: ``(B, U, Wn, V)`` bool classes.
        kind: ``(B,)`` int32 reading kind (``IGNORED`` also for non-finite poses).
    """

    start: Int[Array, "B U Wn"]
    flat: Int[Array, "B U Wn V"]
    delta: Float[Array, "B U Wn V"]
    marking: Bool[Array, "B U Wn V"]
    clearing: Bool[Array, "B U Wn V"]
    kind: Int[Array, " B"]


def _sanitise(beams: Beams, model: SensorModel, res: float):
    """Reading kinds and ranges; beams with a non-finite pose or angle become ``IGNORED`` with a
    harmless pose, so that NaN or inf never reaches an index or the map."""
    kind, R = classify_readings(beams.range, beams.min_range, beams.max_range)
    pose = (beams.x, beams.y, beams.z, beams.yaw, beams.pitch, beams.fov, beams.fov_v, beams.confidence,
            beams.max_range)
    ok = jnp.ones(kind.shape, bool)
    for v in pose:
        ok = ok & jnp.isfinite(v)
    ok = ok & (beams.fov > 0) & (beams.fov_v > 0)
    kind = jnp.where(ok, kind, IGNORED).astype(jnp.int32)
    R = jnp.where(ok, R, 0.0)
    clean = [jnp.where(ok, v, d) for v, d in zip(pose, (0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.1, 0.0, 1.0))]
    band = model.band(R, res)
    return kind, R, band, clean


def beam_updates_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams) -> BeamUpdates3D:
    """Rasterise ``beams`` and evaluate ``model`` on all their cells (pure kernel, not jitted;
    materialises ``B`` windows: use :func:`integrate_batched_3d` for large batches)."""
    res = grid.resolution
    kind, R, band, (x, y, z, yaw, pitch, fov, fov_v, conf, rmax) = _sanitise(beams, model, res)
    l0 = logit(config.prior)

    def one(x, y, z, yaw, pitch, fh, fv, R, band, kind, rmax, conf):
        ras = rasterise_3d(config.window, grid, x, y, z, yaw, pitch, fh / 2, fv / 2, R, band, kind, rmax)
        marking = ras.cone == MARKING
        p = model.prob(ras.r, ras.a2, ras.theta, R, conf, marking, res)
        delta = jnp.where(ras.klass > 0, jnp.log(p / (1.0 - p)) - l0, 0.0)
        return ras.start, ras.flat, delta, ras.klass == MARKING, ras.klass == CLEARING

    start, flat, delta, marking, clearing = jax.vmap(one)(x, y, z, yaw, pitch, fov, fov_v, R, band, kind,
                                                          rmax, conf)
    return BeamUpdates3D(start=start, flat=flat, delta=delta, marking=marking, clearing=clearing, kind=kind)


def accumulate_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams
                  ) -> tuple[Float[Array, "D H W"], Int[Array, " B"]]:
    """Sum of all beams' log-odds increments on the grid, and the reading kinds (pure kernel).

    Beams are sorted by how far they reach (a few scalars each), padded to a multiple of
    ``config.chunk`` with ignored readings and run through a ``lax.scan`` over chunks.  The
    window is split along the beam axis into segments whose cross-section grows with range
    (``config.segments``, :func:`jaxfusion.core.raster3d.cone_segments_3d`); each chunk runs only
    the segments its farthest beam reaches (one ``lax.cond`` per segment): per segment the
    per-column values, then the cells, slice-scattered into one run buffer carried through the
    scan.  The sum does not depend on the order, so sorting changes nothing but speed.
    """
    res = grid.resolution
    win = config.window
    segs = config.segments or (win,)
    kind, R, band, (x, y, z, yaw, pitch, fov, fov_v, conf, rmax) = _sanitise(beams, model, res)
    n = kind.shape[0]
    C = max(1, min(config.chunk, n))
    n_chunks = -(-n // C)
    n_pad = n_chunks * C
    marks, clears, clear_limit = beam_limits(kind, R, rmax, band)
    reach = jnp.where(marks, R + band, jnp.where(clears, clear_limit, 0.0))
    per_beam = [x, y, z, yaw, pitch, fov / 2, fov_v / 2, R, band, kind, rmax, conf, reach]
    if len(segs) > 1:
        order = jnp.argsort(reach)
        per_beam = [v[order] for v in per_beam]
    fills = [0.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.05, 0.0, 0.0, IGNORED, 1.0, 0.0, 0.0]
    per_beam = [jnp.concatenate([v, jnp.full((n_pad - n,), f, v.dtype)]) for v, f in zip(per_beam, fills)]
    per_beam = [v.reshape(n_chunks, C) for v in per_beam]
    l0 = logit(config.prior)
    resf = jnp.float32(res)

    def segment(seg):
        def columns(x, y, z, yaw, pitch, hh, hv):
            return jax.vmap(lambda *a: columns_3d(seg, grid, *a))(x, y, z, yaw, pitch, hh, hv)

        def go(buf, m, x, y, z, yaw, pitch, hh, hv, R, band, kind, rmax, conf):
            # materialise the per-column values (a conditional's result) so that the per-cell
            # loop reads them instead of recomputing them per cell
            col = jax.lax.cond(m >= 0, columns, columns, x, y, z, yaw, pitch, hh, hv)

            def cells(col, hh, hv, R, band, kind, rmax, conf):
                r, a2, theta, cone = cells_3d(seg, resf, col, hh, hv, R, band, kind, rmax)
                p = model.prob(r, a2, theta, R, conf, cone == MARKING, res)
                return jnp.where(cone > 0, jnp.log(p / (1.0 - p)) - l0, 0.0)

            delta = jax.vmap(cells)(col, hh, hv, R, band, kind, rmax, conf)
            return scatter_runs_into(buf, seg, col.start, delta)
        return go

    def skip(buf, *args):
        return buf

    gos = [segment(sg) for sg in segs]

    def chunk_body(buf, xs):
        *args, reach, ci = xs
        # with one segment: an index that is not a constant (the chunk counter), so the
        # conditional stays and keeps the chunk's inputs materialised (inlined, XLA fuses the
        # dynamic-slices into the per-cell loop and runs several times slower)
        m = segments_needed_3d(segs, jnp.max(reach)) if len(segs) > 1 else (ci >= 0).astype(jnp.int32)
        for s, go in enumerate(gos):
            buf = jax.lax.cond(m > s, go, skip, buf, m, *args)
        return buf, None

    buf = jnp.zeros((run_buffer_size_3d(grid, win),), jnp.float32)
    buf, _ = jax.lax.scan(chunk_body, buf, (*per_beam, jnp.arange(n_chunks, dtype=jnp.int32)))
    return runs_to_grid(grid, win, buf), kind


def apply_sequential_3d(config: Sonar3DConfig, logodds: Float[Array, "D H W"], upd: BeamUpdates3D
                        ) -> Float[Array, "D H W"]:
    """Apply beams one at a time (``lax.scan``): add each beam's increments, clamp the cells it
    touched (each at most once), as a ROS layer would."""
    shape = logodds.shape
    lo, hi = config.clamp_min, config.clamp_max

    def body(m, xs):
        f, d = xs
        f, d = f.reshape(-1), d.reshape(-1)
        cur = m.at[f].get(mode="fill", fill_value=0.0, unique_indices=True)
        m = m.at[f].set(jnp.clip(cur + d, lo, hi), mode="drop", unique_indices=True)
        return m, None

    out, _ = jax.lax.scan(body, jnp.clip(logodds, lo, hi).reshape(-1), (upd.flat, upd.delta))
    return out.reshape(shape)


def _check_inputs(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams, logodds):
    if not isinstance(grid, Grid) or grid.ndim != 3:
        raise ValueError(f"grid must be a 3D Grid, got shape {getattr(grid, 'shape', None)}")
    if abs(grid.resolution - config.window.resolution) > 1e-12:
        raise ValueError(f"grid.resolution {grid.resolution} differs from the config's {config.window.resolution}")
    if not isinstance(model, SensorModel):
        raise ValueError(f"model must be a SensorModel, got {type(model).__name__}")
    lo = V.array("logodds", logodds, shape=grid.shape)
    if V.is_concrete(logodds) and np.asarray(lo).dtype != np.float32:
        raise ValueError(f"logodds must be float32, got {np.asarray(lo).dtype}")
    if not V.is_concrete(beams.max_range) or not beams.n:
        return
    win = config.window
    rmax = float(np.max(np.asarray(beams.max_range)))
    reach = rmax + model.max_band(rmax, grid.resolution)
    if reach > win.reach + 1e-6:
        raise ValueError(f"beams.max_range {rmax} plus the model's band exceeds the window's reach "
                         f"{win.reach}; build the config with a larger max_range")
    if float(np.max(np.asarray(beams.fov))) / 2 > win.max_half_h + 1e-6:
        raise ValueError(f"beams.fov {float(np.max(np.asarray(beams.fov)))} exceeds the window's max fov "
                         f"{2 * win.max_half_h}")
    if float(np.max(np.asarray(beams.fov_v))) / 2 > win.max_half_v + 1e-6:
        raise ValueError(f"beams.fov_v {float(np.max(np.asarray(beams.fov_v)))} exceeds the window's max "
                         f"fov_v {2 * win.max_half_v}")
    if win.max_tilt < ALL_TILTS - 1e-9:
        ax = np.abs(beam_axis(np.asarray(beams.yaw), np.asarray(beams.pitch)))
        tilt = np.arccos(np.clip(ax.max(-1), 0.0, 1.0))
        # 1e-4 rad of slack for float32 poses; the window is sized with 1 % of margin
        if np.any(tilt > win.max_tilt + 1e-4):
            raise ValueError(f"beams tilted {np.degrees(tilt.max()):.2f} deg from their dominant axis exceed the "
                             f"window's max_tilt {np.degrees(win.max_tilt):.2f} deg")


@eqx.filter_jit
def _integrate(config, grid, model, beams, logodds, sequential: bool):
    if sequential:
        upd = beam_updates_3d(config, grid, model, beams)
        return apply_sequential_3d(config, logodds, upd), count_kinds(upd.kind)
    acc, kind = accumulate_3d(config, grid, model, beams)
    return jnp.clip(logodds + acc, config.clamp_min, config.clamp_max), count_kinds(kind)


def integrate_batched_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams,
                         logodds: Float[Array, "D H W"]) -> tuple[Float[Array, "D H W"], ReadingCounts]:
    """Integrate ``B`` pings at once: sum their log-odds increments, then clamp.

    Args:
        config: window and clamping settings (:func:`make_sonar_config`).
        grid: the 3D grid the map lives on.
        model: the inverse sensor model (:class:`jaxfusion.LeeSonarModel` for seed 001).
        beams: ``B`` readings with 3D poses (:func:`jaxfusion.make_beams` with ``z``, ``pitch``,
            ``fov_v``); ``confidence`` carries ``p_confidence``.
        logodds: ``(D, H, W)`` float32 map.

    Returns:
        ``(new_logodds, counts)``; NaN / out-of-range readings and beams with a non-finite pose
        are counted as ignored and never touch the map.

    Raises:
        ValueError: for a map of the wrong shape or dtype, a grid whose resolution differs from
            the config's, or beams that reach, open or tilt past the config's window.
    """
    _check_inputs(config, grid, model, beams, logodds)
    return _integrate(config, grid, model, beams, logodds, False)


@eqx.filter_jit
def _integrate_batches(config, grid, model, beams, logodds, batch: int):
    n = beams.n
    k = -(-n // batch)
    pad = k * batch - n

    def split(v, fill):
        v = jnp.concatenate([v, jnp.full((pad,), fill, v.dtype)]) if pad else v
        return v.reshape(k, batch)

    # padding readings are NaN with a zero opening: IGNORED, they touch no cell
    fills = {"range": jnp.nan}
    stacked = Beams(**{f: split(getattr(beams, f), fills.get(f, 0.0)) for f in beams.__dataclass_fields__})
    lo, hi = config.clamp_min, config.clamp_max

    def body(L, b):
        acc, kind = accumulate_3d(config, grid, model, b)
        return jnp.clip(L + acc, lo, hi), count_kinds(kind)

    out, counts = jax.lax.scan(body, logodds, stacked)
    total = jax.tree_util.tree_map(lambda c: jnp.sum(c, axis=0), counts)
    return out, ReadingCounts(total.hit, total.no_echo, total.too_close, total.ignored - pad)


def integrate_batches_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams,
                         logodds: Float[Array, "D H W"], *, batch: int = 2048
                         ) -> tuple[Float[Array, "D H W"], ReadingCounts]:
    """Integrate ``B`` pings as consecutive batches of ``batch`` in one call (a ``lax.scan``).

    The result equals calling :func:`integrate_batched_3d` on ``beams[0:batch]``,
    ``beams[batch:2 * batch]``, ... in turn (each batch's increments summed, then clamped), but
    the scratch memory of the update (a run buffer of three grid layouts) is allocated once
    per call instead of once per batch: for a 200 x 200 x 100 grid that buffer is 53 MB, which
    the C allocator maps fresh, and the kernel then zero-fills 13,000 new pages on every call.
    Use it for a survey's pings when no host work is needed between batches.

    Args:
        config, grid, model, logodds: as :func:`integrate_batched_3d`.
        beams: ``B`` readings in time order; the last batch may be shorter.
        batch: pings summed before each clamp (a positive int).

    Returns:
        ``(new_logodds, counts)`` as :func:`integrate_batched_3d`, counts over all ``B``.

    Raises:
        ValueError: as :func:`integrate_batched_3d`, and for a ``batch`` that is not a positive
            int.
    """
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    _check_inputs(config, grid, model, beams, logodds)
    if not beams.n:
        return jnp.clip(jnp.asarray(logodds), config.clamp_min, config.clamp_max), ReadingCounts.zeros()
    return _integrate_batches(config, grid, model, beams, logodds, int(min(batch, beams.n)))


def integrate_sequential_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams,
                            logodds: Float[Array, "D H W"]) -> tuple[Float[Array, "D H W"], ReadingCounts]:
    """Integrate pings one by one (``lax.scan``), clamping after each.  Same arguments,
    returns and errors as :func:`integrate_batched_3d`."""
    _check_inputs(config, grid, model, beams, logodds)
    return _integrate(config, grid, model, beams, logodds, True)


# ---------------------------------------------------------------------------------------------
# Terrain and Table 4 metrics
# ---------------------------------------------------------------------------------------------


@jax.jit
def _terrain(logodds, origin_z, res, l_thr, weighted: bool = False):
    D = logodds.shape[0]
    occ = logodds > l_thr
    z = origin_z + (jnp.arange(D, dtype=jnp.float32) + 0.5) * res
    any_occ = jnp.any(occ, axis=0)
    top = D - 1 - jnp.argmax(occ[::-1], axis=0)
    z_top = z[top]
    w = jnp.where(occ, jax.nn.sigmoid(logodds) - jax.nn.sigmoid(l_thr), 0.0)
    wsum = jnp.sum(w, axis=0)
    z_w = jnp.sum(w * z[:, None, None], axis=0) / jnp.where(wsum > 0, wsum, 1.0)
    return jnp.where(any_occ, z_top, jnp.nan), jnp.where(any_occ, z_w, jnp.nan), any_occ


def terrain_from_grid(grid: Grid, logodds, *, threshold: float = 0.5, method: str = "top"
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Elevation (m, z up) of the occupied surface in every ``(x, y)`` column of a 3D map.

    Args:
        grid: the 3D grid; logodds: its ``(D, H, W)`` map.
        threshold: occupancy probability a cell must exceed to count as occupied.
        method: ``"top"``: the centre of the shallowest (highest) occupied cell, the surface
            a sounding would hit first; ``"weighted"``: the mean elevation of the column's
            occupied cells weighted by ``p - threshold`` (smoother, biased toward thick
            spurious layers).

    Returns:
        ``(elevation, observed)``: ``(H, W)`` float32 with NaN where the column holds no
        occupied cell, and the bool mask of columns that do.  Depth is ``-elevation``.

    Raises:
        ValueError: for a 2D grid, a map of the wrong shape, a threshold outside (0, 1) or an
            unknown method.
    """
    if grid.ndim != 3:
        raise ValueError(f"grid must be 3D, got shape {grid.shape}")
    V.array("logodds", logodds, shape=grid.shape)
    thr = V.probability("threshold", threshold)
    if method not in ("top", "weighted"):
        raise ValueError(f"method must be 'top' or 'weighted', got {method!r}")
    l_thr = jnp.float32(math.log(thr / (1 - thr)))
    top, wz, obs = _terrain(jnp.asarray(logodds, jnp.float32), grid.origin[2], jnp.float32(grid.resolution), l_thr)
    out = top if method == "top" else wz
    return np.asarray(out), np.asarray(obs)


def occupied_points(grid: Grid, logodds, *, threshold: float = 0.5) -> np.ndarray:
    """``(K, 3)`` centres (m) of the cells whose occupancy exceeds ``threshold``: the grid map
    as a point cloud (what the paper's Table 3 draws for the grid result)."""
    thr = V.probability("threshold", threshold)
    V.array("logodds", logodds, shape=grid.shape)
    occ = np.asarray(logodds) > math.log(thr / (1 - thr))
    iz, iy, ix = np.nonzero(occ)
    o = np.asarray(grid.origin, np.float64)
    r = grid.resolution
    return np.stack([o[0] + (ix + 0.5) * r, o[1] + (iy + 0.5) * r, o[2] + (iz + 0.5) * r], -1)


@dataclasses.dataclass(frozen=True)
class DepthStats:
    """Table 4 metrics of a point set binned in ``(x, y)`` columns.

    Attributes:
        std_mean_m: the average over columns holding at least two points of the standard
            deviation (population, ``ddof=0``) of the points' depths (m).
        coverage_m2: the number of columns holding at least one point times the column area.
        n_columns: columns with at least one point; n_std_columns: with at least two.
        n_points: points binned (finite and inside the extent).
    """

    std_mean_m: float
    coverage_m2: float
    n_columns: int
    n_std_columns: int
    n_points: int


def depth_std_and_coverage(points, *, column_m: float, origin_xy=(0.0, 0.0), extent_xy=None) -> DepthStats:
    """Table 4 of seed 001 for a point cloud: mean per-column depth std and coverage.

    Args:
        points: ``(K, 3)`` points ``(x, y, z)`` (m); depth is ``-z`` (std is the same).
        column_m: edge of the square ``(x, y)`` columns (m).
        origin_xy: corner of column ``(0, 0)`` (m).
        extent_xy: optional ``(width, height)`` (m); points outside are dropped.

    Raises:
        ValueError: for points not shaped ``(K, 3)`` or a non-positive ``column_m``.
    """
    p = V.array("points", points, ndim=2)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (K, 3), got {p.shape}")
    cm = V.positive("column_m", column_m)
    p = np.asarray(p, np.float64)
    p = p[np.all(np.isfinite(p), axis=1)]
    ij = np.floor((p[:, :2] - np.asarray(origin_xy, np.float64)) / cm).astype(np.int64)
    keep = np.all(ij >= 0, axis=1)
    if extent_xy is not None:
        nx, ny = int(round(extent_xy[0] / cm)), int(round(extent_xy[1] / cm))
        keep &= (ij[:, 0] < nx) & (ij[:, 1] < ny)
    p, ij = p[keep], ij[keep]
    if len(p) == 0:
        return DepthStats(float("nan"), 0.0, 0, 0, 0)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    z = p[:, 2]
    s1 = np.bincount(inv, weights=z)
    s2 = np.bincount(inv, weights=z * z)
    mean = s1 / cnt
    var = np.maximum(s2 / cnt - mean * mean, 0.0)
    many = cnt >= 2
    std = float(np.mean(np.sqrt(var[many]))) if many.any() else float("nan")
    return DepthStats(std_mean_m=std, coverage_m2=float(len(cnt) * cm * cm), n_columns=int(len(cnt)),
                      n_std_columns=int(many.sum()), n_points=int(len(p)))


def raw_points(bx, by, bz, yaw, pitch, range_m) -> np.ndarray:
    """``(P, 3)`` raw sonar points: each ping's detected range along its beam axis (m);
    rows of non-finite readings are NaN."""
    ax = beam_axis(yaw, pitch)
    r = np.asarray(range_m, np.float64)[:, None]
    p = np.stack([np.asarray(bx, np.float64), np.asarray(by, np.float64), np.asarray(bz, np.float64)], -1) + r * ax
    return np.where(np.isfinite(r), p, np.nan)


def default_lee_model(eps: float = 0.15) -> LeeSonarModel:
    """Seed 001's model with a band of ``eps`` (m)."""
    return LeeSonarModel(eps=eps)


__all__ = ["MechanicalScan", "scan_angles", "scan_beam_poses", "beam_axis", "ping_confidence",
           "Sonar3DConfig", "make_sonar_config", "BeamUpdates3D", "beam_updates_3d", "accumulate_3d",
           "apply_sequential_3d", "integrate_batched_3d", "integrate_batches_3d", "integrate_sequential_3d",
           "terrain_from_grid",
           "occupied_points", "DepthStats", "depth_std_and_coverage", "raw_points", "default_lee_model"]
