"""Slow NumPy reference of the depth camera's pre-processing and voxel layer, for tests
(:mod:`jaxfusion.indoor.preprocess`, :mod:`jaxfusion.indoor.voxel_layer`).

Written as the C++ it mirrors: PCL ``VoxelGrid`` (sort points by linear voxel index, average
each run), PCL ``StatisticalOutlierRemoval`` (brute-force k nearest neighbours), and the
costmap_2d ``VoxelLayer`` with ``voxel_grid::VoxelGrid::raytraceLine`` as an explicit
error-accumulator Bresenham loop, one ray and one point at a time.  The ray geometry is done
in float32 with the same operations as the kernel, so that cells agree bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION, VOXEL_FREE, VOXEL_MARKED, VOXEL_UNKNOWN


def random_cloud(seed, n=300, nan_frac=0.0):
    """Test input: ``n`` float32 camera-frame points 0.1-1.8 m ahead within +-0.6 rad of azimuth,
    ``nan_frac`` of them with a NaN / inf coordinate, and a mask with about 10% False."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.1, 1.8, n)
    az = rng.uniform(-0.6, 0.6, n)
    el = rng.uniform(-0.5, 0.4, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)
    pts = pts.astype(np.float32)
    if nan_frac:
        bad = rng.random(n) < nan_frac
        pts[bad, rng.integers(0, 3, bad.sum())] = rng.choice([np.nan, np.inf, -np.inf], bad.sum())
    mask = rng.random(n) < 0.9
    return pts, mask


def voxel_downsample_ref(points, mask, leaf_size):
    """PCL ``VoxelGrid``: returns ``(M, 3)`` float64 centroids in linear-voxel-index order; a
    cloud whose bounding box holds ``2**31 - 1`` voxels or more comes back unfiltered, as PCL
    (``Leaf size is too small for the input dataset. Integer indices would overflow``)."""
    p = np.asarray(points, np.float32)
    ok = np.asarray(mask, bool) & np.all(np.isfinite(p), axis=1)
    leaf = np.broadcast_to(np.asarray(leaf_size, np.float32), (3,))
    inv = np.float32(1.0) / leaf
    q = p[ok]
    if len(q) == 0:
        return np.zeros((0, 3))
    ijk = np.floor(q * inv[None, :]).astype(np.int64)
    mn = ijk.min(axis=0)
    dims = ijk.max(axis=0) - mn + 1
    if int(np.prod(dims)) > np.iinfo(np.int32).max:
        return q.astype(np.float64)
    rel = ijk - mn
    lin = rel[:, 0] + rel[:, 1] * dims[0] + rel[:, 2] * dims[0] * dims[1]
    order = np.argsort(lin, kind="stable")
    out = []
    i = 0
    while i < len(order):
        j = i
        while j < len(order) and lin[order[j]] == lin[order[i]]:
            j += 1
        out.append(q[order[i:j]].astype(np.float64).mean(axis=0))
        i = j
    return np.asarray(out)


def sor_ref(points, mask, mean_k, std_mul):
    """PCL ``StatisticalOutlierRemoval`` (>= 1.10) by brute force; returns ``(keep, mean_dist,
    threshold)`` with ``keep`` and ``mean_dist`` over all input points."""
    p = np.asarray(points, np.float64)
    ok = np.asarray(mask, bool) & np.all(np.isfinite(p), axis=1)
    idx = np.flatnonzero(ok)
    md = np.zeros(len(p))
    nv = len(idx)
    for i in idx:
        d = np.sqrt(np.sum((p[idx] - p[i]) ** 2, axis=1))
        d = np.sort(d)[1:]  # drop the query point itself (distance 0)
        kk = min(mean_k, nv - 1)
        md[i] = d[:kk].sum() / kk if kk > 0 else 0.0
    vals = md[idx]
    mu = vals.mean() if nv else 0.0
    sd = vals.std(ddof=1) if nv > 1 else 0.0
    thr = mu + std_mul * sd
    return ok & (md <= thr), md, thr


def bresenham_ref(x0, y0, z0, x1, y1, z1, max_length):
    """``VoxelGrid::raytraceLine`` + ``bresenham3D``: the list of visited ``(ix, iy, iz)``."""
    f = np.float32
    c0 = [int(math.floor(v)) for v in (x0, y0, z0)]
    c1 = [int(math.floor(v)) for v in (x1, y1, z1)]
    d = [b - a for a, b in zip(c0, c1)]
    ad = [abs(v) for v in d]
    sg = [1 if v > 0 else -1 for v in d]
    diff = [f(x0) - f(x1), f(y0) - f(y1), f(z0) - f(z1)]
    dist = np.sqrt(f(diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]))
    scale = f(1.0) if dist == 0 else min(f(1.0), f(max_length) / dist)
    if ad[0] >= max(ad[1], ad[2]):
        a = 0
    elif ad[1] >= ad[2]:
        a = 1
    else:
        a = 2
    b, c = [i for i in range(3) if i != a]
    da = ad[a]
    end = min(int(f(scale) * f(da)), da)
    err_b, err_c = da // 2, da // 2
    cur = list(c0)
    out = []
    for _ in range(end):
        out.append(tuple(cur))
        cur[a] += sg[a]
        err_b += ad[b]
        err_c += ad[c]
        if err_b >= da:
            cur[b] += sg[b]
            err_b -= da
        if err_c >= da:
            cur[c] += sg[c]
            err_c -= da
    out.append(tuple(cur))
    return out


