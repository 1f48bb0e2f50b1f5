"""The depth-camera layer: point-cloud pre-processing and a 3D voxel layer (paper Fig. 6).

The pipeline of Fig. 6 of the paper, as pure JAX stages with static maximum point counts:

1. temporal down-sampling, keep every ``k``-th frame (:func:`keep_frame`);
2. spatial down-sampling with a voxel grid, one centroid per occupied voxel, as PCL
   ``VoxelGrid`` (:func:`voxel_downsample`);
3. statistical outlier removal exactly as PCL ``StatisticalOutlierRemoval``
   (:func:`statistical_outlier_removal`);
4. a 3D voxel layer as ROS costmap_2d ``VoxelLayer``: ray-trace clearing with the integer 3D
   Bresenham of ``voxel_grid::VoxelGrid::raytraceLine``, marking of end points, and the
   projection of the voxel columns into the binary 2D *Camera Layer* (:func:`update`,
   :func:`camera_layer`).

Frames and units:

* **Camera frame** (the frame of ``cloud``): metres, ``x`` forward (along the optical axis),
  ``y`` left, ``z`` up, as ROS body frames (REP 103).  :func:`depth_to_points` converts an
  *optical*-frame depth image (``z`` forward, ``x`` right, ``y`` down) into this frame.
* **Pose**: the camera pose in the map frame, a ``(4, 4)`` homogeneous transform taking
  camera-frame points to map-frame points, or ``(x, y, z, yaw, pitch[, roll])`` in metres and
  radians with ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (positive pitch tilts ``x`` down, toward
  ``-z``, as in ROS).
* **Voxel state**: ``uint8`` array of shape ``(z_voxels, H, W)`` over the 2D grid, indexed
  ``[iz, iy, ix]``; voxel ``iz`` covers heights ``[origin_z + iz * z_resolution,
  origin_z + (iz + 1) * z_resolution)``.  Codes as ``voxel_grid::VoxelStatus``:
  :data:`VOXEL_FREE` = 0, :data:`VOXEL_UNKNOWN` = 1, :data:`VOXEL_MARKED` = 2.
* **Camera Layer** (2D, binary, not probabilistic): ``uint8`` ``(H, W)`` with costmap_2d codes
  :data:`FREE` = 0, :data:`OCCUPIED` = 254 (``LETHAL_OBSTACLE``), :data:`UNKNOWN` = 255
  (``NO_INFORMATION``).

Deliberate deviations from costmap_2d, each small and documented where it happens: a clearing
ray whose end point lies beyond the far edge of the window (or above the voxel grid) is clipped
to just inside it and still clears, where costmap_2d drops the whole ray; the ObservationBuffer
height filter can optionally be skipped for clearing (``clear_all_heights``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int, UInt8

from jaxfusion import _validate as V
from jaxfusion.core.grid import Grid

#: voxel codes, as ``voxel_grid::VoxelStatus``
from jaxfusion.codes import VOXEL_FREE, VOXEL_MARKED, VOXEL_UNKNOWN
#: Camera Layer codes, as costmap_2d ``FREE_SPACE`` / ``LETHAL_OBSTACLE`` / ``NO_INFORMATION``
from jaxfusion.codes import FREE_COST as FREE, LETHAL as OCCUPIED, NO_INFORMATION as UNKNOWN

_BIG = 2.0**30


# ----------------------------------------------------------------------------------------------
# parameters and counts


class VoxelLayerParams(eqx.Module):
    """Parameters of the 3D voxel layer, as the costmap_2d ``VoxelLayer`` / observation source.

    All fields are static: they set shapes (``z_voxels``, the number of ray-trace steps from
    ``raytrace_range``) or are configuration.  Build with :func:`voxel_layer_params`, which
    checks them.

    Attributes:
        z_voxels: number of voxels along z (costmap_2d allows at most 16; any positive count
            is accepted here).
        z_resolution: voxel height in metres.
        origin_z: height (m) of the bottom of voxel 0.
        min_obstacle_height: points below this height (m, map frame) neither mark nor (unless
            ``clear_all_heights``) clear, as costmap_2d's ObservationBuffer.
        max_obstacle_height: points above this height (m) neither mark nor clear; clearing
            rays are cut at ``max_obstacle_height - 0.01`` m as ``VoxelLayer::raytraceFreespace``.
        obstacle_range: points at a distance >= this (m, 3D from the camera) do not mark.
        raytrace_range: clearing rays stop after ``ceil(raytrace_range / resolution)`` cells
            (costmap's ``cellDistance``), measured in map-cell coordinates.
        mark_threshold: a column is occupied when more than this many voxels are marked.
        unknown_threshold: a non-occupied column is unknown when more than this many of its
            voxels are unknown (costmap's ``unknown_threshold``; its 16-bit offset is already
            folded in).  A column never observed is always unknown.
        clear_all_heights: if True, points outside ``[min, max]_obstacle_height`` still cast
            clearing rays (useful to clear with floor returns); False is costmap_2d's behaviour.
    """

    z_voxels: int = eqx.field(static=True, default=10)
    z_resolution: float = eqx.field(static=True, default=0.2)
    origin_z: float = eqx.field(static=True, default=0.0)
    min_obstacle_height: float = eqx.field(static=True, default=0.0)
    max_obstacle_height: float = eqx.field(static=True, default=2.0)
    obstacle_range: float = eqx.field(static=True, default=2.5)
    raytrace_range: float = eqx.field(static=True, default=3.0)
    mark_threshold: int = eqx.field(static=True, default=0)
    unknown_threshold: int = eqx.field(static=True, default=15)
    clear_all_heights: bool = eqx.field(static=True, default=False)


def voxel_layer_params(*, z_voxels: int = 10, z_resolution: float = 0.2, origin_z: float = 0.0,
                       min_obstacle_height: float = 0.0, max_obstacle_height: float = 2.0,
                       obstacle_range: float = 2.5, raytrace_range: float = 3.0,
                       mark_threshold: int = 0, unknown_threshold: int = 15,
                       clear_all_heights: bool = False) -> VoxelLayerParams:
    """Build :class:`VoxelLayerParams`, checking every field (see its attributes for units).

    Raises:
        ValueError: naming the argument, for a non-positive count, resolution or range, a
            non-finite height, ``min_obstacle_height > max_obstacle_height`` or a negative
            threshold.
    """
    if isinstance(z_voxels, bool) or int(z_voxels) != z_voxels or int(z_voxels) <= 0:
        raise ValueError(f"z_voxels must be a positive int, got {z_voxels!r}")
    zr = V.positive("z_resolution", z_resolution)
    heights = {}
    for name, v in (("origin_z", origin_z), ("min_obstacle_height", min_obstacle_height),
                    ("max_obstacle_height", max_obstacle_height)):
        try:
            heights[name] = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a finite number, got {v!r}") from None
        if not math.isfinite(heights[name]):
            raise ValueError(f"{name} must be finite, got {v!r}")
    if heights["min_obstacle_height"] > heights["max_obstacle_height"]:
        raise ValueError(f"min_obstacle_height must be <= max_obstacle_height, got "
                         f"{min_obstacle_height!r} > {max_obstacle_height!r}")
    orng = V.positive("obstacle_range", obstacle_range)
    rrng = V.positive("raytrace_range", raytrace_range)
    for name, v in (("mark_threshold", mark_threshold), ("unknown_threshold", unknown_threshold)):
        if isinstance(v, bool) or int(v) != v or int(v) < 0:
            raise ValueError(f"{name} must be a non-negative int, got {v!r}")
    return VoxelLayerParams(z_voxels=int(z_voxels), z_resolution=zr, origin_z=heights["origin_z"],
                            min_obstacle_height=heights["min_obstacle_height"],
                            max_obstacle_height=heights["max_obstacle_height"],
                            obstacle_range=orng, raytrace_range=rrng,
                            mark_threshold=int(mark_threshold),
                            unknown_threshold=int(unknown_threshold),
                            clear_all_heights=bool(clear_all_heights))


class CameraCounts(eqx.Module):
    """What one :func:`update` did, as int32 scalars (or batches of them under ``vmap``).

    Attributes:
        n_valid: points with ``mask`` set and finite coordinates.
        n_nonfinite: points with ``mask`` set but a NaN or inf coordinate (dropped).
        n_marking: valid points that marked a voxel (within heights, range and the grid).
        n_clearing: clearing rays traced (0 when the camera is outside the voxel grid).
    """

    n_valid: Int[Array, ""]
    n_nonfinite: Int[Array, ""]
    n_marking: Int[Array, ""]
    n_clearing: Int[Array, ""]


def max_ray_visits(grid: Grid, params: VoxelLayerParams) -> int:
    """Static number of cells a clearing ray may visit: ``min(L + 1, max(W, H, D) - 1) + 1``
    with ``L = ceil(raytrace_range / resolution)``; a Bresenham line takes at most ``L + 1``
    major-axis steps under the range cut and at most ``max size - 1`` inside the grid."""
    cells = int(max(0.0, math.ceil(params.raytrace_range / grid.resolution)))
    h, w = grid.shape
    return min(cells + 1, max(w, h, params.z_voxels) - 1) + 1


# ----------------------------------------------------------------------------------------------
# frames


def pose_matrix(x, y, z, yaw, pitch, roll=0.0) -> Float[Array, "4 4"]:
    """Homogeneous ``(4, 4)`` float32 transform from camera to map frame.

    Args:
        x, y, z: camera position in the map frame (m).
        yaw, pitch, roll: radians; ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    f = jnp.float32
    cy, sy = jnp.cos(f(yaw)), jnp.sin(f(yaw))
    cp, sp = jnp.cos(f(pitch)), jnp.sin(f(pitch))
    cr, sr = jnp.cos(f(roll)), jnp.sin(f(roll))
    one, zero = jnp.ones((), jnp.float32), jnp.zeros((), jnp.float32)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, f(x)],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, f(y)],
        [-sp, cp * sr, cp * cr, f(z)],
        [zero, zero, zero, one],
    ]
    return jnp.stack([jnp.stack([jnp.asarray(v, jnp.float32) for v in r]) for r in rows])


