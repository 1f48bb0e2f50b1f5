"""From time-stamped logs to the fixed-shape, time-stacked :class:`Observation` of :func:`run`.

Readings are grouped into steps of ``dt`` seconds (host-side NumPy, outside ``jit``):

* every ultrasound reading in ``[t0 + k dt, t0 + (k + 1) dt)`` goes to step ``k``, padded with
  NaN ranges (ignored, and counted as such) to ``max_beams``;
* a step holds at most one camera frame: a bin with ``n > 1`` frames becomes ``n`` steps in a row,
  the readings going to the first of them;
* the robot pose of a step is the last pose sample at or before the step's end (the first
  sample before any), and is what the rolling window centres on.

A bin with more readings than ``max_beams`` is an error, not a silent drop: pass a larger
``max_beams`` or a smaller ``dt``.  Frames are padded or cut to ``max_points``; points cut are
counted in :class:`TimelineInfo`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxfusion.core.beams import Beams
from jaxfusion.frames import as_pose_matrix
from jaxfusion.indoor import defaults as D
from jaxfusion.indoor.fusion import Observation
from jaxfusion.indoor.preprocess import frame_ordinals, keep_frame


@dataclasses.dataclass(frozen=True)
class TimelineInfo:
    """What :func:`build_timeline` made.

    Attributes:
        step_time: ``(T,)`` end time (s) of each step.
        n_steps, max_beams, max_points: the static sizes.
        n_readings, n_frames: how many went in.
        points_cut: camera points beyond ``max_points`` (dropped, counted).
        max_frames_per_bin: the most camera frames that fell into one ``dt`` bin (each becomes
            a step of its own).
        readings_per_step: ``(T,)`` int32, the ultrasound readings that went into each step
            (the rest of its ``max_beams`` slots is padding, NaN ranges that are not readings).
    """

    step_time: np.ndarray
    n_steps: int
    max_beams: int
    max_points: int
    n_readings: int
    n_frames: int
    points_cut: int
    max_frames_per_bin: int = 0
    readings_per_step: np.ndarray | None = None


def _per(name, v, n, dtype=np.float32):
    a = np.asarray(v, dtype)
    if a.ndim == 0:
        a = np.full(n, a, dtype)
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {a.shape}")
    return a


def build_timeline(*, dt: float, pose_time, pose, us_time, us_pose, us_range, us_min_range, us_max_range,
                   us_fov, us_confidence=None, us_sensor=None, cam_time=None, cam_points=None, cam_mask=None, cam_pose=None,
                   t0: float | None = None, t1: float | None = None, n_bins: int | None = None,
                   max_beams: int | None = None, max_points: int | None = None) -> tuple[Observation, TimelineInfo]:
    """Bin a log into ``T`` steps of ``dt`` seconds (see the module docs).

    Args:
        dt: step length (s), > 0.
        pose_time, pose: ``(P,)`` times (s) and ``(P, 3)`` robot poses ``(x, y, yaw)``.
        us_time, us_pose, us_range: ``(K,)`` times (s), ``(K, 3)`` sensor poses in the map
            frame and ``(K,)`` readings (m).
        us_min_range, us_max_range, us_fov: scalars or ``(K,)`` (m, m, rad).
        us_confidence: optional ``(K,)`` weights in [0, 1].
        us_sensor: optional ``(K,)`` int index of each reading's model in a per-sensor model
            (``Observation.sensor``; padding beams get 0); None: no sensor index.
        cam_time, cam_points, cam_mask, cam_pose: optional ``(F,)``, ``(F, N, 3)`` camera-frame
            points, ``(F, N)`` bool and ``(F, 5)`` or ``(F, 4, 4)`` camera poses.
        t0, t1: time span (s); default the span of the data.  Pass times relative to a log's
            start, not Unix-epoch stamps: doubles near 1.7e9 s are 2.4e-7 s apart.
        n_bins: the number of ``dt`` bins from ``t0`` (a replay chunk's fixed count); default
            enough bins to reach ``t1``.  Data past the last bin goes into it.
        max_beams, max_points: static sizes; default the largest bin / frame.

    Raises:
        ValueError: naming the argument, for a non-positive ``dt``, mismatched lengths, times
            that go backwards, or a bin holding more readings than ``max_beams``.
    """
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt must be > 0, got {dt!r}")
    pt = np.asarray(pose_time, np.float64)
    ps = np.asarray(pose, np.float32)
    if ps.shape != (len(pt), 3):
        raise ValueError(f"pose must have shape ({len(pt)}, 3), got {ps.shape}")
    if len(pt) == 0:
        raise ValueError("pose_time must hold at least one pose")
    ut = np.asarray(us_time, np.float64)
    K = len(ut)
    up = np.asarray(us_pose, np.float32).reshape(K, 3) if K else np.zeros((0, 3), np.float32)
    ur = _per("us_range", us_range, K)
    for name, t in (("pose_time", pt), ("us_time", ut)):
        if len(t) > 1 and np.any(np.diff(t) < 0):
            i = int(np.argmax(np.diff(t) < 0)) + 1
            raise ValueError(f"{name} goes backwards at index {i}: {t[i - 1]} -> {t[i]}")
    has_cam = cam_time is not None and len(cam_time) > 0
    ct = np.asarray(cam_time if has_cam else [], np.float64)
    if has_cam and len(ct) > 1 and np.any(np.diff(ct) < 0):
        i = int(np.argmax(np.diff(ct) < 0)) + 1
        raise ValueError(f"cam_time goes backwards at index {i}: {ct[i - 1]} -> {ct[i]}")
    starts = [a[0] for a in (pt, ut, ct) if len(a)]
    ends = [a[-1] for a in (pt, ut, ct) if len(a)]
    t0 = float(min(starts)) if t0 is None else float(t0)
    t1 = float(max(ends)) if t1 is None else float(t1)
    if n_bins is None:
        n_bins = max(1, int(np.floor((t1 - t0) / dt)) + 1)
    elif not (isinstance(n_bins, (int, np.integer)) and n_bins >= 1):
        raise ValueError(f"n_bins must be an int >= 1, got {n_bins!r}")
    n_bins = int(n_bins)

    ub = np.clip(np.floor((ut - t0) / dt).astype(np.int64), 0, n_bins - 1) if K else np.zeros(0, np.int64)
    keep_us = (ut >= t0) & (ut <= t1 + 1e-9) if K else np.zeros(0, bool)
    cb = np.clip(np.floor((ct - t0) / dt).astype(np.int64), 0, n_bins - 1) if has_cam else np.zeros(0, np.int64)
    keep_cam = (ct >= t0) & (ct <= t1 + 1e-9) if has_cam else np.zeros(0, bool)
    frames_per_bin = np.bincount(cb[keep_cam], minlength=n_bins)
    steps_per_bin = np.maximum(frames_per_bin, 1)
    offset = np.concatenate([[0], np.cumsum(steps_per_bin)[:-1]])
    T = int(steps_per_bin.sum())

    # ultrasound: rank within the bin
    counts = np.bincount(ub[keep_us], minlength=n_bins)
    mb = int(max(1, counts.max() if K else 1)) if max_beams is None else int(max_beams)
    if K and counts.max() > mb:
        b = int(np.argmax(counts))
        raise ValueError(f"max_beams={mb} is too small: step {b} (t={t0 + b * dt:.3f} s) holds {counts.max()} readings")
    idx = np.nonzero(keep_us)[0]
    bins = ub[idx]
    order = np.argsort(bins, kind="stable")
    idx, bins = idx[order], bins[order]
    first_of_bin = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(idx)) - first_of_bin[bins]
    step_of = offset[bins]
    nan = np.float32(np.nan)
    br = np.full((T, mb), nan, np.float32)
    bx, by, byaw = (np.zeros((T, mb), np.float32) for _ in range(3))
    rmin = np.full((T, mb), 0.0, np.float32)
    rmax = np.full((T, mb), 1.0, np.float32)
    fov = np.full((T, mb), 0.5, np.float32)
    conf = np.ones((T, mb), np.float32)
    lo, hi, fv = _per("us_min_range", us_min_range, K), _per("us_max_range", us_max_range, K), _per("us_fov", us_fov, K)
    cf = _per("us_confidence", 1.0 if us_confidence is None else us_confidence, K)
    br[step_of, rank] = ur[idx]
    bx[step_of, rank], by[step_of, rank], byaw[step_of, rank] = up[idx, 0], up[idx, 1], up[idx, 2]
    rmin[step_of, rank], rmax[step_of, rank], fov[step_of, rank] = lo[idx], hi[idx], fv[idx]
    conf[step_of, rank] = cf[idx]
    sens = None
    if us_sensor is not None:
        sens = np.zeros((T, mb), np.int32)
        sens[step_of, rank] = np.asarray(us_sensor, np.int32).reshape(K)[idx]
    if K:
        fill_max = float(np.max(hi))
        rmax[np.isnan(br)] = fill_max
        fov[np.isnan(br)] = float(np.max(fv))
    z = np.zeros((T, mb), np.float32)
    beams = Beams(x=jnp.asarray(bx), y=jnp.asarray(by), yaw=jnp.asarray(byaw), range=jnp.asarray(br),
                  min_range=jnp.asarray(rmin), max_range=jnp.asarray(rmax), fov=jnp.asarray(fov),
                  confidence=jnp.asarray(conf), z=jnp.asarray(z), pitch=jnp.asarray(z), fov_v=jnp.asarray(z))

    # camera: one frame per step
    points_cut = 0
    if has_cam:
        P = np.asarray(cam_points, np.float32)
        M = np.asarray(cam_mask, bool)
        N = P.shape[1] if max_points is None else int(max_points)
        cidx = np.nonzero(keep_cam)[0]
        cbin = cb[cidx]
        o2 = np.argsort(cbin, kind="stable")
        cidx, cbin = cidx[o2], cbin[o2]
        first_c = np.concatenate([[0], np.cumsum(frames_per_bin)[:-1]])
        crank = np.arange(len(cidx)) - first_c[cbin]
        cstep = offset[cbin] + crank
        cloud = np.zeros((T, N, 3), np.float32)
        cmask = np.zeros((T, N), bool)
        n_copy = min(N, P.shape[1])
        cloud[cstep, :n_copy] = P[cidx, :n_copy]
        cmask[cstep, :n_copy] = M[cidx, :n_copy]
        if P.shape[1] > N:
            points_cut = int(M[cidx, N:].sum())
        poses = np.asarray(cam_pose, np.float64)
        mats = np.stack([np.asarray(as_pose_matrix(p)) for p in poses]) if poses.shape[1:] != (4, 4) else poses
        cpose = np.tile(np.eye(4, dtype=np.float32), (T, 1, 1))
        cpose[cstep] = mats[cidx]
        has = np.zeros(T, bool)
        has[cstep] = True
    else:
        N = 1 if max_points is None else int(max_points)
        cloud = np.zeros((T, N, 3), np.float32)
        cmask = np.zeros((T, N), bool)
        cpose = np.tile(np.eye(4, dtype=np.float32), (T, 1, 1))
        has = np.zeros(T, bool)

    # robot pose at each step's end time (sub-steps of a bin share it)
    bin_end = t0 + (np.arange(n_bins) + 1) * dt
    step_bin = np.repeat(np.arange(n_bins), steps_per_bin)
    step_time = bin_end[step_bin]
    pi = np.clip(np.searchsorted(pt, step_time, side="right") - 1, 0, len(pt) - 1)
    robot = ps[pi]
    obs = Observation(robot=jnp.asarray(robot), beams=beams, cloud=jnp.asarray(cloud), cloud_mask=jnp.asarray(cmask),
                      camera_pose=jnp.asarray(cpose, jnp.float32), has_frame=jnp.asarray(has),
                      sensor=None if sens is None else jnp.asarray(sens))
    info = TimelineInfo(step_time=step_time, n_steps=T, max_beams=mb, max_points=N, n_readings=int(keep_us.sum()),
                        n_frames=int(keep_cam.sum()), points_cut=points_cut,
                        max_frames_per_bin=int(frames_per_bin.max()) if has_cam else 0,
                        readings_per_step=np.bincount(step_of, minlength=T).astype(np.int32))
    return obs, info


def observations_from_simlog(log, *, dt: float = 0.1, true_poses: bool = False, use_camera: bool = True,
                             max_beams: int | None = None, max_points: int | None = None,
                             frame_every: int = D.FRAME_EVERY):
    """:func:`build_timeline` for a :class:`jaxfusion.sim.indoor.SimLog`.

    ``frame_every`` is Fig. 6's temporal down-sampling: of each camera's logged frames only
    ``0, k, 2k, ...`` are kept (:func:`jaxfusion.indoor.preprocess.keep_frame` on the
    camera's frame number; 1 keeps them all, see :mod:`jaxfusion.indoor.defaults`).
    """
    us = log.ultrasound
    cam_kw = {}
    if use_camera and log.camera is not None and len(log.cam_time):
        sel = np.asarray(keep_frame(frame_ordinals(log.cam_camera), frame_every))
        sel = slice(None) if sel.all() else sel
        pose = log.cam_pose_true if true_poses else log.cam_pose
        cam_kw = dict(cam_time=log.cam_time[sel], cam_points=log.cam_points[sel], cam_mask=log.cam_mask[sel],
                      cam_pose=pose[sel])
    return build_timeline(dt=dt, pose_time=log.pose_time, pose=log.pose_true if true_poses else log.pose,
                          us_time=log.us_time, us_pose=log.us_pose_true if true_poses else log.us_pose,
                          us_range=log.us_range, us_min_range=us.min_range, us_max_range=us.max_range,
                          us_fov=us.fov, t0=0.0, t1=log.duration, max_beams=max_beams, max_points=max_points,
                          **cam_kw)


__all__ = ["TimelineInfo", "build_timeline", "observations_from_simlog"]
