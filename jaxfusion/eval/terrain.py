"""Terrain judged two ways, NumPy on the host.

* As Lee et al. judge it ("Development of Advanced Sonar Sensor Model for Underwater Terrain
  Mapping based on Occupancy Grids", Table 4): a point set (raw sonar points, or a grid map's
  occupied cells) binned in square ``(x, y)`` columns, the average over columns of its depth
  standard deviation (how thick, how noisy the surface is) and the area of the columns it
  covers (:func:`depth_std_and_coverage`).
* As a hydrographer judges a depth grid against the truth: each column's depth error against the
  true bed at the column's centre, measured against the total vertical uncertainty that IHO
  S-44 (6th edition, 2020) allows at that depth, ``TVU(d) = sqrt(a^2 + (b d)^2)`` at 95 %
  confidence (:data:`IHO_ORDERS`, :func:`tvu`, :func:`judge_depth_grid`).  A column complies
  with an order when its error is within that order's TVU; the standard asks that 95 % of the
  depths comply.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxfusion import _validate as V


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
    """Lee et al.'s Table 4 for a point cloud: mean per-column depth std and coverage.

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


#: IHO S-44 (6th edition) total vertical uncertainty at 95 % confidence, ``(a, b)`` of
#: ``TVU(d) = sqrt(a^2 + (b d)^2)`` (m, and a fraction of the depth), per order of survey.
IHO_ORDERS = {"exclusive": (0.15, 0.0075), "special": (0.25, 0.0075), "1a": (0.5, 0.013), "1b": (0.5, 0.013),
              "2": (1.0, 0.023)}


def tvu(depth_m, order: str = "1a") -> np.ndarray:
    """IHO S-44 total vertical uncertainty (m, 95 %) allowed at ``depth_m`` for ``order``.

    Raises:
        ValueError: for an order not in :data:`IHO_ORDERS`.
    """
    if order not in IHO_ORDERS:
        raise ValueError(f"order must be one of {sorted(IHO_ORDERS)}, got {order!r}")
    a, b = IHO_ORDERS[order]
    d = np.asarray(depth_m, np.float64)
    return np.sqrt(a * a + (b * d) ** 2)


@dataclasses.dataclass(frozen=True)
class DepthGridJudgement:
    """A depth grid against the true bed (:func:`judge_depth_grid`).  Areas in m^2, errors in m
    (grid depth minus true depth: positive is too deep).

    Attributes:
        n_columns: columns the grid holds a depth for (inside the judged area); mapped_m2 their area.
        bias_m, rms_m, p95_abs_m, max_abs_m: of the errors over those columns.
        orders: per IHO order: ``compliant_m2`` (columns within the order's TVU), ``fraction``
            (of the mapped columns), ``non_compliant_m2`` (mapped, outside TVU: the cost of
            a wide beam or a bad surface) and ``meets_order`` (fraction >= 0.95).
    """

    n_columns: int
    mapped_m2: float
    bias_m: float
    rms_m: float
    p95_abs_m: float
    max_abs_m: float
    orders: dict

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def judge_depth_grid(depth, true_depth, *, cell_m: float, mask=None,
                     orders=("special", "1a", "2")) -> DepthGridJudgement:
    """Judge a depth grid against the true depths at its column centres.

    Args:
        depth: ``(H, W)`` grid depth (m, positive down), NaN where the grid holds none.
        true_depth: ``(H, W)`` true depth at each column's centre (m), NaN outside the judged area.
        cell_m: column edge (m).
        mask: optional ``(H, W)`` bool, the columns to judge (default all).
        orders: IHO orders to report (:data:`IHO_ORDERS`).

    Raises:
        ValueError: for shapes that differ, a non-positive ``cell_m`` or an unknown order.
    """
    d = np.asarray(V.array("depth", depth, ndim=2), np.float64)
    t = np.asarray(V.array("true_depth", true_depth, shape=d.shape), np.float64)
    area = V.positive("cell_m", cell_m) ** 2
    m = np.ones(d.shape, bool) if mask is None else np.asarray(V.array("mask", mask, shape=d.shape), bool)
    for o in orders:
        tvu(0.0, o)
    ok = m & np.isfinite(d) & np.isfinite(t)
    err = d[ok] - t[ok]
    n = int(ok.sum())
    nan = float("nan")
    out = {}
    for o in orders:
        within = np.abs(err) <= tvu(t[ok], o)
        k = int(within.sum())
        frac = k / n if n else nan
        out[o] = {"compliant_m2": k * area, "fraction": frac, "non_compliant_m2": (n - k) * area,
                  "meets_order": bool(n and frac >= 0.95)}
    a = np.abs(err)
    return DepthGridJudgement(n_columns=n, mapped_m2=n * area, bias_m=float(err.mean()) if n else nan,
                              rms_m=float(np.sqrt(np.mean(err * err))) if n else nan,
                              p95_abs_m=float(np.percentile(a, 95)) if n else nan,
                              max_abs_m=float(a.max()) if n else nan, orders=out)


__all__ = ["DepthStats", "depth_std_and_coverage", "IHO_ORDERS", "tvu", "DepthGridJudgement", "judge_depth_grid"]