def transform_points(pose: Float[Array, "4 4"], points: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """Apply a ``(4, 4)`` transform to ``(N, 3)`` points (m), elementwise (no dot), so that a
    NumPy reference doing the same float32 operations gets identical bits."""
    r = pose[:3, :3]
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    out = [r[i, 0] * px + r[i, 1] * py + r[i, 2] * pz + pose[i, 3] for i in range(3)]
    return jnp.stack(out, axis=-1)


def _depth_to_points_kernel(depth, fx, fy, cx, cy, stride):
    d = depth[::stride, ::stride].astype(jnp.float32)
    h, w = d.shape
    v = (jnp.arange(h, dtype=jnp.float32) * stride)[:, None]
    u = (jnp.arange(w, dtype=jnp.float32) * stride)[None, :]
    x_opt = (jnp.broadcast_to(u, (h, w)) - cx) * d / fx
    y_opt = (jnp.broadcast_to(v, (h, w)) - cy) * d / fy
    pts = jnp.stack([d, -x_opt, -y_opt], axis=-1).reshape(h * w, 3)  # camera: x fwd, y left, z up
    mask = ~(d <= 0.0)  # 0 (or negative) means "no return"; NaN/inf pass and are counted later
    return pts, mask.reshape(h * w)


_depth_to_points_jit = jax.jit(_depth_to_points_kernel, static_argnums=(5,))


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


def _check_cloud(points, mask, pname="points", mname="mask"):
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
    _check_cloud(points, mask)
    leaf = _leaf3(leaf_size)
    if isinstance(max_voxels, bool) or int(max_voxels) != max_voxels or int(max_voxels) < 1:
        raise ValueError(f"max_voxels must be an int >= 1, got {max_voxels!r}")
    inv = jnp.asarray([np.float32(1.0) / np.float32(v) for v in leaf], jnp.float32)
    return _voxel_downsample_jit(jnp.asarray(points, jnp.float32), jnp.asarray(mask), inv,
                                 int(max_voxels))


# ----------------------------------------------------------------------------------------------
# statistical outlier removal


def sor_kernel(points, mask, mean_k: int, std_mul, block: int = 256):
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
        neg, _ = lax.top_k(-d2, k)
        return jnp.sqrt(jnp.maximum(-neg[:, 1:], 0.0))  # drop the query point (distance 0)

    nd = lax.map(one_block, q).reshape(nb * block, k - 1)[:n]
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


_sor_jit = jax.jit(sor_kernel, static_argnums=(2, 4))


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
    _check_cloud(points, mask)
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
    return _sor_jit(jnp.asarray(points, jnp.float32), jnp.asarray(mask), int(mean_k),
                    jnp.float32(sm), 256)


# ----------------------------------------------------------------------------------------------
# the voxel layer


def init_voxels(grid: Grid, params: VoxelLayerParams) -> UInt8[Array, "D H W"]:
    """An all-unknown voxel state of shape ``(params.z_voxels,) + grid.shape``, uint8."""
    if grid.ndim != 2:
        raise ValueError(f"grid must be 2D, got shape {grid.shape}")
    return jnp.full((params.z_voxels,) + tuple(grid.shape), VOXEL_UNKNOWN, jnp.uint8)


def _cmin(t, x):
    """C++ ``std::min(t, x)``: ``x < t ? x : t`` (a NaN ``x`` leaves ``t``)."""
    return jnp.where(x < t, x, t)


def _cmax(a, y):
    """C++ ``std::max(a, y)``: ``a < y ? y : a``."""
    return jnp.where(a < y, y, a)


def ray_endpoints(grid: Grid, params: VoxelLayerParams, origin, points):
    """Clearing-ray geometry of ``VoxelLayer::raytraceFreespace``, in map-cell coordinates.

    Each end point is pulled back toward the sensor by two cells (``2 * resolution``), cut at
    ``max_obstacle_height - 0.01`` m above and at ``origin_z`` below, and clipped to the
    window's xy extent.  Deviation: the far edges (x, y and the top of the voxel grid) sit
    1e-3 cell inside the window, so that a ray leaving it clears up to its edge where
    costmap_2d drops the ray.

    Args:
        grid: 2D grid.
        params: layer parameters.
        origin: ``(3,)`` sensor position (m, map frame).
        points: ``(N, 3)`` end points (m, map frame), finite.

    Returns:
        ``(sensor, ends, sensor_ok, ends_ok)``: ``(3,)`` and ``(N, 3)`` float32 map-cell
        coordinates ``(x / res, y / res, z / z_res)`` relative to the grid corner; whether
        the sensor lies inside the voxel grid (no ray is traced otherwise); and whether each
        end point is finite.  Clipped end points are clamped into ``[0, size - 1e-3]`` cells
        so that a float32 ulp on a clipping plane cannot drop a ray.
    """
    f32 = jnp.float32
    r, rz = f32(grid.resolution), f32(params.z_resolution)
    gx, gy, gz = grid.origin[0], grid.origin[1], f32(params.origin_z)
    h, w = grid.shape
    ox, oy, oz = origin[0], origin[1], origin[2]
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    ax, ay, az = px - ox, py - oy, pz - oz
    dist = jnp.sqrt(ax * ax + ay * ay + az * az)
    ratio = (dist - f32(2.0) * r) / jnp.where(dist > 0, dist, f32(1.0))
    scaling = _cmax(f32(0.0), _cmin(f32(1.0), jnp.where(dist > 0, ratio, f32(0.0))))
    wx, wy, wz = scaling * ax + ox, scaling * ay + oy, scaling * az + oz
    a, b, c = wx - ox, wy - oy, wz - oz
    t = jnp.ones_like(a)
    max_h = f32(params.max_obstacle_height - 0.01)
    top = gz + f32(params.z_voxels - 1e-3) * rz
    t_hi = _cmax(f32(0.0), _cmin(t, (jnp.minimum(max_h, top) - oz) / c))
    t = jnp.where(wz > jnp.minimum(max_h, top), t_hi, jnp.where(wz < gz, _cmin(t, (gz - oz) / c), t))
    end_x = gx + f32(w - 1e-3) * r
    end_y = gy + f32(h - 1e-3) * r
    t = jnp.where(wx < gx, _cmin(t, (gx - ox) / a), t)
    t = jnp.where(wy < gy, _cmin(t, (gy - oy) / b), t)
    t = jnp.where(wx > end_x, _cmin(t, (end_x - ox) / a), t)
    t = jnp.where(wy > end_y, _cmin(t, (end_y - oy) / b), t)
    wx, wy, wz = ox + a * t, oy + b * t, oz + c * t
    size = (f32(w), f32(h), f32(params.z_voxels))

    def to_map(x, y, z):
        m = ((x - gx) / r, (y - gy) / r, (z - gz) / rz)
        ok = (x >= gx) & (y >= gy) & (z >= gz)
        ok = ok & (m[0] < size[0]) & (m[1] < size[1]) & (m[2] < size[2])
        return jnp.stack(m, axis=-1), ok

    sensor, sensor_ok = to_map(ox, oy, oz)
    # after clipping every end point lies in the grid up to rounding (it may sit a float32 ulp
    # outside a clipping plane, differently with or without FMA contraction), so clamp it in
    ends = (wx - gx) / r, (wy - gy) / r, (wz - gz) / rz
    ends = jnp.stack([jnp.clip(m, f32(0.0), sz - f32(1e-3)) for m, sz in zip(ends, size)], axis=-1)
    return sensor, ends, sensor_ok, jnp.all(jnp.isfinite(ends), axis=-1)


def bresenham_setup(start, ends, max_length: int):
    """Per-ray set-up of ``voxel_grid::VoxelGrid::raytraceLine`` (integer 3D Bresenham).

    Args:
        start: ``(3,)`` float32 map-cell coordinates of the sensor (>= 0).
        ends: ``(N, 3)`` float32 map-cell coordinates of the end points (>= 0).
        max_length: ``cellDistance(raytrace_range)`` in cells (static).

    Returns:
        ``(i0, ad, sg, steps)``: ``(3,)`` int32 start cell, ``(N, 3)`` int32 absolute cell
        differences and ``(N, 3)`` int32 step signs along ``(x, y, z)``, and ``(N,)`` int32
        number of major-axis steps ``min(int(scale * da), da)`` with ``scale = min(1,
        max_length / |end - start|)`` (the ray visits ``steps + 1`` cells).
    """
    i0 = jnp.floor(start).astype(jnp.int32)  # >= 0, so floor == C++ int()
    i1 = jnp.floor(ends).astype(jnp.int32)
    d = i1 - i0[None, :]
    ad = jnp.abs(d)
    sg = jnp.where(d > 0, 1, -1).astype(jnp.int32)
    diff = start[None, :] - ends
    dist = jnp.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2])
    scale = jnp.where(dist > 0, jnp.minimum(jnp.float32(1.0),
                                            jnp.float32(max_length) / jnp.where(dist > 0, dist, 1.0)),
                      jnp.float32(1.0))
    da = jnp.max(ad, axis=-1)  # the dominant axis moves |d| cells
    steps = jnp.minimum((scale * da.astype(jnp.float32)).astype(jnp.int32), da)
    return i0, ad, sg, steps


