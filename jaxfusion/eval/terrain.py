"""Terrain judged as Lee et al. judge it ("Development of Advanced Sonar Sensor Model for
Underwater Terrain Mapping based on Occupancy Grids", Table 4): a point set (raw sonar points,
or a grid map's occupied cells) binned in square ``(x, y)`` columns, the average over columns of
its depth standard deviation (how thick, how noisy the surface is) and the area of the columns it
covers (:func:`depth_std_and_coverage`).  NumPy on the host.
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


__all__ = ["DepthStats", "depth_std_and_coverage"]
