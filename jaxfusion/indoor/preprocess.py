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


def voxel_downsample_kernel(points, mask, inv_leaf, max_voxels: int):
    """Pure kernel of :func:`voxel_downsample` (``inv_leaf``: ``(3,)`` float32, 1 / leaf)."""
    points = points.astype(jnp.float32)
    valid, p = _valid_points(points, mask)
    g = jnp.clip(p * inv_leaf[None, :], -_BIG, _BIG)
    ijk = jnp.floor(g).astype(jnp.int32)
    sentinel = jnp.int32(np.iinfo(np.int32).max)
    ijk = jnp.where(valid[:, None], ijk, sentinel)
    n = points.shape[0]
    # order as PCL: by linear voxel index with x fastest, i.e. lexicographic (iz, iy, ix)
    kz, ky, kx, order = lax.sort((ijk[:, 2], ijk[:, 1], ijk[:, 0], jnp.arange(n, dtype=jnp.int32)),
                                 num_keys=3)
    vs = valid[order]
    ps = p[order]
    diff = (kz[1:] != kz[:-1]) | (ky[1:] != ky[:-1]) | (kx[1:] != kx[:-1])
    new = jnp.concatenate([jnp.ones((1,), bool), diff]) & vs
    seg = jnp.cumsum(new.astype(jnp.int32)) - 1
    n_vox = jnp.sum(new.astype(jnp.int32))
    seg = jnp.where(vs & (seg < max_voxels), seg, max_voxels)
    sums = jnp.zeros((max_voxels, 3), jnp.float32).at[seg].add(ps, mode="drop")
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
    ignored.  Voxels beyond ``max_voxels`` (in that order) are dropped and reported.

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


def statistical_outlier_removal_kernel(points, mask, mean_k: int, std_mul, block: int = 256):
    """Pure kernel of :func:`statistical_outlier_removal`; returns ``(keep, mean_dist, threshold)``."""
    points = points.astype(jnp.float32)
    n = points.shape[0]
    valid, p = _valid_points(points, mask)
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
    n_valid = jnp.sum(valid.astype(jnp.int32))
    n_nb = jnp.minimum(n_valid - 1, mean_k)  # fewer neighbours when the cloud is small
    use = jnp.arange(k - 1, dtype=jnp.int32)[None, :] < n_nb
    s = jnp.sum(jnp.where(use, nd, 0.0), axis=1)
    mean_dist = jnp.where(valid & (n_nb > 0), s / jnp.maximum(n_nb, 1).astype(jnp.float32), 0.0)
    nv = jnp.maximum(n_valid, 1).astype(jnp.float32)
    mu = jnp.sum(jnp.where(valid, mean_dist, 0.0)) / nv
    var = jnp.sum(jnp.where(valid, (mean_dist - mu) ** 2, 0.0)) / jnp.maximum(nv - 1.0, 1.0)
    std = jnp.where(n_valid > 1, jnp.sqrt(var), 0.0)  # sample std (N - 1), as PCL
    thr = mu + std_mul * std
    keep = valid & (mean_dist <= thr)
    return keep, mean_dist, thr


_statistical_outlier_removal_jit = jax.jit(statistical_outlier_removal_kernel, static_argnums=(2, 4))


def statistical_outlier_removal(points, mask, mean_k: int = 50, std_mul: float = 1.0):
    """Statistical outlier removal exactly as PCL ``StatisticalOutlierRemoval`` (PCL >= 1.10).

    For each valid point, the mean Euclidean distance to its ``mean_k`` nearest valid
    neighbours, itself excluded; over the valid points, the mean ``mu`` and the sample
    standard deviation ``sigma`` (divisor ``N - 1``) of those distances; points with mean
    distance ``<= mu + std_mul * sigma`` are kept.  Brute-force k-NN in blocks of 256 query
    points (``lax.top_k``): meant for the few thousand points left after voxel down-sampling.
    With fewer than ``mean_k + 1`` valid points each point averages over all the others
    (PCL's behaviour there is undefined); with one valid point it is kept.

    Args:
        points: ``(N, 3)`` points in metres, ``N >= 2``.
        mask: ``(N,)`` bool, True for points to use; NaN / inf points are treated as masked.
        mean_k: number of neighbours (static, >= 1; PCL's ``setMeanK``).
        std_mul: multiplier of the standard deviation (PCL's ``setStddevMulThresh``).

    Returns:
        ``(keep, mean_dist, threshold)``: ``(N,)`` bool (a subset of the valid points),
        ``(N,)`` float32 mean neighbour distance in metres (0 for invalid points), and the
        float32 scalar threshold (m).

    Raises:
        ValueError: naming the argument, for a cloud not ``(N, 3)`` with ``N >= 2``, a mask
            not ``(N,)`` bool, ``mean_k < 1`` or a non-finite ``std_mul``.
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
    return _statistical_outlier_removal_jit(jnp.asarray(points, jnp.float32), jnp.asarray(mask), int(mean_k),
                                            jnp.float32(sm), 256)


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

        def sor(pm):
            return statistical_outlier_removal_kernel(pm[0], pm[1], params.mean_k, jnp.float32(params.std_mul))[0]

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
           "statistical_outlier_removal", "statistical_outlier_removal_kernel", "check_cloud"]