def bresenham_visits(i0, ad, sg, steps, n_visits: int, max_extent: int = 1 << 30):
    """Cells of each ray from :func:`bresenham_setup`, in closed form.

    After ``j`` major-axis steps an axis with difference ``db`` has moved
    ``(da // 2 + j * db) // da`` cells, which is exactly voxel_grid's error-accumulator loop
    (error starts at ``da / 2``, gains ``db`` per step, steps and loses ``da`` when >= ``da``);
    on the major axis it gives ``j``.  Ties between axes do not matter for the same reason.

    Args:
        i0, ad, sg, steps: from :func:`bresenham_setup` (``ad``, ``sg``: ``(N, 3)``).
        n_visits: static number of visit slots per ray (:func:`max_ray_visits`).
        max_extent: static bound on ``ad`` (the largest grid dimension); while
            ``max_extent * (n_visits + 1) < 2e6`` an exact float32 path replaces the slow
            integer division: the true quotient ``(a + 0.5) / da`` stays ``0.5 / da`` away from
            an integer and the float32 error is below ``(n_visits + 1) * 2e-7``.

    Returns:
        ``((ix, iy, iz), visit)``: three ``(N, n_visits)`` int32 arrays and ``(N, n_visits)``
        bool, True for the ``steps + 1`` visited cells (start cell first).
    """
    da = jnp.maximum(jnp.max(ad, axis=-1), 1)[:, None]
    half = da // 2
    if max_extent * (n_visits + 1) < 2_000_000:
        j = jnp.arange(n_visits, dtype=jnp.float32)[None, :]
        hf = half.astype(jnp.float32) + jnp.float32(0.5)
        inv = jnp.float32(1.0) / da.astype(jnp.float32)
        cells = tuple(i0[a] + sg[:, a:a + 1] * jnp.floor(
            (hf + j * ad[:, a:a + 1].astype(jnp.float32)) * inv).astype(jnp.int32) for a in range(3))
        visit = j <= steps[:, None].astype(jnp.float32)
    else:
        j = jnp.arange(n_visits, dtype=jnp.int32)[None, :]
        cells = tuple(i0[a] + sg[:, a:a + 1] * ((half + j * ad[:, a:a + 1]) // da) for a in range(3))
        visit = j <= steps[:, None]
    return cells, visit


def bresenham_cells(start, ends, max_length: int, n_visits: int, max_extent: int = 1 << 30):
    """Cells visited by ``voxel_grid::VoxelGrid::raytraceLine`` from ``start`` to each end
    (map-cell coordinates, see :func:`bresenham_setup`); returns ``((ix, iy, iz), visit)`` as
    :func:`bresenham_visits`."""
    i0, ad, sg, steps = bresenham_setup(start, ends, max_length)
    return bresenham_visits(i0, ad, sg, steps, n_visits, max_extent)


_RAY_CHUNK = 2048


def _clear_scatter(hit, i0, ad, sg, steps, shape, n_visits: int):
    """Set ``hit`` to 1 at every voxel visited by the rays (``steps < 0``: no ray).

    Visit indices are computed by a ``lax.scan`` over chunks of :data:`_RAY_CHUNK` rays and
    scattered once afterwards.  Both loop boundaries are there for speed on CPU: the per-ray
    set-up becomes a loop input, materialised once (a single fused ``(N, n_visits)`` loop
    makes XLA recompute the whole per-ray geometry at every visit), and the index array is a
    loop output, which XLA cannot fuse into the serial scatter loop.  Invalid visits go to
    the spare slot ``hit[-1]`` rather than out of bounds: XLA's CPU scatter is several times
    slower when many indices are dropped.
    """
    zd, h, w = shape
    n_cells = zd * h * w
    n = ad.shape[0]
    chunk = min(_RAY_CHUNK, n)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    per_ray = jnp.concatenate([ad, sg, steps[:, None]], axis=1)  # (N, 7) int32
    per_ray = jnp.concatenate([per_ray, jnp.full((pad, 7), -1, jnp.int32)])
    per_ray = per_ray.reshape(n_chunks, chunk, 7)

    strides = jnp.asarray([1.0, float(w), float(h * w)], jnp.float32)

    def body(acc, pr):
        cells, visit = bresenham_visits(i0, pr[:, 0:3], pr[:, 3:6], pr[:, 6], n_visits, max(shape))
        # flat index through a float32 dot (exact below 2**24 cells): XLA does not fuse a dot
        # into the scatter, so the index arithmetic runs vectorised instead of inside the
        # serial scatter loop
        if n_cells < 2**24:
            xyz = jnp.stack([c.astype(jnp.float32) for c in cells], axis=-1)
            flat = jnp.dot(xyz, strides, precision=lax.Precision.HIGHEST).astype(jnp.int32)
        else:
            flat = (cells[2] * h + cells[1]) * w + cells[0]
        idx = jnp.where(visit, jnp.clip(flat, 0, n_cells), n_cells).reshape(-1)
        return acc.at[idx].set(jnp.uint8(1), mode="promise_in_bounds"), None

    hit, _ = lax.scan(body, hit, per_ray)
    return hit


def update_kernel(voxels, grid: Grid, cloud, mask, pose, params: VoxelLayerParams):
    """Pure kernel of :func:`update` (``pose`` already a ``(4, 4)`` float32 transform)."""
    f32 = jnp.float32
    zd, h, w = voxels.shape
    n_cells = zd * h * w
    cloud = cloud.astype(f32)
    finite = jnp.all(jnp.isfinite(cloud), axis=-1)
    valid = mask & finite
    p_cam = jnp.where(valid[:, None], cloud, f32(0.0))
    pts = transform_points(pose, p_cam)
    origin = pose[:3, 3]
    z = pts[:, 2]
    in_heights = (z >= f32(params.min_obstacle_height)) & (z <= f32(params.max_obstacle_height))

    # marking (VoxelLayer::updateBounds): within heights and obstacle_range, z below the voxel
    # grid marks level 0
    dx, dy, dz = pts[:, 0] - origin[0], pts[:, 1] - origin[1], pts[:, 2] - origin[2]
    sq = dx * dx + dy * dy + dz * dz
    mark_ok = valid & in_heights & (sq < f32(params.obstacle_range) ** 2)
    gz = f32(params.origin_z)
    zm = jnp.where(z < gz, gz, z)
    gx, gy = grid.origin[0], grid.origin[1]
    mx = jnp.floor(jnp.clip((pts[:, 0] - gx) / f32(grid.resolution), -_BIG, _BIG)).astype(jnp.int32)
    my = jnp.floor(jnp.clip((pts[:, 1] - gy) / f32(grid.resolution), -_BIG, _BIG)).astype(jnp.int32)
    mz = jnp.floor(jnp.clip((zm - gz) / f32(params.z_resolution), -_BIG, _BIG)).astype(jnp.int32)
    inb = (mx >= 0) & (mx < w) & (my >= 0) & (my < h) & (mz >= 0) & (mz < zd)
    mark_ok = mark_ok & inb
    mark_idx = jnp.where(mark_ok, (mz * h + my) * w + mx, n_cells)

    # clearing (VoxelLayer::raytraceFreespace + VoxelGrid::clearVoxelLineInMap)
    clear_ok = valid if params.clear_all_heights else valid & in_heights
    sensor, ends, sensor_ok, ends_ok = ray_endpoints(grid, params, origin, pts)
    clear_ok = clear_ok & ends_ok & sensor_ok
    cells_max = int(max(0.0, math.ceil(params.raytrace_range / grid.resolution)))
    safe_sensor = jnp.where(sensor_ok, sensor, f32(0.0))
    safe_ends = jnp.where(clear_ok[:, None], ends, safe_sensor[None, :])
    i0, ad, sg, steps = bresenham_setup(safe_sensor, safe_ends, cells_max)
    steps = jnp.where(clear_ok, steps, -1)

    # marking wins over clearing within one frame: clear first, then mark; hit[-1] is a spare
    # slot for invalid entries
    hit = jnp.zeros((n_cells + 1,), jnp.uint8)
    hit = _clear_scatter(hit, i0, ad, sg, steps, voxels.shape, max_ray_visits(grid, params))
    hit = hit.at[mark_idx].set(jnp.uint8(2), mode="promise_in_bounds")
    hit = hit[:n_cells].reshape(voxels.shape)
    new = jnp.where(hit == 2, jnp.uint8(VOXEL_MARKED),
                    jnp.where(hit == 1, jnp.uint8(VOXEL_FREE), voxels))
    counts = CameraCounts(n_valid=jnp.sum(valid.astype(jnp.int32)),
                          n_nonfinite=jnp.sum((mask & ~finite).astype(jnp.int32)),
                          n_marking=jnp.sum(mark_ok.astype(jnp.int32)),
                          n_clearing=jnp.sum(clear_ok.astype(jnp.int32)))
    return new, counts


def camera_layer_kernel(voxels, params: VoxelLayerParams):
    """Pure kernel of :func:`camera_layer`."""
    n_marked = jnp.sum((voxels == VOXEL_MARKED).astype(jnp.int32), axis=0)
    n_unknown = jnp.sum((voxels == VOXEL_UNKNOWN).astype(jnp.int32), axis=0)
    unknown = (n_unknown > params.unknown_threshold) | (n_unknown == voxels.shape[0])
    return jnp.where(n_marked > params.mark_threshold, jnp.uint8(OCCUPIED),
                     jnp.where(unknown, jnp.uint8(UNKNOWN), jnp.uint8(FREE)))


_update_jit = eqx.filter_jit(update_kernel)
_camera_layer_jit = eqx.filter_jit(camera_layer_kernel)


def _check_voxels(voxels, grid: Grid, params: VoxelLayerParams):
    if not isinstance(grid, Grid) or grid.ndim != 2:
        raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
    want = (params.z_voxels,) + tuple(grid.shape)
    if tuple(np.shape(voxels)) != want:
        raise ValueError(f"voxels must have shape {want} (z_voxels, H, W), got {np.shape(voxels)}")
    dt = getattr(voxels, "dtype", None)
    if dt is None or np.dtype(dt) != np.uint8:
        raise ValueError(f"voxels must be uint8, got dtype {dt}")


def as_pose_matrix(pose) -> Float[Array, "4 4"]:
    """Return ``pose`` as a ``(4, 4)`` float32 transform, checking it.

    Args:
        pose: ``(4, 4)`` camera-to-map transform, or ``(5,)`` ``(x, y, z, yaw, pitch)`` or
            ``(6,)`` ``(x, y, z, yaw, pitch, roll)`` in metres and radians.

    Raises:
        ValueError: naming ``pose``, for another shape or a NaN / inf entry.
    """
    shp = tuple(np.shape(pose))
    if shp not in ((4, 4), (5,), (6,)):
        raise ValueError(f"pose must have shape (4, 4), (5,) or (6,), got {shp}")
    V.array("pose", pose, shape=shp, finite=True)
    p = jnp.asarray(pose, jnp.float32)
    if shp == (4, 4):
        return p
    return pose_matrix(*[p[i] for i in range(shp[0])])


def update(voxels, grid: Grid, cloud, mask, pose, params: VoxelLayerParams):
    """One depth frame into the voxel layer, as costmap_2d ``VoxelLayer::updateBounds``.

    Clearing: from the camera to each valid point within the obstacle heights (all valid
    points with ``clear_all_heights``), a ray with the geometry of :func:`ray_endpoints` is
    traced with the integer 3D Bresenham of ``voxel_grid`` (one cell per major-axis step, at
    most ``ceil(raytrace_range / resolution)`` steps) and every visited voxel becomes free;
    no ray is traced when the camera lies outside the voxel grid.  Marking: each valid point
    with ``min_obstacle_height <= z <= max_obstacle_height`` and distance to the camera
    ``< obstacle_range`` marks its voxel (points below ``origin_z`` mark level 0).  Marking
    wins over clearing within one frame; each voxel changes at most once per frame.  A blind
    frame (no valid points) returns ``voxels`` unchanged.  NaN / inf points are dropped and
    counted.  Jitted; shapes are static (``N``, the grid, ``z_voxels``, ``raytrace_range``).

    Args:
        voxels: ``(z_voxels, H, W)`` uint8 voxel codes (:data:`VOXEL_FREE`,
            :data:`VOXEL_UNKNOWN`, :data:`VOXEL_MARKED`), from :func:`init_voxels`.
        grid: the 2D grid (``H, W``, resolution in m, traceable origin).
        cloud: ``(N, 3)`` points in the camera frame (m; x forward, y left, z up), padded.
        mask: ``(N,)`` bool, True for real points.
        pose: camera pose in the map frame, see :func:`as_pose_matrix`.
        params: :class:`VoxelLayerParams`.

    Returns:
        ``(voxels, counts)``: the new ``(z_voxels, H, W)`` uint8 state and
        :class:`CameraCounts`.

    Raises:
        ValueError: naming the argument, for voxels of the wrong shape or dtype, a grid that
            is not 2D, a cloud not ``(N, 3)``, a mask not ``(N,)`` bool, or a pose of the
            wrong shape or containing NaN / inf.
    """
    if not isinstance(params, VoxelLayerParams):
        raise ValueError(f"params must be VoxelLayerParams, got {type(params).__name__}")
    _check_voxels(voxels, grid, params)
    _check_cloud(cloud, mask, "cloud", "mask")
    T = as_pose_matrix(pose)
    return _update_jit(voxels, grid, jnp.asarray(cloud, jnp.float32), jnp.asarray(mask), T, params)


def camera_layer(voxels, params: VoxelLayerParams) -> UInt8[Array, "H W"]:
    """Project voxel columns into the binary 2D Camera Layer, as ``VoxelGrid::getVoxelColumn``.

    A column is :data:`OCCUPIED` when more than ``mark_threshold`` of its voxels are marked;
    otherwise :data:`UNKNOWN` when more than ``unknown_threshold`` are unknown or when it was
    never observed (all unknown: costmap_2d never touches such a cell); otherwise :data:`FREE`.

    Args:
        voxels: ``(z_voxels, H, W)`` uint8 voxel codes.
        params: :class:`VoxelLayerParams`.

    Returns:
        ``(H, W)`` uint8 codes 0 (free), 254 (occupied), 255 (unknown), indexed ``[iy, ix]``.

    Raises:
        ValueError: for voxels that are not ``(z_voxels, H, W)`` uint8.
    """
    shp = tuple(np.shape(voxels))
    if len(shp) != 3 or shp[0] != params.z_voxels:
        raise ValueError(f"voxels must have shape ({params.z_voxels}, H, W), got {shp}")
    dt = getattr(voxels, "dtype", None)
    if dt is None or np.dtype(dt) != np.uint8:
        raise ValueError(f"voxels must be uint8, got dtype {dt}")
    return _camera_layer_jit(voxels, params)


__all__ = ["VOXEL_FREE", "VOXEL_UNKNOWN", "VOXEL_MARKED", "FREE", "OCCUPIED", "UNKNOWN",
           "VoxelLayerParams", "voxel_layer_params", "CameraCounts", "max_ray_visits",
           "pose_matrix", "transform_points", "as_pose_matrix", "depth_to_points", "keep_frame",
           "voxel_downsample", "voxel_downsample_kernel", "statistical_outlier_removal",
           "sor_kernel", "init_voxels", "ray_endpoints", "bresenham_setup",
           "bresenham_visits", "bresenham_cells", "update_kernel",
           "update", "camera_layer_kernel", "camera_layer"]
