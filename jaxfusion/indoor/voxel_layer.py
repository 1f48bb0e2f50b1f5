"""The depth camera's 3D voxel layer and its binary 2D camera layer (Forouher et al., Fig. 6, step 4).

Step 4 of Fig. 6 of Forouher et al., "Sensor Fusion of Depth Camera and Ultrasound Data for
Obstacle Detection and Robot Navigation": a 3D voxel layer as ROS costmap_2d ``VoxelLayer``,
with ray-trace clearing by the integer 3D Bresenham of ``voxel_grid::VoxelGrid::raytraceLine``,
marking of end points, and the projection of the voxel columns into the binary 2D *camera
layer* (:func:`update`, :func:`camera_layer`).  Steps 1-3 (down-sampling, outlier removal) are
:mod:`jaxfusion.indoor.preprocess`.

Frames and units:

* **Camera frame** (the frame of ``cloud``): metres, ``x`` forward (along the optical axis),
  ``y`` left, ``z`` up, as ROS body frames (REP 103).
* **Pose**: the camera pose in the map frame, a ``(4, 4)`` homogeneous transform taking
  camera-frame points to map-frame points, or ``(x, y, z, yaw, pitch[, roll])`` in metres and
  radians (:func:`jaxfusion.frames.as_pose_matrix`).
* **Voxel state**: ``uint8`` array of shape ``(z_voxels, H, W)`` over the 2D grid, indexed
  ``[iz, iy, ix]``; voxel ``iz`` covers heights ``[origin_z + iz * z_resolution,
  origin_z + (iz + 1) * z_resolution)``.  Codes :class:`jaxfusion.codes.Voxel`, as
  ``voxel_grid::VoxelStatus``: ``VOXEL_FREE`` = 0, ``VOXEL_UNKNOWN`` = 1, ``VOXEL_MARKED`` = 2.
* **Camera layer** (2D, binary, not probabilistic): ``uint8`` ``(H, W)`` with the costmap_2d
  codes of :class:`jaxfusion.codes.Cost`: ``FREE_COST`` = 0, ``LETHAL`` = 254,
  ``NO_INFORMATION`` = 255.

Deliberate deviations from costmap_2d, each small and documented where it happens: a clearing
ray whose end point lies beyond the far edge of the window (or above the voxel grid) is clipped
to just inside it and still clears, where costmap_2d drops the whole ray; the ObservationBuffer
height filter can optionally be skipped for clearing (``clear_all_heights``).

Jit convention: :func:`update` and :func:`camera_layer` check their arguments on the host (a
``ValueError`` naming the argument) and then call a module-level ``eqx.filter_jit`` of their
pure, un-jitted kernels :func:`update_kernel` and :func:`camera_layer_kernel`, which callers use
inside their own ``jit`` (the fusion step).  The geometry stages (:func:`ray_endpoints`, the
Bresenham functions) are pure and un-jitted.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Int, UInt8

from jaxfusion import _validate as V
from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION, VOXEL_FREE, VOXEL_MARKED, VOXEL_UNKNOWN
from jaxfusion.core.grid import Grid
from jaxfusion.frames import as_pose_matrix, transform_points
from jaxfusion.indoor.preprocess import check_cloud

_BIG = 2.0**30  # coordinates are clipped to +-2**30 before flooring to int32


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


_RAY_CHUNK = 512  # packed rays per step of the clearing loop (512 x n_visits slots fit in L2)


def _longest_per_end_cell(key, steps, n_cells: int, n_visits: int, one_scatter: bool | None = None):
    """True for one ray per end cell ``key``: the longest (``steps``), the first of equals;
    ``steps < 0`` (no ray) never.  One scatter-max of ``steps * n + (n - 1 - ray)`` where that
    fits int32 (``one_scatter`` None: decide by that; the tests force either path), else a
    scatter-max of the steps and a scatter-min of the rays."""
    n = steps.shape[0]
    ray = jnp.arange(n, dtype=jnp.int32)
    ok = steps >= 0
    if one_scatter is None:
        one_scatter = (n_visits + 2) * n < 2**31 - 1  # steps <= n_visits - 1 (max_ray_visits)
    if one_scatter:
        val = jnp.where(ok, jnp.minimum(steps, n_visits) * n + (n - 1 - ray), -1)
        best = jnp.full((n_cells + 1,), -1, jnp.int32).at[key].max(val, mode="promise_in_bounds")
        return ok & (best[key] == val)
    longest = jnp.full((n_cells + 1,), -1, jnp.int32).at[key].max(steps, mode="promise_in_bounds")
    is_long = ok & (longest[key] == steps)
    first = jnp.full((n_cells + 1,), n, jnp.int32).at[jnp.where(is_long, key, n_cells)].min(
        ray, mode="promise_in_bounds")
    return is_long & (first[key] == ray)


def _ray_coefficients(i0, ad, sg, steps, strides):
    """Per-ray float32 coefficients of the flat cell index after ``j`` major-axis steps,
    ``base + sum_a c_a * floor(j * s_a + o)``, and the steps: ``(N, 9)`` float32 columns
    ``base, c_x, s_x, c_y, s_y, c_z, s_z, o, steps``.

    An axis with difference ``db`` has moved ``(da // 2 + j db) // da = floor(((da // 2 + 0.5)
    + j db) / da)`` cells (the + 0.5 keeps the quotient ``0.5 / da`` away from an integer);
    with ``s = db * fl(1 / da)`` and ``o = (da // 2 + 0.5) * fl(1 / da)`` in float32 (each
    within ``1.2e-7`` of the true value, both <= 1), ``j s + o`` is off by less than about
    ``(j + 1) * 2.4e-7`` (those two errors and the roundings of the product and the sum), under
    the ``0.5 / da`` margin while ``max_extent * (n_visits + 1) < 2e6``.  The flat index sums
    integers below ``2**24``, exact in float32 in any order."""
    f32 = jnp.float32
    da_i = jnp.max(ad, axis=-1)
    da = jnp.maximum(da_i, 1).astype(f32)
    inv = f32(1.0) / da
    o = ((da_i // 2).astype(f32) + f32(0.5)) * inv
    coef = sg.astype(f32) * strides[None, :]  # signed stride per axis
    s = ad.astype(f32) * inv[:, None]
    base = jnp.broadcast_to(jnp.sum(i0.astype(f32) * strides), da.shape)
    return jnp.stack([base, coef[:, 0], s[:, 0], coef[:, 1], s[:, 1], coef[:, 2], s[:, 2], o,
                      steps.astype(f32)], axis=1)


def _clear_scatter(hit, i0, ad, sg, steps, shape, n_visits: int, float_path: bool | None = None,
                   one_scatter: bool | None = None):
    """Set ``hit`` to 1 at every voxel visited by the rays (``steps < 0``: no ray).

    A ray's cells depend only on its end cell (``ad``, ``sg``) and its step count, and a ray
    with fewer steps to the same end cell visits a prefix of the longer one's cells; so only
    the longest ray to each end cell is traced (one per cell, the first on ties), packed to
    the front (a frame's 18,000 voxel-grid points of ``benchmarks/bench_step.py`` end in 4,263
    cells).  Visit indices are computed by a loop over chunks of :data:`_RAY_CHUNK` packed
    rays, as many chunks as there are rays left, and scattered chunk by chunk.  The loop
    boundary is there for speed on CPU: the per-ray set-up becomes a loop input, materialised
    once.  Where float32 is exact (:func:`_ray_coefficients`) each visit's flat index is a
    float32 expression of ``j``, one multiply-add and floor per axis (before: an ``(R, V, 3)``
    stack of int32 cells and a float32 dot, 1.5x slower), behind an optimisation barrier so
    that XLA does not fuse it into the serial scatter loop (a choice of the major axis to skip
    its floor compiled 0.3 s slower and ran no faster); else the
    integer Bresenham of :func:`bresenham_visits`.  Invalid visits go to the spare slot
    ``hit[-1]`` rather than out of bounds: XLA's CPU scatter is several times slower when many
    indices are dropped.  ``float_path`` / ``one_scatter`` None choose by the shapes (the tests
    force each path).
    """
    zd, h, w = shape
    n_cells = zd * h * w
    n = ad.shape[0]
    i1 = i0[None, :] + sg * ad
    key = jnp.where(steps >= 0, (i1[:, 2] * h + i1[:, 1]) * w + i1[:, 0], n_cells)
    keep = _longest_per_end_cell(key, steps, n_cells, n_visits, one_scatter)
    n_keep = jnp.sum(keep.astype(jnp.int32))
    chunk = min(_RAY_CHUNK, n)
    n_chunks = -(-n // chunk)
    dst = jnp.where(keep, jnp.cumsum(keep.astype(jnp.int32)) - 1, n_chunks * chunk)
    fast = max(shape) * (n_visits + 1) < 2_000_000 and n_cells < 2**23 if float_path is None else float_path
    strides = jnp.asarray([1.0, float(w), float(h * w)], jnp.float32)
    if fast:
        per_ray = _ray_coefficients(i0, ad, sg, steps, strides)
        # empty slots: steps -1, so no visit
        packed = jnp.zeros((n_chunks * chunk, 9), jnp.float32).at[:, 8].set(-1.0)
        packed = packed.at[dst].set(per_ray, mode="drop")
    else:
        per_ray = jnp.concatenate([ad, sg, steps[:, None]], axis=1)  # (N, 7) int32
        packed = jnp.full((n_chunks * chunk, 7), -1, jnp.int32).at[dst].set(per_ray, mode="drop")

    def body(c, acc):
        pr = lax.dynamic_slice_in_dim(packed, c * chunk, chunk)
        if fast:
            j = jnp.arange(n_visits, dtype=jnp.float32)[None, :]
            col = [pr[:, k:k + 1] for k in range(9)]
            flat = col[0] + sum(col[c] * jnp.floor(j * col[c + 1] + col[7]) for c in (1, 3, 5))
            visit = j <= col[8]
            idx = jnp.where(visit, jnp.clip(flat, 0.0, float(n_cells)), float(n_cells)).astype(jnp.int32)
        else:
            cells, visit = bresenham_visits(i0, pr[:, 0:3], pr[:, 3:6], pr[:, 6], n_visits, max(shape))
            flat = (cells[2] * h + cells[1]) * w + cells[0]
            idx = jnp.where(visit, jnp.clip(flat, 0, n_cells), n_cells)
        idx = lax.optimization_barrier(idx.reshape(-1))
        return acc.at[idx].set(jnp.uint8(1), mode="promise_in_bounds")

    return lax.fori_loop(0, (n_keep + chunk - 1) // chunk, body, hit)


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
    return jnp.where(n_marked > params.mark_threshold, jnp.uint8(LETHAL),
                     jnp.where(unknown, jnp.uint8(NO_INFORMATION), jnp.uint8(FREE_COST)))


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
        voxels: ``(z_voxels, H, W)`` uint8 voxel codes (``VOXEL_FREE``, ``VOXEL_UNKNOWN``,
            ``VOXEL_MARKED``), from :func:`init_voxels`.
        grid: the 2D grid (``H, W``, resolution in m, traceable origin).
        cloud: ``(N, 3)`` points in the camera frame (m; x forward, y left, z up), padded.
        mask: ``(N,)`` bool, True for real points.
        pose: camera pose in the map frame, see :func:`jaxfusion.frames.as_pose_matrix`.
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
    check_cloud(cloud, mask, "cloud", "mask")
    T = as_pose_matrix(pose)
    return _update_jit(voxels, grid, jnp.asarray(cloud, jnp.float32), jnp.asarray(mask), T, params)


def camera_layer(voxels, params: VoxelLayerParams) -> UInt8[Array, "H W"]:
    """Project voxel columns into the binary 2D Camera Layer, as ``VoxelGrid::getVoxelColumn``.

    A column is ``LETHAL`` when more than ``mark_threshold`` of its voxels are marked;
    otherwise ``NO_INFORMATION`` when more than ``unknown_threshold`` are unknown or when it
    was never observed (all unknown: costmap_2d never touches such a cell); otherwise
    ``FREE_COST``.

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


__all__ = ["VoxelLayerParams", "voxel_layer_params", "CameraCounts", "max_ray_visits", "init_voxels", "ray_endpoints",
           "bresenham_setup", "bresenham_visits", "bresenham_cells", "update_kernel", "update", "camera_layer_kernel",
           "camera_layer"]
