"""NumPy reference of the 3D pencil-beam classification and of the 3D log-odds update.

Written for clarity, in float64, beam by beam: :func:`classify_cells_3d_np` looks at every cell
it is given (the tests pass the whole grid), :func:`integrate_3d_numpy` at every cell of the
beam's axis-aligned bounding box (what a plain NumPy port of the mapper would do).  Used by the
tests as the ground truth and by ``benchmarks/bench_sonar3d.py`` as the baseline.
"""

from __future__ import annotations

import numpy as np

from jaxfusion.reference.update_numpy import (
    HIT,
    IGNORED,
    NO_ECHO,
    TOO_CLOSE,
    classes_np,
    classify_readings_np,
    logit_np,
)


def beam_frame_np(yaw, pitch):
    """Axis, across and vertical-ish unit vectors (as documented in ``jaxfusion.core.raster3d``)."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    return (np.array([cp * cy, cp * sy, sp]), np.array([-sy, cy, 0.0]),
            np.array([-sp * cy, -sp * sy, cp]))


def cell_geometry_3d_np(cx, cy, cz, x, y, z, yaw, pitch, half_h, half_v):
    """Range (m), ``a2``, ``theta`` (rad) and the along-axis component of cell centres."""
    a, h, b = beam_frame_np(yaw, pitch)
    dx, dy, dz = cx - x, cy - y, cz - z
    along = dx * a[0] + dy * a[1] + dz * a[2]
    ph = dx * h[0] + dy * h[1]
    pb = dx * b[0] + dy * b[1] + dz * b[2]
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    th = np.arctan2(np.abs(ph), along)
    tv = np.arctan2(np.abs(pb), along)
    a2 = (th / half_h) ** 2 + (tv / half_v) ** 2
    theta = np.arctan2(np.hypot(ph, pb), along)
    return r, a2, theta, along, th, tv


def classify_cells_3d_np(cx, cy, cz, x, y, z, yaw, pitch, half_h, half_v, R, band, kind, max_range):
    """Class of every cell (0 irrelevant, 1 clearing, 2 marking), with ``(r, a2, theta, margin)``.

    ``margin`` bounds the distance (m) of the centre from the nearest class boundary (the cone's
    surface measured as ``r * |angle error|``), so tests can skip cells float32 may put on
    either side.
    """
    r, a2, theta, along, th, tv = cell_geometry_3d_np(cx, cy, cz, x, y, z, yaw, pitch, half_h, half_v)
    inside = (along > 0) & (a2 <= 1.0)
    cls, clear_limit = classes_np(inside, r, R, band, kind, max_range)
    # |d a2 / d angle| <= 2 sqrt(a2) / min(half)  ->  angle distance to a2 = 1
    ang = np.abs(a2 - 1.0) / (2.0 * np.sqrt(np.maximum(a2, 1e-12)) / min(half_h, half_v) + 1e-12)
    margin = np.minimum.reduce([r * np.minimum(ang, 1.0), np.abs(np.abs(r - R) - band),
                                np.abs(r - clear_limit), np.abs(along) + (along > 0) * 1e9])
    return cls, r, a2, theta, margin


def lee_prob_3d_np(r, a2, R, marking, confidence=1.0, eps=0.15, p_min=0.05, p_max=0.95):
    """Lee et al.'s model (``LeeSonarModel``) written out again from its docstring, with ``a2``."""
    p_occ = np.clip(1 - ((r - R) / (np.sqrt(2) * eps)) ** 2, 0.5, 1.0)
    rmin = max(R - eps, 1e-3)
    p_emp = np.minimum(r**2 / (2 * rmin**2), 0.5)
    pr = np.where(marking, p_occ, p_emp)
    pang = np.clip(1 - a2, 0, 1)
    return np.clip(0.5 + (pr - 0.5) * pang * confidence, p_min, p_max)


