"""Point-cloud pre-processing of the depth camera (Forouher et al., Fig. 6, steps 1-3).

The pre-processing of Fig. 6 of Forouher et al., "Sensor Fusion of Depth Camera and Ultrasound
Data for Obstacle Detection and Robot Navigation", as pure JAX stages with static maximum
point counts:

1. temporal down-sampling, keep every ``k``-th frame (:func:`keep_frame`);
2. spatial down-sampling with a voxel grid, one centroid per occupied voxel, as PCL
   ``VoxelGrid`` (:func:`voxel_downsample`);
3. statistical outlier removal exactly as PCL ``StatisticalOutlierRemoval``
   (:func:`statistical_outlier_removal`).

The pipeline runs them in that order (:class:`PreprocessParams`, built by
:func:`preprocess_params`, each stage switchable, the defaults in
:mod:`jaxfusion.indoor.defaults`): step 1 on the host where a log's frames become steps
(:func:`jaxfusion.observations_from_simlog`, :class:`jaxfusion.FileLogSource`), steps 2 and 3
inside :func:`jaxfusion.step` (:func:`preprocess_kernel`) before the voxel layer.

Step 4, the 3D voxel layer and its 2D camera layer, is :mod:`jaxfusion.indoor.voxel_layer`.
Points are in the camera (body) frame: metres, ``x`` forward (along the optical axis), ``y``
left, ``z`` up (:mod:`jaxfusion.frames`); :func:`depth_to_points` converts an *optical*-frame
depth image (``z`` forward, ``x`` right, ``y`` down) into it.

Jit convention: each stage ``f`` is a pure, un-jitted kernel ``f_kernel`` (for use inside a
caller's ``jit``, ``vmap`` or ``scan``) and a public ``f`` that checks its arguments on the
host (a ``ValueError`` naming the argument) and then calls a module-level ``jax.jit`` of the
kernel.  :func:`keep_frame` is a one-line pure function and is not jitted.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from jaxfusion import _validate as V
from jaxfusion.indoor import defaults as D

_BIG = 2.0**30  # coordinates are clipped to +-2**30 before flooring to int32


def depth_to_points_kernel(depth, fx, fy, cx, cy, stride: int):
    """Pure kernel of :func:`depth_to_points` (``stride`` static)."""
    d = depth[::stride, ::stride].astype(jnp.float32)
    h, w = d.shape
    v = (jnp.arange(h, dtype=jnp.float32) * stride)[:, None]
    u = (jnp.arange(w, dtype=jnp.float32) * stride)[None, :]
    x_opt = (jnp.broadcast_to(u, (h, w)) - cx) * d / fx
    y_opt = (jnp.broadcast_to(v, (h, w)) - cy) * d / fy
    pts = jnp.stack([d, -x_opt, -y_opt], axis=-1).reshape(h * w, 3)  # camera: x fwd, y left, z up
    mask = ~(d <= 0.0)  # 0 (or negative) means "no return"; NaN/inf pass and are counted later
    return pts, mask.reshape(h * w)


_depth_to_points_jit = jax.jit(depth_to_points_kernel, static_argnums=(5,))


def depth_to_points(depth, fx, fy, cx, cy, stride: int = 1) -> tuple[Float[Array, "N 3"], Bool[Array, " N"]]:
    """Convert an optical-frame depth image to camera-frame points (x forward, y left, z up).

    A pixel ``(u, v)`` (column, row) with depth ``d`` (m, along the optical ``z`` axis) is the
    optical point ``((u - cx) d / fx, (v - cy) d / fy, d)``, i.e. camera point
    ``(d, -(u - cx) d / fx, -(v - cy) d / fy)``.

    Args:
        depth: ``(rows, cols)`` depth in metres; 0 or negative means no return.
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels.
        stride: static pixel step (1 keeps every pixel; 2 every other row and column).

    Returns:
        ``(points, mask)``: ``(N, 3)`` float32 with ``N = ceil(rows / stride) * ceil(cols /
        stride)`` in row-major pixel order, and ``(N,)`` bool, False where the depth is
        <= 0.  NaN or inf depths keep ``mask`` True and become non-finite points, which
        :func:`update` drops and counts.

    Raises:
        ValueError: naming the argument, for a depth that is not 2D, a non-positive focal
            length, a non-finite principal point or a stride < 1.
    """
    V.array("depth", depth, ndim=2)
    fxv, fyv = V.positive("fx", fx), V.positive("fy", fy)
    for name, v in (("cx", cx), ("cy", cy)):
        try:
            ok = math.isfinite(float(v))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    if isinstance(stride, bool) or int(stride) != stride or int(stride) < 1:
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    return _depth_to_points_jit(jnp.asarray(depth), jnp.float32(fxv), jnp.float32(fyv),
                                jnp.float32(float(cx)), jnp.float32(float(cy)), int(stride))


# ----------------------------------------------------------------------------------------------
# temporal and spatial down-sampling


def keep_frame(frame_index, every_k: int) -> Bool[Array, "..."]:
    """Temporal down-sampling: True for frames ``0, k, 2k, ...`` (pure, works on arrays).

    Args:
        frame_index: int frame counter(s), any shape.
        every_k: keep every ``every_k``-th frame (static, >= 1).

    Raises:
        ValueError: for ``every_k < 1``.
    """
    if isinstance(every_k, bool) or int(every_k) != every_k or int(every_k) < 1:
        raise ValueError(f"every_k must be an int >= 1, got {every_k!r}")
    return jnp.asarray(frame_index, jnp.int32) % jnp.int32(every_k) == 0


def _valid_points(points, mask):
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    valid = mask & finite
    return valid, jnp.where(valid[:, None], points, jnp.zeros((), points.dtype))


#: PCL's ``VoxelGrid`` refuses a cloud whose bounding box holds this many voxels or more (its
#: linear voxel index would overflow int32); our margin covers float32 rounding of the product
_VOX_LIMIT = float(np.iinfo(np.int32).max) - 1024.0


def _voxel_segments(ijk, valid):
    """Each point's voxel number in PCL's order (by PCL's linear voxel index ``rx + ry dx + rz
    dx dy`` of the indices relative to the smallest, ``-1`` for invalid points) and the number
    of occupied voxels.

    The linear index is one int32 key: a sort of the keys alone and a binary search of each
    point's key (XLA's CPU sort of one array is several times faster than a three-key sort with
    a payload).  Where the bounding box holds ``2**31`` voxels or more PCL warns "Leaf size is
    too small for the input dataset. Integer indices would overflow" and returns the input
    unfiltered; so does this (each valid point its own voxel, in input order).  The check is a
    select, not a branch, so the kernel costs the same under ``vmap``.
    """
    big = jnp.int32(np.iinfo(np.int32).max)
    lo = jnp.min(jnp.where(valid[:, None], ijk, big), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], ijk, -big), axis=0)
    dims_f = hi.astype(jnp.float32) - lo.astype(jnp.float32) + 1.0  # float: hi - lo may pass 2**31
    fits = jnp.prod(jnp.maximum(dims_f, 1.0)) < _VOX_LIMIT
    dims = jnp.where(fits, jnp.maximum(hi - lo + 1, 1), 1)
    rel = jnp.where(valid[:, None] & fits, ijk - lo[None, :], 0)
    key = rel[:, 0] + rel[:, 1] * dims[0] + rel[:, 2] * (dims[0] * dims[1])
    key = jnp.where(valid, key, big)
    skey = jnp.sort(key)
    new = jnp.concatenate([jnp.ones((1,), bool), skey[1:] != skey[:-1]]) & (skey < big)
    rank = jnp.cumsum(new.astype(jnp.int32)) - 1
    seg = rank[jnp.searchsorted(skey, key, side="left")]
    n_vox = jnp.sum(new.astype(jnp.int32))
    # refused (PCL's overflow rule): the valid points unfiltered, in input order
    unfiltered = jnp.cumsum(valid.astype(jnp.int32)) - 1
    seg = jnp.where(fits, seg, unfiltered)
    n_vox = jnp.where(fits, n_vox, jnp.sum(valid.astype(jnp.int32)))
    return jnp.where(valid, seg, -1), n_vox


def voxel_downsample_kernel(points, mask, inv_leaf, max_voxels: int):
    """Pure kernel of :func:`voxel_downsample` (``inv_leaf``: ``(3,)`` float32, 1 / leaf)."""
    points = points.astype(jnp.float32)
    valid, p = _valid_points(points, mask)
    g = jnp.clip(p * inv_leaf[None, :], -_BIG, _BIG)
    ijk = jnp.floor(g).astype(jnp.int32)
    seg, n_vox = _voxel_segments(ijk, valid)
    # each voxel's points are summed in their input order
    seg = jnp.where((seg >= 0) & (seg < max_voxels), seg, max_voxels)
    sums = jnp.zeros((max_voxels, 3), jnp.float32).at[seg].add(p, mode="drop")
    cnt = jnp.zeros((max_voxels,), jnp.int32).at[seg].add(1, mode="drop")
    out_mask = cnt > 0
    cent = sums / jnp.maximum(cnt, 1).astype(jnp.float32)[:, None]
    return cent, out_mask, n_vox, jnp.maximum(n_vox - max_voxels, 0)


_voxel_downsample_jit = jax.jit(voxel_downsample_kernel, static_argnums=(3,))


def check_cloud(points, mask, pname: str = "points", mname: str = "mask") -> None:
    """Host check of a padded cloud: ``points`` ``(N, 3)`` numeric and ``mask`` ``(N,)`` bool;
    raises ``ValueError`` naming ``pname`` or ``mname``."""
    shp = np.shape(points)
    if len(shp) != 2 or shp[1] != 3:
        raise ValueError(f"{pname} must have shape (N, 3), got {shp}")
    dt = np.dtype(getattr(points, "dtype", np.asarray(points).dtype if V.is_concrete(points) else "f4"))
    if dt.kind not in ("f", "i", "u"):
        raise ValueError(f"{pname} must be a floating-point array, got dtype {dt}")
    mshp = np.shape(mask)
    if mshp != (shp[0],):
        raise ValueError(f"{mname} must have shape ({shp[0]},) to match {pname}, got {mshp}")
    mdt = np.dtype(getattr(mask, "dtype", np.asarray(mask).dtype if V.is_concrete(mask) else bool))
    if mdt != np.bool_:
        raise ValueError(f"{mname} must be a boolean array, got dtype {mdt}")


def _leaf3(leaf_size) -> tuple[float, float, float]:
    if np.ndim(leaf_size) == 0:
        leaf = (leaf_size,) * 3
    else:
        leaf = tuple(np.asarray(leaf_size).ravel().tolist())
        if len(leaf) != 3:
            raise ValueError(f"leaf_size must be a number or 3 numbers, got {leaf_size!r}")
    return tuple(V.positive("leaf_size", v) for v in leaf)


def voxel_downsample(points, mask, leaf_size, max_voxels: int):
    """Spatial down-sampling: one point per occupied voxel, the centroid of its points, as PCL
    ``VoxelGrid`` (``min_points_per_voxel`` = 0).

    Voxel ``(i, j, k) = floor(p * (1 / leaf))`` (in the frame of ``points``); outputs come in
    PCL's order, by linear voxel index with ``x`` fastest.  NaN / inf or masked points are
    ignored.  Voxels beyond ``max_voxels`` (in that order) are dropped and reported.  A cloud
    whose bounding box holds ``2**31`` voxels or more comes back unfiltered, as PCL returns it
    (its linear voxel index would overflow), each valid point its own voxel.

    Args:
        points: ``(N, 3)`` points in metres.
        mask: ``(N,)`` bool, True for points to use.
        leaf_size: voxel edge (m), a number or ``(lx, ly, lz)``.
        max_voxels: static number of output slots.

    Returns:
        ``(centroids, out_mask, n_voxels, n_overflow)``: ``(max_voxels, 3)`` float32 centroids
        (0 in empty slots), ``(max_voxels,)`` bool, the number of occupied voxels and how many
        of them did not fit (int32 scalars).

    Raises:
        ValueError: naming the argument, for a cloud not ``(N, 3)``, a mask not ``(N,)`` bool,
            a non-positive leaf size or ``max_voxels < 1``.
    """
    check_cloud(points, mask)
    leaf = _leaf3(leaf_size)
    if isinstance(max_voxels, bool) or int(max_voxels) != max_voxels or int(max_voxels) < 1:
        raise ValueError(f"max_voxels must be an int >= 1, got {max_voxels!r}")
    inv = jnp.asarray([np.float32(1.0) / np.float32(v) for v in leaf], jnp.float32)
    return _voxel_downsample_jit(jnp.asarray(points, jnp.float32), jnp.asarray(mask), inv,
                                 int(max_voxels))


# ----------------------------------------------------------------------------------------------
# statistical outlier removal


# exact k nearest neighbours on a cell grid: after the voxel grid the points sit about one per
# leaf, so a point's k nearest neighbours lie in a small block of cells around it

_KEY_BITS = 10  # cell index bits per axis in the sort key: 1,024 cells along each axis
_KEY_SPAN = 1 << _KEY_BITS
_KEY_NONE = 1 << (3 * _KEY_BITS)  # sort key of an invalid point, after every cell
_MAX_ITER = 64  # cuts of the k-th distance's bracket before a point goes to the next tier
_CHUNK = 8  # points of one cell that share its candidates in the first pass
_CHUNK_BLOCK = 8  # chunks per step of the first pass's loop (64 query rows)
_WIDE_BLOCK = 32  # points per step of the second pass's loop
_BRUTE_BLOCK = 64  # points per step of the brute force's loop
#: grid-search cell after a voxel grid, in leaves: on the surfaces a depth camera sees (about
#: one centroid per leaf) the 51 nearest lie within about 4 leaves, and at 4 leaves 93 % of
#: the points of ``benchmarks/bench_step.py``'s frame are settled by the first pass
KNN_CELL_LEAVES = 4
#: candidate slots of the first pass (the 3 x 3 x 3 cells of 4 leaves hold a median 283
#: points of that frame)
KNN_CAP = 320


class KnnCounts(eqx.Module):
    """How :func:`grid_knn_mean_distance_kernel` found each valid point's neighbours (int32).

    Attributes:
        n_stencil: points whose ``k`` nearest neighbours provably lie in the 3 x 3 x 3 cells
            around them (exact).
        n_wide: points that needed the second pass's 4 x 4 x 4 cells (exact).
        n_bruteforce: points whose neighbours no stencil could guarantee (far outliers, cells
            over the candidate slots, points beyond the key range): searched by brute force
            against every point (exact).
    """

    n_stencil: Int[Array, ""]
    n_wide: Int[Array, ""]
    n_bruteforce: Int[Array, ""]


def _rowsum(x, ones):
    """Row sums of a ``(R, C)`` float32 array as a matrix-vector product with ``ones`` (on XLA's
    CPU backend about 3x faster than a sum reduction of the same array)."""
    return jnp.dot(x, ones, precision=lax.Precision.HIGHEST)


def _count(mask, ones):
    """Row counts of a ``(R, C)`` bool array as float32 (exact below 2**24)."""
    return _rowsum(mask.astype(jnp.float32), ones)


def _runs(skey, qcell, lo_off, width: int):
    """Start and length in the sorted keys of the ``width**2`` rows of ``width`` cells along x
    of the ``width**3`` cells from ``qcell + lo_off`` (``(M, 3)`` int32 each): a row is one
    contiguous run of the sorted keys, found by two binary searches."""
    off = np.arange(width)
    dz, dy = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
    lim = _KEY_SPAN - 1
    first = qcell + lo_off
    z = jnp.clip(first[:, 2:3] + jnp.asarray(dz, jnp.int32)[None, :], 0, lim)
    y = jnp.clip(first[:, 1:2] + jnp.asarray(dy, jnp.int32)[None, :], 0, lim)
    row = (z << (2 * _KEY_BITS)) | (y << _KEY_BITS)
    x0 = jnp.clip(first[:, 0:1], 0, lim)
    x1 = jnp.clip(first[:, 0:1] + (width - 1), 0, lim)
    start = jnp.searchsorted(skey, row | x0, side="left").astype(jnp.int32)
    end = jnp.searchsorted(skey, row | x1, side="right").astype(jnp.int32)
    return start, end - start


def _pack(start, lens, cap: int):
    """Sorted-order indices ``(M, cap)`` of the runs ``start``, ``lens`` ``(M, R)`` laid end to
    end, the mask of the slots used and the runs' total.  Slot ``j`` of run ``r`` holds
    ``start_r + j - offset_r``: ``j`` plus a step that changes at each run's first slot, a sum
    of ``R - 1`` compares (no scatter, no running maximum)."""
    offs = jnp.cumsum(lens, axis=1) - lens
    total = jnp.sum(lens, axis=1)
    delta = start - offs
    j = jnp.arange(cap, dtype=jnp.int32)[None, :]
    idx = j + delta[:, 0:1]
    for r in range(1, start.shape[1]):
        idx = idx + jnp.where(offs[:, r:r + 1] <= j, delta[:, r:r + 1] - delta[:, r - 1:r], 0)
    ok = j < total[:, None]
    return jnp.where(ok, idx, 0), ok, total


def _guard2(q, lo_cell, hi_cell, cell):
    """Squared radius around ``q`` that provably lies inside the cells from ``lo_cell`` up to
    (not including) ``hi_cell`` (float cell indices, less a float32 rounding margin); -1 where
    there is none."""
    c = jnp.float32(cell)
    g = jnp.minimum(jnp.min(q - lo_cell * c, axis=-1), jnp.min(hi_cell * c - q, axis=-1))
    g = g - jnp.float32(1e-5) * (jnp.max(jnp.abs(q), axis=-1) + c)
    return jnp.where(g > 0, g * g, jnp.float32(-1.0))


def _rowmax(x):
    """Row maxima of a ``(R, C)`` array as a tree of elementwise maxima of halves (loop fusions
    on XLA's CPU backend, cheaper there than its max reduction)."""
    c = x.shape[1]
    while c > 1:
        h = c // 2
        m = jnp.maximum(x[:, :h], x[:, h:2 * h])
        x = jnp.concatenate([m, x[:, 2 * h:]], axis=1) if c % 2 else m
        c = x.shape[1]
    return x[:, 0]


def _kth_sum(d2, n_sel, g2):
    """Sum of the square roots of the ``n_sel`` smallest ``d2`` of each row (``+inf`` in unused
    slots), when at least ``n_sel`` of them are ``<= g2``, without a sort.  Returns ``(sum,
    exact)``; ``exact`` is False where fewer than ``n_sel`` values lie within ``g2`` or the
    search did not settle in :data:`_MAX_ITER` cuts.

    A bracket ``(lo, hi]`` around the ``n_sel``-th value shrinks until the values it holds
    settle the sum: all of them needed, all but the largest, only the smallest, or all equal
    (no float between ``lo`` and ``hi``).  Each cut interpolates the counts at ``lo`` and
    ``hi`` (on a surface the count grows about linearly with the squared distance), with the
    Illinois rule (the count of an end that stayed twice is halved towards the target, so the
    cuts do not creep up on one side).  A count is a float32 matrix-vector product: one pass
    over the ``(R, C)`` block per cut; the block's largest / smallest in the bracket only when
    some row needs them.
    """
    f32 = jnp.float32
    # one copy of the distances, not one per consumer fusion; the ones of the row sums made once,
    # not in every cut
    d2, ones = lax.optimization_barrier((d2, jnp.ones((d2.shape[1],), f32)))
    ns = n_sel.astype(f32)
    tgt = ns - f32(0.5)
    n_g = _count(d2 <= g2[:, None], ones)
    enough = n_g >= ns

    def open_rows(st):
        lo, hi, n_lo, n_hi = st[0], st[1], st[2], st[3]
        m = f32(0.5) * (lo + hi)
        need, held = ns - n_lo, n_hi - n_lo
        return enough & (need < held - 1) & (need > 1) & (m > lo) & (m < hi)

    def cond(c):
        st, it = c
        return jnp.any(open_rows(st)) & (it < _MAX_ITER)

    def body(c):
        st, it = c
        lo, hi, n_lo, n_hi, e_lo, e_hi, side = st
        act = open_rows(st)
        frac = jnp.clip((tgt - e_lo) / jnp.maximum(e_hi - e_lo, f32(1e-3)), f32(0.02), f32(0.98))
        mid = lo + (hi - lo) * frac
        mid = jnp.where((mid > lo) & (mid < hi), mid, f32(0.5) * (lo + hi))
        cnt = _count(d2 <= mid[:, None], ones)
        up = act & (cnt >= ns)
        down = act & (cnt < ns)
        e_lo = jnp.where(down, cnt, jnp.where(up & (side > 0), tgt - (tgt - e_lo) * f32(0.5), e_lo))
        e_hi = jnp.where(up, cnt, jnp.where(down & (side < 0), tgt + (e_hi - tgt) * f32(0.5), e_hi))
        side = jnp.where(up, f32(1), jnp.where(down, f32(-1), side))
        return (jnp.stack([jnp.where(down, mid, lo), jnp.where(up, mid, hi), jnp.where(down, cnt, n_lo),
                           jnp.where(up, cnt, n_hi), e_lo, e_hi, side]), it + 1)

    z = jnp.zeros_like(n_g)
    # rows of the state: lo, hi, count at lo, count at hi, the two counts the cut interpolates
    # (Illinois), the end that moved last (+1 hi, -1 lo)
    st0 = jnp.stack([jnp.full(g2.shape, -1e-30, f32), g2, z, n_g, z, n_g, z])
    st, _ = lax.while_loop(cond, body, (st0, jnp.int32(0)))
    lo, hi, n_lo, n_hi = st[0], st[1], st[2], st[3]
    need, held = ns - n_lo, n_hi - n_lo
    s_hi = _rowsum(jnp.where(d2 <= hi[:, None], jnp.sqrt(d2), 0.0), ones)
    exact = enough & ~open_rows(st)

    def rare(_):
        below = d2 <= lo[:, None]
        inside = ~below & (d2 <= hi[:, None])
        s_lo = _rowsum(jnp.where(below, jnp.sqrt(d2), 0.0), ones)
        d_max = jnp.sqrt(jnp.maximum(_rowmax(jnp.where(inside, d2, f32(0.0))), 0.0))
        d_min = jnp.sqrt(jnp.maximum(-_rowmax(jnp.where(inside, -d2, -f32(jnp.inf))), 0.0))
        return jnp.where(need == held, s_hi, jnp.where(need == held - 1, s_hi - d_max,
                         jnp.where(need == 1, s_lo + d_min, s_lo + need * jnp.sqrt(jnp.maximum(hi, 0.0)))))

    s = lax.cond(jnp.any(exact & (need != held)), rare, lambda _: s_hi, None)
    return s, exact


def _compacted(mask, block: int):
    """Positions of ``mask``'s True entries first (then ``n``), padded to whole blocks, and
    their number."""
    n = mask.shape[0]
    pos = jnp.nonzero(mask, size=n, fill_value=n)[0].astype(jnp.int32)
    pad = -(-n // block) * block - n
    return jnp.concatenate([pos, jnp.full((pad,), n, jnp.int32)]), jnp.sum(mask.astype(jnp.int32))


def grid_knn_mean_distance_kernel(points, valid, mean_k: int, cell: float, cap: int = KNN_CAP,
                                  max_cells: int | None = None, wide_cap: int | None = None):
    """Mean distance of each valid point to its ``min(mean_k, n_valid - 1)`` nearest valid
    neighbours (itself excluded), exactly as a brute-force search, on a grid of ``cell`` m.

    Points are sorted by their cell (key ``(z, y, x)``, 10 bits each, around the cloud's mean
    cell).  First pass: each occupied cell's 3 x 3 x 3 cells are found once (two binary
    searches per row of 3 cells) and packed into ``cap`` candidate slots; the cell's points,
    in chunks of :data:`_CHUNK`, take their distances to those candidates as one block and the
    sum of the ``k`` smallest without a sort (:func:`_kth_sum`); the result is exact when at
    least ``k + 1`` candidates lie within the distance ``G`` from the point to the block's
    boundary (no other point can be nearer).  Second pass, for the points the first could not
    guarantee: the same with the 4 x 4 x 4 cells made of the point's cell and its nearer
    neighbour along each axis (``wide_cap`` slots).  The rest by brute force.  Each pass is a
    loop over blocks of the points it has to do (a dynamic trip count: the work follows the
    points, not the static slots).  Static shapes, no loop over single points.

    Args:
        points: ``(N, 3)`` float32 points (m).
        valid: ``(N,)`` bool.
        mean_k: neighbours (static).
        cell: grid cell (m, static); about the k-th neighbour distance is best.
        cap: candidate slots of the first pass (static).
        max_cells: static slots for occupied cells (default ``N // 8``, at least 1); points of
            cells past them take the second pass.
        wide_cap: candidate slots of the second pass (static, default ``2 cap``).

    Returns:
        ``(mean_dist, counts)``: ``(N,)`` float32 (0 for invalid points and when there is no
        other valid point) and :class:`KnnCounts`.
    """
    f32 = jnp.float32
    wcap = 2 * int(cap) if wide_cap is None else int(wide_cap)
    p = jnp.where(valid[:, None], points.astype(f32), f32(0.0))
    n = p.shape[0]
    n_valid = jnp.sum(valid.astype(jnp.int32))
    n_nb = jnp.minimum(n_valid - 1, mean_k)
    n_sel = n_nb + 1  # the point itself comes first, at distance 0
    inv = f32(1.0) / f32(cell)
    g = jnp.clip(p * inv, -_BIG, _BIG)
    fl = jnp.floor(g)
    nv = jnp.maximum(n_valid, 1).astype(f32)
    base = jnp.floor(jnp.sum(jnp.where(valid[:, None], fl, 0.0), axis=0) / nv) - f32(_KEY_SPAN // 2)
    rel_f = fl - base[None, :]
    # the key range leaves room for the widest stencil; beyond it (or where float32 can no
    # longer hold the cell index exactly) a point goes to the brute force
    in_range = valid & jnp.all((rel_f >= 2) & (rel_f <= _KEY_SPAN - 3) & (jnp.abs(g) < 2.0**22), axis=-1)
    rel = jnp.clip(rel_f, 0, _KEY_SPAN - 1).astype(jnp.int32)
    key = (rel[:, 2] << (2 * _KEY_BITS)) | (rel[:, 1] << _KEY_BITS) | rel[:, 0]
    key = jnp.where(valid, key, jnp.int32(_KEY_NONE))
    skey, order = lax.sort((key, jnp.arange(n, dtype=jnp.int32)), num_keys=1)
    sp, sg, sfl, srel, sin, svalid = p[order], g[order], fl[order], rel[order], in_range[order], valid[order]

    # occupied cells (valid points sort first) and their 3 x 3 x 3 runs, once per cell
    t = max(1, n // 8) if max_cells is None else int(max_cells)
    new = jnp.concatenate([jnp.ones((1,), bool), skey[1:] != skey[:-1]]) & svalid
    cid = jnp.cumsum(new.astype(jnp.int32)) - 1
    cbound = jnp.nonzero(new, size=t + 1, fill_value=n)[0].astype(jnp.int32)
    cstart, cend = cbound[:t], jnp.minimum(cbound[1:], n_valid)
    cidc = jnp.clip(cid, 0, t - 1)
    rstart, rlen = _runs(skey, srel[jnp.minimum(cstart, n - 1)], jnp.full((t, 3), -1, jnp.int32), 3)
    ctot = jnp.sum(rlen, axis=1)

    # first pass: chunks of up to _CHUNK points of one cell against the cell's candidates
    P, G = _CHUNK, _CHUNK_BLOCK
    pos = jnp.arange(n, dtype=jnp.int32) - cstart[cidc]  # place in the cell
    first = svalid & (pos % P == 0) & (cid < t)
    kpos, n_chunks = _compacted(first, G)
    kposc = jnp.minimum(kpos, n - 1)
    kcell = jnp.where(kpos < n, cid[kposc], 0)
    kcnt = jnp.where(kpos < n, jnp.minimum(P, cend[kcell] - kpos), 0)
    jp = jnp.arange(P, dtype=jnp.int32)
    n_slots = kpos.shape[0]

    def chunk_step(b, acc):
        out_s, out_ok = acc
        kp, kc, kn = (lax.dynamic_slice_in_dim(a, b * G, G) for a in (kposc, kcell, kcnt))
        qi = jnp.minimum(kp[:, None] + jp[None, :], n - 1)  # (G, P)
        use = (jp[None, :] < kn[:, None]) & (ctot[kc] <= cap)[:, None]
        qp, qfl = sp[qi], sfl[qi]
        idx, ok, _ = _pack(rstart[kc], rlen[kc], cap)
        cp = jnp.transpose(sp[idx], (0, 2, 1))  # (G, 3, cap): XLA vectorises along the candidates
        d2 = sum((qp[:, :, a:a + 1] - cp[:, None, a, :]) ** 2 for a in range(3))
        d2 = jnp.where(ok[:, None, :], d2, f32(jnp.inf)).reshape(G * P, cap)
        qf = qfl.reshape(G * P, 3)
        g2 = jnp.where(use.reshape(-1), _guard2(qp.reshape(G * P, 3), qf - 1.0, qf + 2.0, cell), f32(-1.0))
        s, ex = _kth_sum(d2, n_sel, g2)
        return (lax.dynamic_update_slice_in_dim(out_s, s.reshape(G, P), b * G, 0),
                lax.dynamic_update_slice_in_dim(out_ok, ex.reshape(G, P), b * G, 0))

    out_s, out_ok = lax.fori_loop(0, (n_chunks + G - 1) // G, chunk_step,
                                  (jnp.zeros((n_slots, P), f32), jnp.zeros((n_slots, P), bool)))
    chunk = jnp.clip(jnp.cumsum(first.astype(jnp.int32)) - 1, 0, n_slots - 1)
    ok1 = out_ok[chunk, pos % P] & sin & svalid & (cid < t)
    sums = jnp.where(ok1, out_s[chunk, pos % P], 0.0)

    # second pass: the 4 x 4 x 4 cells of the point's cell and its nearer neighbour on each axis
    wpos, n_need = _compacted(svalid & ~ok1, _WIDE_BLOCK)

    def wide_step(b, acc):
        sums, done = acc
        wp = lax.dynamic_slice_in_dim(wpos, b * _WIDE_BLOCK, _WIDE_BLOCK)
        wpc = jnp.minimum(wp, n - 1)
        qp, qfl = sp[wpc], sfl[wpc]
        lo_off = (sg[wpc] - qfl >= 0.5).astype(jnp.int32) - 2
        idx, ok, tot = _pack(*_runs(skey, srel[wpc], lo_off, 4), wcap)
        cp = jnp.transpose(sp[idx], (0, 2, 1))
        d2 = jnp.where(ok, sum((qp[:, a:a + 1] - cp[:, a, :]) ** 2 for a in range(3)), f32(jnp.inf))
        lof = lo_off.astype(f32)
        s, ex = _kth_sum(d2, n_sel, _guard2(qp, qfl + lof, qfl + lof + 4.0, cell))
        at = jnp.where(ex & (wp < n) & (tot <= wcap) & sin[wpc], wp, n)
        return sums.at[at].set(s, mode="drop"), done.at[at].set(True, mode="drop")

    sums, done2 = lax.fori_loop(0, (n_need + _WIDE_BLOCK - 1) // _WIDE_BLOCK, wide_step,
                                (sums, jnp.zeros((n,), bool)))
    done = ok1 | done2

    # the rest by brute force, a block of points against every point at a time
    bpos, n_left = _compacted(svalid & ~done, _BRUTE_BLOCK)
    kk = min(mean_k + 1, n)
    use_k = jnp.arange(kk, dtype=jnp.int32)[None, :] < n_sel

    def brute_step(b, sums):
        bp = lax.dynamic_slice_in_dim(bpos, b * _BRUTE_BLOCK, _BRUTE_BLOCK)
        qp = sp[jnp.minimum(bp, n - 1)]
        d2 = sum((qp[:, None, a] - sp[None, :, a]) ** 2 for a in range(3))  # not a sum over a size-3 axis
        neg = lax.top_k(-jnp.where(svalid[None, :], d2, f32(jnp.inf)), kk)[0]
        sb = jnp.sum(jnp.where(use_k, jnp.sqrt(jnp.maximum(-neg, 0.0)), 0.0), axis=1)
        return sums.at[bp].set(sb, mode="drop")

    sums = lax.fori_loop(0, (n_left + _BRUTE_BLOCK - 1) // _BRUTE_BLOCK, brute_step, sums)
    md_sorted = jnp.where(svalid & (n_nb > 0), sums / jnp.maximum(n_nb, 1).astype(f32), 0.0)
    mean_dist = jnp.zeros((n,), f32).at[order].set(md_sorted)
    n1 = jnp.sum(ok1.astype(jnp.int32))
    n2 = jnp.sum((done & ~ok1).astype(jnp.int32))
    return mean_dist, KnnCounts(n_stencil=n1, n_wide=n2, n_bruteforce=n_left)


def _bruteforce_mean_dist(p, valid, n_nb, mean_k: int, block: int):
    """Mean distance to the ``n_nb`` nearest valid neighbours by brute force, in blocks of
    ``block`` query points (``lax.top_k`` over every point)."""
    n = p.shape[0]
    k = min(mean_k + 1, n)  # the query point itself comes first
    nb = -(-n // block)
    pad = nb * block - n
    q = jnp.concatenate([p, jnp.zeros((pad, 3), jnp.float32)]).reshape(nb, block, 3)
    inf = jnp.float32(jnp.inf)

    def one_block(qb):
        d2 = jnp.sum((qb[:, None, :] - p[None, :, :]) ** 2, axis=-1)  # (block, n)
        d2 = jnp.where(valid[None, :], d2, inf)
        return lax.top_k(-d2, k)[0]

    # the square root and the slice stay outside the map: fused with the top_k they made XLA's
    # CPU backend lower it as a full sort, 13x slower at 4,096 points
    neg = lax.map(one_block, q).reshape(nb * block, k)[:n]
    nd = jnp.sqrt(jnp.maximum(-neg[:, 1:], 0.0))  # drop the query point (distance 0)
    use = jnp.arange(k - 1, dtype=jnp.int32)[None, :] < n_nb
    s = jnp.sum(jnp.where(use, nd, 0.0), axis=1)
    return jnp.where(valid & (n_nb > 0), s / jnp.maximum(n_nb, 1).astype(jnp.float32), 0.0)


def statistical_outlier_removal_kernel(points, mask, mean_k: int, std_mul, block: int = 256,
                                       cell: float | None = None):
    """Pure kernel of :func:`statistical_outlier_removal`; returns ``(keep, mean_dist, threshold)``.

    ``cell`` (static): None for the brute-force neighbour search (quadratic in ``N``), or the
    cell (m) of the exact grid search :func:`grid_knn_mean_distance_kernel`."""
    points = points.astype(jnp.float32)
    valid, p = _valid_points(points, mask)
    n_valid = jnp.sum(valid.astype(jnp.int32))
    n_nb = jnp.minimum(n_valid - 1, mean_k)  # fewer neighbours when the cloud is small
    if cell is None:
        mean_dist = _bruteforce_mean_dist(p, valid, n_nb, mean_k, block)
    else:
        mean_dist = grid_knn_mean_distance_kernel(p, valid, mean_k, cell, cap=KNN_CAP)[0]
    nv = jnp.maximum(n_valid, 1).astype(jnp.float32)
    mu = jnp.sum(jnp.where(valid, mean_dist, 0.0)) / nv
    var = jnp.sum(jnp.where(valid, (mean_dist - mu) ** 2, 0.0)) / jnp.maximum(nv - 1.0, 1.0)
    std = jnp.where(n_valid > 1, jnp.sqrt(var), 0.0)  # sample std (N - 1), as PCL
    thr = mu + std_mul * std
    keep = valid & (mean_dist <= thr)
    return keep, mean_dist, thr


_statistical_outlier_removal_jit = jax.jit(statistical_outlier_removal_kernel, static_argnums=(2, 4, 5))


def statistical_outlier_removal(points, mask, mean_k: int = 50, std_mul: float = 1.0, cell: float | None = None):
    """Statistical outlier removal exactly as PCL ``StatisticalOutlierRemoval`` (PCL >= 1.10).

    For each valid point, the mean Euclidean distance to its ``mean_k`` nearest valid
    neighbours, itself excluded; over the valid points, the mean ``mu`` and the sample
    standard deviation ``sigma`` (divisor ``N - 1``) of those distances; points with mean
    distance ``<= mu + std_mul * sigma`` are kept.  With ``cell`` None, brute-force k-NN in
    blocks of 256 query points (``lax.top_k``), quadratic in ``N``; with a ``cell`` (m), the
    exact grid search :func:`grid_knn_mean_distance_kernel` (same result, fast when the
    points are spread about evenly, e.g. after the voxel grid; a cell of about the ``mean_k``-th
    neighbour distance is best: :data:`KNN_CELL_LEAVES` leaves after a voxel grid).
    With fewer than ``mean_k + 1`` valid points each point averages over all the others
    (PCL's behaviour there is undefined); with one valid point it is kept.

    Args:
        points: ``(N, 3)`` points in metres, ``N >= 2``.
        mask: ``(N,)`` bool, True for points to use; NaN / inf points are treated as masked.
        mean_k: number of neighbours (static, >= 1; PCL's ``setMeanK``).
        std_mul: multiplier of the standard deviation (PCL's ``setStddevMulThresh``).
        cell: None, or the grid search's cell (m, > 0).

    Returns:
        ``(keep, mean_dist, threshold)``: ``(N,)`` bool (a subset of the valid points),
        ``(N,)`` float32 mean neighbour distance in metres (0 for invalid points), and the
        float32 scalar threshold (m).

    Raises:
        ValueError: naming the argument, for a cloud not ``(N, 3)`` with ``N >= 2``, a mask
            not ``(N,)`` bool, ``mean_k < 1``, a non-finite ``std_mul`` or a non-positive
            ``cell``.
    """
    check_cloud(points, mask)
    if np.shape(points)[0] < 2:
        raise ValueError(f"points must hold at least 2 points, got shape {np.shape(points)}")
    if isinstance(mean_k, bool) or int(mean_k) != mean_k or int(mean_k) < 1:
        raise ValueError(f"mean_k must be an int >= 1, got {mean_k!r}")
    try:
        sm = float(std_mul)
    except (TypeError, ValueError):
        raise ValueError(f"std_mul must be a finite number, got {std_mul!r}") from None
    if not math.isfinite(sm):
        raise ValueError(f"std_mul must be finite, got {std_mul!r}")
    cl = None if cell is None else V.positive("cell", cell)
    return _statistical_outlier_removal_jit(jnp.asarray(points, jnp.float32), jnp.asarray(mask), int(mean_k),
                                            jnp.float32(sm), 256, cl)


# ----------------------------------------------------------------------------------------------
# the chain of Fig. 6


class PreprocessParams(eqx.Module):
    """Settings of the Fig. 6 pre-processing (all static; build with :func:`preprocess_params`).

    Attributes:
        frame_every: temporal down-sampling, keep frames ``0, k, 2k, ...`` of each camera
            (1: every frame); applied on the host where frames become steps.
        voxel_grid: spatial down-sampling on (:func:`voxel_downsample`) or off.
        leaf_size: the voxel grid's leaf (m).
        max_voxels: static voxel slots after the voxel grid (at most the frame's point count).
        outlier_removal: statistical outlier removal on (:func:`statistical_outlier_removal`)
            or off.
        mean_k: the outlier filter's neighbours.
        std_mul: the outlier filter's standard-deviation multiplier.
    """

    frame_every: int = eqx.field(static=True, default=D.FRAME_EVERY)
    voxel_grid: bool = eqx.field(static=True, default=D.VOXEL_GRID)
    leaf_size: float = eqx.field(static=True, default=D.LEAF_SIZE)
    max_voxels: int = eqx.field(static=True, default=D.MAX_VOXELS)
    outlier_removal: bool = eqx.field(static=True, default=D.OUTLIER_REMOVAL)
    mean_k: int = eqx.field(static=True, default=D.MEAN_K)
    std_mul: float = eqx.field(static=True, default=D.STD_MUL)


def _int_at_least(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {value!r}")
    return int(value)


def _flag(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return bool(value)


def preprocess_params(*, frame_every: int = D.FRAME_EVERY, voxel_grid: bool = D.VOXEL_GRID,
                      leaf_size: float = D.LEAF_SIZE, max_voxels: int = D.MAX_VOXELS,
                      outlier_removal: bool = D.OUTLIER_REMOVAL, mean_k: int = D.MEAN_K,
                      std_mul: float = D.STD_MUL) -> PreprocessParams:
    """Build :class:`PreprocessParams`, checking every field (defaults and their reasons:
    :mod:`jaxfusion.indoor.defaults`).

    Raises:
        ValueError: naming the argument and its range: ``frame_every``, ``max_voxels`` and
            ``mean_k`` must be ints >= 1, ``leaf_size`` > 0, ``std_mul`` finite and >= 0,
            the switches booleans.
    """
    k = _int_at_least("frame_every", frame_every, 1)
    vg = _flag("voxel_grid", voxel_grid)
    leaf = V.positive("leaf_size", leaf_size)
    mv = _int_at_least("max_voxels", max_voxels, 1)
    orm = _flag("outlier_removal", outlier_removal)
    mk = _int_at_least("mean_k", mean_k, 1)
    try:
        sm = float(std_mul)
    except (TypeError, ValueError):
        raise ValueError(f"std_mul must be a finite number >= 0, got {std_mul!r}") from None
    if isinstance(std_mul, bool) or not math.isfinite(sm) or sm < 0.0:
        raise ValueError(f"std_mul must be a finite number >= 0, got {std_mul!r}")
    return PreprocessParams(frame_every=k, voxel_grid=vg, leaf_size=leaf, max_voxels=mv, outlier_removal=orm,
                            mean_k=mk, std_mul=sm)


class PreprocessCounts(eqx.Module):
    """What :func:`preprocess_kernel` did to one frame, as int32 scalars.

    Attributes:
        n_in: valid (masked-in, finite) points that arrived.
        n_voxels: occupied voxels (``n_in`` with the voxel grid off).
        n_overflow: voxels dropped past ``max_voxels``.
        n_outliers: points the outlier filter removed.
    """

    n_in: Int[Array, ""]
    n_voxels: Int[Array, ""]
    n_overflow: Int[Array, ""]
    n_outliers: Int[Array, ""]


def zero_counts() -> PreprocessCounts:
    """:class:`PreprocessCounts` of a step without a frame."""
    z = jnp.zeros((), jnp.int32)
    return PreprocessCounts(z, z, z, z)


def preprocess_kernel(points, mask, params: PreprocessParams):
    """Fig. 6 steps 2-3 on one frame: voxel grid, then outlier removal (pure, static shapes).

    Args:
        points: ``(N, 3)`` camera-frame points (m).
        mask: ``(N,)`` bool, valid points.
        params: :class:`PreprocessParams` (``frame_every`` is not used here).

    Returns:
        ``(points, mask, counts)``: ``(M, 3)`` float32 and ``(M,)`` bool with ``M =
        min(max_voxels, N)`` slots when the voxel grid is on, else ``M = N``; with both stages
        off the input comes back unchanged.  ``counts`` is :class:`PreprocessCounts`.
    """
    valid, _ = _valid_points(points.astype(jnp.float32), mask)
    n_in = jnp.sum(valid.astype(jnp.int32))
    n_vox, n_over = n_in, jnp.zeros((), jnp.int32)
    if params.voxel_grid:
        inv = jnp.full((3,), np.float32(1.0) / np.float32(params.leaf_size), jnp.float32)
        points, mask, n_vox, n_over = voxel_downsample_kernel(points, mask, inv, min(params.max_voxels,
                                                                                     points.shape[0]))
        n_vox = n_vox.astype(jnp.int32)
    n_out = jnp.zeros((), jnp.int32)
    if params.outlier_removal and points.shape[0] >= 2:
        before, _ = _valid_points(points.astype(jnp.float32), mask)

        # after the voxel grid the exact grid search; without it the brute force
        cell = KNN_CELL_LEAVES * params.leaf_size if params.voxel_grid else None

        def sor(pm):
            return statistical_outlier_removal_kernel(pm[0], pm[1], params.mean_k, jnp.float32(params.std_mul),
                                                      256, cell)[0]

        # an empty frame (a blinded camera) skips the neighbour search, the dearest stage
        keep = lax.cond(jnp.any(before), sor, lambda pm: before, (points, mask))
        n_out = jnp.sum(before.astype(jnp.int32)) - jnp.sum(keep.astype(jnp.int32))
        mask = keep
    return points, mask, PreprocessCounts(n_in=n_in, n_voxels=n_vox, n_overflow=n_over.astype(jnp.int32),
                                          n_outliers=n_out)


def frame_ordinals(camera_ids) -> np.ndarray:
    """Per-camera frame numbers ``0, 1, 2, ...`` of frames listed in arrival order (host).

    Args:
        camera_ids: ``(F,)`` camera id of each frame (any hashable values), in time order.

    Returns:
        ``(F,)`` int64, the frame's number among its camera's frames.
    """
    ids = np.asarray(camera_ids)
    out = np.zeros(ids.shape[0], np.int64)
    seen: dict = {}
    for i, c in enumerate(ids.tolist()):
        out[i] = seen.get(c, 0)
        seen[c] = out[i] + 1
    return out


__all__ = ["PreprocessParams", "preprocess_params", "PreprocessCounts", "preprocess_kernel", "frame_ordinals",
           "zero_counts", "depth_to_points", "depth_to_points_kernel", "keep_frame", "voxel_downsample", "voxel_downsample_kernel",
           "statistical_outlier_removal", "statistical_outlier_removal_kernel", "check_cloud",
           "grid_knn_mean_distance_kernel", "KnnCounts", "KNN_CELL_LEAVES", "KNN_CAP"]
