"""The gridding methods hydrographers use on raw soundings, as plain NumPy baselines for the
terrain of Lee et al.'s occupancy grid (same soundings, same grid, judged by
:func:`jaxfusion.eval.terrain.judge_depth_grid`).

* :func:`mean_grid`, :func:`median_grid`: the per-cell mean and median of the soundings that
  fall in each cell, the "raw" gridding surveyors start from.
* :func:`cube_grid`: a CUBE-style estimator after Calder and Mayer ("Automatic processing of
  high-rate, high-density multibeam echosounder data", Geochemistry, Geophysics, Geosystems 4,
  2003).  Each sounding is propagated to every grid node within ``capture_m`` of it, its
  vertical variance grown with the distance, ``s_p^2 = s_v^2 (1 + ((r + s_h) / capture_m)^2)``
  (their distance-scaled propagation with exponent 2); each node keeps up to ``max_hypotheses``
  depth hypotheses, each a one-dimensional Kalman filter (a constant depth, no process noise);
  a sounding updates the hypothesis it lies closest to in units of the innovation's standard
  deviation if that is within ``gate`` (their intervention gate), and otherwise starts a new
  one; the node's depth is the hypothesis with the most samples (their "number of samples"
  disambiguation rule).  Simplifications, against the paper: no median pre-filter queue on
  each node, no "predicted surface" or "local context" disambiguation, soundings taken in
  time order, a sounding that finds every hypothesis slot full and none within the gate is
  dropped (counted).

Soundings are ``(K, 3)`` points ``(x, y, z)`` with z up (depth ``-z``), as
:func:`jaxfusion.underwater.scan.raw_points` gives.  The work is vectorised over cells and nodes;
the CUBE update runs one pass per rank of a sounding within its node (the deepest node's count
of soundings), each pass vectorised over every node.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxfusion import _validate as V


def _cells(points, origin_xy, cell_m, shape):
    p = np.asarray(V.array("points", points, ndim=2), np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (K, 3), got {p.shape}")
    cm = V.positive("cell_m", cell_m)
    H, W = V.shape_tuple("shape", shape, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    ix = np.floor((p[:, 0] - origin_xy[0]) / cm).astype(np.int64)
    iy = np.floor((p[:, 1] - origin_xy[1]) / cm).astype(np.int64)
    ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    return iy[ok] * W + ix[ok], -p[ok, 2], (H, W)


def mean_grid(points, *, origin_xy=(0.0, 0.0), cell_m: float, shape) -> np.ndarray:
    """``(H, W)`` mean depth (m, positive down) of the soundings in each cell; NaN where none.

    Raises:
        ValueError: for points not shaped ``(K, 3)``, a non-positive ``cell_m`` or a bad shape.
    """
    flat, d, (H, W) = _cells(points, origin_xy, cell_m, shape)
    s = np.bincount(flat, weights=d, minlength=H * W)
    n = np.bincount(flat, minlength=H * W)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return out.reshape(H, W)


def median_grid(points, *, origin_xy=(0.0, 0.0), cell_m: float, shape) -> np.ndarray:
    """``(H, W)`` median depth (m) of the soundings in each cell (the mean of the two middle
    ones for an even count); NaN where none.  Raises as :func:`mean_grid`."""
    flat, d, (H, W) = _cells(points, origin_xy, cell_m, shape)
    out = np.full(H * W, np.nan)
    if len(d) == 0:
        return out.reshape(H, W)
    order = np.lexsort((d, flat))
    f, v = flat[order], d[order]
    cells, start, count = np.unique(f, return_index=True, return_counts=True)
    lo = start + (count - 1) // 2
    hi = start + count // 2
    out[cells] = 0.5 * (v[lo] + v[hi])
    return out.reshape(H, W)


@dataclasses.dataclass(frozen=True)
class CubeGrid:
    """The result of :func:`cube_grid`.

    Attributes:
        depth: ``(H, W)`` depth (m) of each node's chosen hypothesis; NaN where no sounding reached.
        uncertainty: ``(H, W)`` its standard deviation (m).
        n_hypotheses: ``(H, W)`` hypotheses the node holds; n_samples: ``(H, W)`` samples of the chosen one.
        n_dropped: contributions dropped with every hypothesis slot full.
    """

    depth: np.ndarray
    uncertainty: np.ndarray
    n_hypotheses: np.ndarray
    n_samples: np.ndarray
    n_dropped: int


def cube_grid(points, *, origin_xy=(0.0, 0.0), cell_m: float, shape, sigma_v=None, sigma_h_m: float = 0.5,
              capture_m: float | None = None, gate: float = 2.58, max_hypotheses: int = 4,
              order=None) -> CubeGrid:
    """CUBE-style depth estimation at the centres of a grid (see the module docs).

    Args:
        points: ``(K, 3)`` soundings ``(x, y, z)`` (m, z up), in time order unless ``order``.
        cell_m, shape, origin_xy: the node grid (nodes at the cell centres).
        sigma_v: ``(K,)`` or scalar vertical standard deviation of each sounding (m); default
            the IHO Order 1a TVU at its depth over 1.96 (a sounder that just meets Order 1a).
        sigma_h_m: horizontal standard deviation of a sounding's position (m).
        capture_m: radius (m) within which a sounding reaches a node; default
            ``max(2 * sigma_h_m, cell_m)``.
        gate: the intervention gate, in standard deviations of the innovation.
        max_hypotheses: hypothesis slots per node (static).
        order: optional ``(K,)`` time (or any key) the soundings are taken in.

    Raises:
        ValueError: naming the argument, for bad shapes or non-positive settings.
    """
    p = np.asarray(V.array("points", points, ndim=2), np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (K, 3), got {p.shape}")
    cm = V.positive("cell_m", cell_m)
    H, W = V.shape_tuple("shape", shape, 2)
    try:
        sh = float(sigma_h_m)
    except (TypeError, ValueError):
        sh = float("nan")
    if not (math.isfinite(sh) and sh >= 0):
        raise ValueError(f"sigma_h_m must be finite and >= 0, got {sigma_h_m!r}")
    R = max(2 * sh, cm) if capture_m is None else V.positive("capture_m", capture_m)
    g = V.positive("gate", gate)
    nh = int(max_hypotheses)
    if nh < 1:
        raise ValueError(f"max_hypotheses must be >= 1, got {max_hypotheses!r}")
    ok = np.all(np.isfinite(p), axis=1)
    key = np.arange(len(p), dtype=np.float64) if order is None else np.asarray(order, np.float64)
    if key.shape != (len(p),):
        raise ValueError(f"order must have shape ({len(p)},), got {key.shape}")
    d = -p[:, 2]
    if sigma_v is None:
        from jaxfusion.eval.terrain import tvu

        sv = tvu(d, "1a") / 1.96
    else:
        sv = np.broadcast_to(np.asarray(sigma_v, np.float64), d.shape).copy()
        if not np.all(np.isfinite(sv[ok]) & (sv[ok] > 0)):
            raise ValueError("sigma_v must be finite and > 0")
    p, d, sv, key = p[ok], d[ok], sv[ok], key[ok]
    srt = np.argsort(key, kind="stable")
    p, d, sv = p[srt], d[srt], sv[srt]
    # every (node, sounding) pair within the capture radius, from a stencil of cell offsets
    k = int(math.ceil(R / cm))
    off = np.arange(-k, k + 1)
    ox, oy = np.meshgrid(off, off)
    ox, oy = ox.ravel(), oy.ravel()
    ix = np.floor((p[:, 0] - origin_xy[0]) / cm).astype(np.int64)
    iy = np.floor((p[:, 1] - origin_xy[1]) / cm).astype(np.int64)
    nx = ix[:, None] + ox[None, :]
    ny = iy[:, None] + oy[None, :]
    cx = origin_xy[0] + (nx + 0.5) * cm
    cy = origin_xy[1] + (ny + 0.5) * cm
    r = np.hypot(cx - p[:, 0:1], cy - p[:, 1:2])
    inside = (r <= R) & (nx >= 0) & (nx < W) & (ny >= 0) & (ny < H)
    s_idx, _ = np.nonzero(inside)
    node = (ny * W + nx)[inside]
    var = (sv[s_idx] ** 2) * (1.0 + ((r[inside] + sh) / R) ** 2)
    z = d[s_idx]
    # rank of each contribution within its node, in time order
    o = np.lexsort((s_idx, node))
    node, var, z = node[o], var[o], z[o]
    n_nodes = H * W
    mean = np.zeros((n_nodes, nh))
    vh = np.full((n_nodes, nh), np.inf)
    cnt = np.zeros((n_nodes, nh), np.int64)
    dropped = 0
    if len(node):
        first = np.r_[0, np.nonzero(np.diff(node))[0] + 1]
        starts = np.repeat(first, np.diff(np.r_[first, len(node)]))
        rank = np.arange(len(node)) - starts
        for q in range(int(rank.max()) + 1):
            sel = rank == q
            nd, zq, vq = node[sel], z[sel], var[sel]
            mu, vv, cc = mean[nd], vh[nd], cnt[nd]
            used = cc > 0
            with np.errstate(invalid="ignore"):
                score = np.where(used, np.abs(zq[:, None] - mu) / np.sqrt(vv + vq[:, None]), np.inf)
            best = np.argmin(score, axis=1)
            rows = np.arange(len(nd))
            hit = score[rows, best] <= g
            # a Kalman update of the hypothesis within the gate
            b = best[hit]
            hn, hz, hv = nd[hit], zq[hit], vq[hit]
            v0 = vh[hn, b]
            gain = v0 / (v0 + hv)
            mean[hn, b] += gain * (hz - mean[hn, b])
            vh[hn, b] = (1 - gain) * v0
            cnt[hn, b] += 1
            # otherwise a new hypothesis in the first free slot, if any
            miss = ~hit
            free = ~used[miss]
            has_free = free.any(axis=1)
            slot = np.argmax(free, axis=1)
            mn = nd[miss][has_free]
            ms = slot[has_free]
            mean[mn, ms] = zq[miss][has_free]
            vh[mn, ms] = vq[miss][has_free]
            cnt[mn, ms] = 1
            dropped += int((~has_free).sum())
    chosen = np.argmax(cnt, axis=1)
    rows = np.arange(n_nodes)
    reached = cnt.max(axis=1) > 0
    depth = np.where(reached, mean[rows, chosen], np.nan)
    unc = np.where(reached, np.sqrt(vh[rows, chosen]), np.nan)
    return CubeGrid(depth=depth.reshape(H, W), uncertainty=unc.reshape(H, W),
                    n_hypotheses=(cnt > 0).sum(axis=1).reshape(H, W),
                    n_samples=cnt[rows, chosen].reshape(H, W), n_dropped=dropped)


__all__ = ["mean_grid", "median_grid", "CubeGrid", "cube_grid"]
