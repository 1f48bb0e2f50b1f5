"""NumPy reference of beam classification, the sensor models and the log-odds updates.

Written for clarity, in float64, beam by beam: the brute-force classification looks at every
cell of the grid, and :func:`integrate_numpy` at every cell of the beam's axis-aligned
bounding box (what a plain NumPy port of the algorithm would do).  Used by the tests as the
ground truth and by the benchmarks as the baseline.
"""

from __future__ import annotations

import numpy as np

HIT, NO_ECHO, TOO_CLOSE, IGNORED = 0, 1, 2, 3


def classify_readings_np(r, rmin, rmax):
    """Reading kind and effective range, as documented in ``jaxfusion.core.beams``."""
    r = np.asarray(r, np.float64)
    kind = np.full(r.shape, IGNORED, np.int32)
    eff = np.zeros(r.shape)
    with np.errstate(invalid="ignore"):
        fin = np.isfinite(r)
        inr = fin & (r >= rmin) & (r <= rmax)
        hit = inr & (r < rmax)
        noe = (np.isposinf(r)) | (inr & (r >= rmax))
    kind[hit] = HIT
    kind[noe] = NO_ECHO
    kind[np.isneginf(r)] = TOO_CLOSE
    eff = np.where(kind == HIT, np.where(fin, r, 0.0), eff)
    eff = np.where(kind == NO_ECHO, rmax, eff)
    eff = np.where(kind == TOO_CLOSE, rmin, eff)
    return kind, eff


def cell_geometry_np(cx, cy, x, y, yaw):
    """Range (m) and bearing (rad) of cell centres ``(cx, cy)`` from a sensor at ``(x, y, yaw)``."""
    dx, dy = cx - x, cy - y
    r = np.hypot(dx, dy)
    along = dx * np.cos(yaw) + dy * np.sin(yaw)
    across = dy * np.cos(yaw) - dx * np.sin(yaw)
    return r, along, across


def classes_np(inside, r, R, band, kind, max_range):
    """Class of cells inside (or not) a beam: 2 marking, 1 clearing, 0 irrelevant, and the
    range the beam clears to (m), by the reading rules of ``jaxfusion.core.beams``."""
    marks = kind in (HIT, TOO_CLOSE)
    clears = kind in (HIT, NO_ECHO)
    clear_limit = R - band if kind == HIT else (max_range if kind == NO_ECHO else 0.0)
    mark = inside & marks & (np.abs(r - R) <= band)
    clear = inside & clears & (r < clear_limit) & ~mark
    return np.where(mark, 2, np.where(clear, 1, 0)), clear_limit


def classify_cells_np(cx, cy, x, y, yaw, half_angle, R, band, kind, max_range):
    """Class of every cell (0 irrelevant, 1 clearing, 2 marking) and its (r, theta, margin).

    ``margin`` is the distance (m) of the cell centre from the nearest class boundary, so
    tests can ignore cells that float32 rounding may put on either side.
    """
    r, along, across = cell_geometry_np(cx, cy, x, y, yaw)
    theta = np.arctan2(np.abs(across), along)
    inside = theta <= half_angle
    cls, clear_limit = classes_np(inside, r, R, band, kind, max_range)
    margin = np.minimum.reduce([np.abs(r * np.sin(theta - half_angle)) + (theta > np.pi / 2) * 1e9,
                                np.abs(np.abs(r - R) - band), np.abs(r - clear_limit)])
    return cls, r, theta, margin


# ---- sensor models, written out again from their docstrings -------------------------------

def nav2_prob_np(phi, theta, R, half_angle, resolution, phi_v=1.2):
    gamma = np.where(np.abs(theta) <= half_angle, 1 - (theta / half_angle) ** 2, 0.0)
    delta = 1 - (1 + np.tanh(2 * (phi - phi_v))) / 2
    lam = delta * gamma
    dr = resolution * R
    out = np.full(np.shape(phi), 0.5)
    J = (R - phi) / dr
    c3 = phi < R + dr
    out = np.where(c3, lam * ((1 - 0.5 * J**2) - 0.5) + 0.5, out)
    c2 = phi < R - dr
    out = np.where(c2, 0.5 * lam * ((phi - (R - 2 * dr)) / dr) ** 2 + 0.5 * (1 - lam), out)
    c1 = phi < R - 2 * dr
    out = np.where(c1, 0.5 * (1 - lam), out)
    return out


