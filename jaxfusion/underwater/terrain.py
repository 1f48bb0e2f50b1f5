"""Terrain from a 3D occupancy grid (Lee et al., "Development of Advanced Sonar Sensor Model for
Underwater Terrain Mapping based on Occupancy Grids").

* :func:`terrain_from_grid`: per ``(x, y)`` column the elevation of the occupied surface (the
  grid terrain).
* :func:`occupied_points`: the occupied cells' centres, the grid map as a point cloud (what the
  paper's Table 3 draws for the grid result).

How good a terrain is (the paper's Table 4) is :mod:`jaxfusion.eval.terrain`'s business.
Frames: ``x`` east, ``y`` north, ``z`` up (m); depth is ``-z``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxfusion import _validate as V
from jaxfusion.core.grid import Grid


@jax.jit
def _terrain(logodds, origin_z, res, l_thr):
    """Per column: the top occupied cell's elevation, the weighted mean elevation, observed."""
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


__all__ = ["terrain_from_grid", "occupied_points"]