def _cmin(t, x):
    return x if x < t else t


def _cmax(a, y):
    return y if a < y else a


def _pose_apply(T, p):
    T = np.asarray(T, np.float32)
    return np.stack([T[i, 0] * p[:, 0] + T[i, 1] * p[:, 1] + T[i, 2] * p[:, 2] + T[i, 3]
                     for i in range(3)], axis=-1)


def update_ref(voxels, origin_xy, resolution, cloud, mask, pose, params):
    """costmap_2d ``VoxelLayer::updateBounds`` on a NumPy ``(Z, H, W)`` voxel array.

    Returns ``(new_voxels, counts)`` with ``counts`` a dict of ``n_valid``, ``n_nonfinite``,
    ``n_marking``, ``n_clearing``.
    """
    f = np.float32
    vox = np.array(voxels, np.uint8, copy=True)
    zd, h, w = vox.shape
    cloud = np.asarray(cloud, np.float32)
    mask = np.asarray(mask, bool)
    finite = np.all(np.isfinite(cloud), axis=1)
    valid = mask & finite
    pts = _pose_apply(pose, np.where(valid[:, None], cloud, f(0.0)))
    o = np.asarray(pose, np.float32)[:3, 3]
    gx, gy = f(origin_xy[0]), f(origin_xy[1])
    r, rz, gz = f(resolution), f(params.z_resolution), f(params.origin_z)
    max_h = f(params.max_obstacle_height - 0.01)
    top = gz + f(params.z_voxels - 1e-3) * rz
    zcap = min(max_h, top)
    end_x, end_y = gx + f(w - 1e-3) * r, gy + f(h - 1e-3) * r
    cells_max = int(max(0.0, math.ceil(params.raytrace_range / resolution)))

    def in_map(x, y, z):
        if not (x >= gx and y >= gy and z >= gz):
            return None
        m = ((x - gx) / r, (y - gy) / r, (z - gz) / rz)
        if m[0] < f(w) and m[1] < f(h) and m[2] < f(zd) and all(np.isfinite(m)):
            return m
        return None

    sensor = in_map(o[0], o[1], o[2])
    cleared, marked = set(), set()
    n_clear = n_mark = 0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i in np.flatnonzero(valid):
            px, py, pz = pts[i]
            in_h = params.min_obstacle_height <= pz <= params.max_obstacle_height
            # clearing
            if sensor is not None and (in_h or params.clear_all_heights):
                ax, ay, az = px - o[0], py - o[1], pz - o[2]
                dist = np.sqrt(ax * ax + ay * ay + az * az)
                if dist > 0:
                    s = _cmax(f(0.0), _cmin(f(1.0), (dist - f(2.0) * r) / dist))
                else:
                    s = f(0.0)
                wx, wy, wz = s * ax + o[0], s * ay + o[1], s * az + o[2]
                a, b, c = wx - o[0], wy - o[1], wz - o[2]
                t = f(1.0)
                if wz > zcap:
                    t = _cmax(f(0.0), _cmin(t, (zcap - o[2]) / c))
                elif wz < gz:
                    t = _cmin(t, (gz - o[2]) / c)
                if wx < gx:
                    t = _cmin(t, (gx - o[0]) / a)
                if wy < gy:
                    t = _cmin(t, (gy - o[1]) / b)
                if wx > end_x:
                    t = _cmin(t, (end_x - o[0]) / a)
                if wy > end_y:
                    t = _cmin(t, (end_y - o[1]) / b)
                ex, ey, ez = o[0] + a * t, o[1] + b * t, o[2] + c * t
                e = [(ex - gx) / r, (ey - gy) / r, (ez - gz) / rz]
                e = [min(max(v, f(0.0)), sz - f(1e-3)) for v, sz in zip(e, (f(w), f(h), f(zd)))]
                if all(np.isfinite(e)):
                    n_clear += 1
                    cleared.update(bresenham_ref(*sensor, *e, cells_max))
            # marking
            if not in_h:
                continue
            dx, dy, dz = px - o[0], py - o[1], pz - o[2]
            if not (dx * dx + dy * dy + dz * dz < f(params.obstacle_range) ** 2):
                continue
            zm = gz if pz < gz else pz
            mx = math.floor((px - gx) / r)
            my = math.floor((py - gy) / r)
            mz = math.floor((zm - gz) / rz)
            if 0 <= mx < w and 0 <= my < h and 0 <= mz < zd:
                n_mark += 1
                marked.add((mx, my, mz))
    for (x, y, z) in cleared:
        vox[z, y, x] = VOXEL_FREE
    for (x, y, z) in marked:
        vox[z, y, x] = VOXEL_MARKED
    counts = dict(n_valid=int(valid.sum()), n_nonfinite=int((mask & ~finite).sum()),
                  n_marking=n_mark, n_clearing=n_clear)
    return vox, counts


def camera_layer_ref(voxels, mark_threshold=0, unknown_threshold=15):
    """``VoxelGrid::getVoxelColumn`` per column, never-observed columns unknown."""
    v = np.asarray(voxels)
    zd, h, w = v.shape
    out = np.empty((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            col = v[:, y, x]
            nm, nu = int(np.sum(col == VOXEL_MARKED)), int(np.sum(col == VOXEL_UNKNOWN))
            if nm > mark_threshold:
                out[y, x] = LETHAL
            elif nu > unknown_threshold or nu == zd:
                out[y, x] = NO_INFORMATION
            else:
                out[y, x] = FREE_COST
    return out