def cone_bbox_np(bm, reach, origin, resolution):
    """Cell-index bounding box ``(lo, hi)`` (``(x, y, z)``, ``hi`` exclusive, one cell of
    margin) of a beam's cone out to ``reach`` (m): apex, edge rays and the far cap."""
    a, h, b = beam_frame_np(bm["yaw"], bm["pitch"])
    hh, hv = bm["fov"] / 2, bm["fov_v"] / 2
    phi = np.linspace(0, 2 * np.pi, 181)
    dirs = [_dir(a, h, b, hh * np.cos(p), hv * np.sin(p)) for p in phi]
    for e in np.eye(3):  # a coordinate axis inside the cone is an extreme point of the cap
        for s in (1.0, -1.0):
            d = s * e
            al = d @ a
            if al > 0 and (np.arctan2(abs(d @ h), al) / hh) ** 2 + (np.arctan2(abs(d @ b), al) / hv) ** 2 <= 1:
                dirs.append(d)
    pts = np.concatenate([np.zeros((1, 3)), reach * np.asarray(dirs)]) + np.array([bm["x"], bm["y"], bm["z"]])
    lo = np.floor((pts.min(0) - np.asarray(origin)) / resolution).astype(int) - 1
    hi = np.floor((pts.max(0) - np.asarray(origin)) / resolution).astype(int) + 2
    return list(lo), list(hi)


def _dir(a, h, b, th, tv):
    """Unit direction at bearings ``(theta_h, theta_v)`` (the projections' angles) from ``a``."""
    d = a + np.tan(th) * h + np.tan(tv) * b
    return d / np.linalg.norm(d)


def integrate_3d_numpy(logodds, origin, resolution, beams, *, eps=0.15, prior=0.5,
                       clamp=(-2.0, 3.5), sequential=False, p_min=0.05, p_max=0.95):
    """Integrate a list of beams (dicts: x, y, z, yaw, pitch, range, min_range, max_range, fov,
    fov_v, confidence) into ``logodds`` ``(D, H, W)`` with Lee et al.'s model, beam by beam.

    Each beam is evaluated over the cells of the axis-aligned bounding box of its sphere of
    radius ``max_range + eps`` (clipped to the grid).  ``sequential`` clamps after every beam;
    otherwise increments are summed and clamped once at the end.  Readings that are NaN,
    out of range, or whose pose is not finite never touch the map.
    """
    D, H, W = logodds.shape
    out = np.array(logodds, np.float64)
    acc = np.zeros_like(out)
    l0 = logit_np(prior)
    for bm in beams:
        kind, R = classify_readings_np(np.array([bm["range"]]), bm["min_range"], bm["max_range"])
        kind, R = int(kind[0]), float(R[0])
        if kind == IGNORED:
            continue
        lo, hi = cone_bbox_np(bm, bm["max_range"] + eps, origin, resolution)
        x0, y0, z0 = max(lo[0], 0), max(lo[1], 0), max(lo[2], 0)
        x1, y1, z1 = min(hi[0], W), min(hi[1], H), min(hi[2], D)
        if x0 >= x1 or y0 >= y1 or z0 >= z1:
            continue
        cx = origin[0] + (np.arange(x0, x1)[None, None, :] + 0.5) * resolution
        cy = origin[1] + (np.arange(y0, y1)[None, :, None] + 0.5) * resolution
        cz = origin[2] + (np.arange(z0, z1)[:, None, None] + 0.5) * resolution
        cls, r, a2, _, _ = classify_cells_3d_np(cx, cy, cz, bm["x"], bm["y"], bm["z"], bm["yaw"],
                                                bm["pitch"], bm["fov"] / 2, bm["fov_v"] / 2, R, eps,
                                                kind, bm["max_range"])
        p = lee_prob_3d_np(r, a2, R, cls == 2, bm.get("confidence", 1.0), eps, p_min, p_max)
        d = np.where(cls > 0, logit_np(p) - l0, 0.0)
        sl = (slice(z0, z1), slice(y0, y1), slice(x0, x1))
        if sequential:
            out[sl] = np.clip(out[sl] + d, *clamp)
        else:
            acc[sl] += d
    if not sequential:
        out = np.clip(out + acc, *clamp)
    return out


__all__ = ["beam_frame_np", "cell_geometry_3d_np", "classify_cells_3d_np", "lee_prob_3d_np",
           "integrate_3d_numpy", "HIT", "NO_ECHO", "TOO_CLOSE", "IGNORED"]