def lee_prob_np(r, theta, R, half_angle, marking, confidence=1.0, eps=0.15):
    p_occ = np.clip(1 - ((r - R) / (np.sqrt(2) * eps)) ** 2, 0.5, 1.0)
    rmin = max(R - eps, 1e-3)
    p_emp = np.minimum(r**2 / (2 * rmin**2), 0.5)
    pr = np.where(marking, p_occ, p_emp)
    pth = np.clip(1 - (theta / half_angle) ** 2, 0, 1)
    return 0.5 + (pr - 0.5) * pth * confidence


def textbook_prob_np(marking, confidence=1.0, p_occ=0.7, p_free=0.35):
    return 0.5 + (np.where(marking, p_occ, p_free) - 0.5) * confidence


def forouher_prob_np(r, theta, R, marking, confidence=1.0, amp_occ=0.35, amp_free=0.3, sigma_r=0.04,
                     sigma_theta=0.2, sigma_theta_free=0.25, free_scale=0.8):
    occ = 0.5 + amp_occ * np.exp(-((r - R) ** 2) / (2 * sigma_r**2)) * np.exp(-theta**2 / (2 * sigma_theta**2))
    w = max(free_scale * R, 1e-3)
    free = 0.5 - amp_free * np.exp(-r**2 / (2 * w**2)) * np.exp(-theta**2 / (2 * sigma_theta_free**2))
    return 0.5 + (np.where(marking, occ, free) - 0.5) * confidence


def logit_np(p):
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def beam_delta_np(cx, cy, beam, model_np, band_fn, prior, resolution):
    """Log-odds increments of one beam over cells ``(cx, cy)``; returns ``(cls, delta)``.

    ``beam`` is a dict with x, y, yaw, range, min_range, max_range, fov, confidence;
    ``model_np(r, theta, R, half_angle, marking, confidence)`` gives p; ``band_fn(R)`` the band.
    """
    kind, R = classify_readings_np(np.array([beam["range"]]), beam["min_range"], beam["max_range"])
    kind, R = int(kind[0]), float(R[0])
    if kind == IGNORED:
        return np.zeros(cx.shape, np.int32), np.zeros(cx.shape)
    half = beam["fov"] / 2
    band = band_fn(R)
    cls, r, theta, _ = classify_cells_np(cx, cy, beam["x"], beam["y"], beam["yaw"], half, R, band,
                                         kind, beam["max_range"])
    p = model_np(r, theta, R, half, cls == 2, beam.get("confidence", 1.0))
    delta = np.where(cls > 0, logit_np(p) - logit_np(prior), 0.0)
    return cls, delta


def integrate_numpy(logodds, origin, resolution, beams, model_np, band_fn, *, prior=0.5,
                    clamp=(-2.0, 3.5), sequential=False, reach_margin=0.0):
    """Integrate a list of beams (dicts) into ``logodds`` (H, W), beam by beam.

    Each beam is evaluated over the cells of its cone's axis-aligned bounding box (clipped to
    the grid).  ``sequential`` clamps after every beam; otherwise increments are summed and
    clamped once at the end.
    """
    H, W = logodds.shape
    out = np.array(logodds, np.float64)
    acc = np.zeros_like(out)
    for b in beams:
        reach = b["max_range"] + reach_margin
        x0 = int(np.floor((b["x"] - reach - origin[0]) / resolution))
        x1 = int(np.floor((b["x"] + reach - origin[0]) / resolution)) + 1
        y0 = int(np.floor((b["y"] - reach - origin[1]) / resolution))
        y1 = int(np.floor((b["y"] + reach - origin[1]) / resolution)) + 1
        x0, x1, y0, y1 = max(x0, 0), min(x1, W), max(y0, 0), min(y1, H)
        if x0 >= x1 or y0 >= y1:
            continue
        ix = np.arange(x0, x1)
        iy = np.arange(y0, y1)
        cx = origin[0] + (ix[None, :] + 0.5) * resolution
        cy = origin[1] + (iy[:, None] + 0.5) * resolution
        cx, cy = np.broadcast_arrays(cx, cy)
        _, d = beam_delta_np(cx, cy, b, model_np, band_fn, prior, resolution)
        if sequential:
            out[y0:y1, x0:x1] = np.clip(out[y0:y1, x0:x1] + d, *clamp)
        else:
            acc[y0:y1, x0:x1] += d
    if not sequential:
        out = np.clip(out + acc, *clamp)
    return out
