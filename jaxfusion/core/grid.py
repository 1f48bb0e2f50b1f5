"""Grid storage and coordinates: 2D and 3D regular grids with a movable origin.

Conventions (as ROS costmap_2d / nav_msgs/OccupancyGrid):

* ``origin`` is the world position (m) of the *outer corner* of cell 0, so cell ``i`` along an
  axis covers ``[origin + i * resolution, origin + (i + 1) * resolution)`` and its centre is at
  ``origin + (i + 0.5) * resolution``.
* 2D arrays are indexed ``[iy, ix]`` (rows along y); 3D arrays ``[iz, iy, ix]``.
* Cell indices are returned in ``(ix, iy[, iz])`` order together with an in-bounds mask;
  conversions never raise inside ``jit``.  Out-of-bounds indices are still computed (they may be
  negative or past the end) so that callers can clip or drop them explicitly.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxfusion import _validate as V

MAX_GRID_CELLS = 2**31 - 1  # cells a grid can hold: its flat cell indices are int32


class Grid(eqx.Module):
    """A regular grid with a static shape and resolution and a (traceable) origin.

    Attributes:
        origin: ``(ndim,)`` float32, world position in metres of the corner of cell 0, in
            ``(x, y[, z])`` order.  Traceable, so a rolling window can move it inside ``jit``.
        resolution: cell edge length in metres (static).
        shape: array shape, ``(H, W)`` for 2D or ``(D, H, W)`` for 3D (static), i.e. the
            number of cells along ``(y, x)`` or ``(z, y, x)``.
    """

    origin: Float[Array, " ndim"]
    resolution: float = eqx.field(static=True)
    shape: tuple[int, ...] = eqx.field(static=True)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size_xyz(self) -> tuple[int, ...]:
        """Number of cells along ``(x, y[, z])``."""
        return tuple(reversed(self.shape))

    @property
    def extent(self) -> tuple[float, ...]:
        """Edge lengths in metres along ``(x, y[, z])``."""
        return tuple(n * self.resolution for n in self.size_xyz)


def make_grid(origin, resolution: float, shape) -> Grid:
    """Build a 2D or 3D :class:`Grid`, checking the arguments.

    Args:
        origin: ``(2,)`` or ``(3,)`` world position (m) of the corner of cell 0, ``(x, y[, z])``.
        resolution: cell size in metres, > 0.
        shape: ``(H, W)`` or ``(D, H, W)`` cell counts.

    Raises:
        ValueError: naming the argument, for a non-positive resolution, a bad shape, a shape
            of more than ``MAX_GRID_CELLS`` (2**31 - 1) cells, or an origin whose length does not
            match the shape.
    """
    res = V.positive("resolution", resolution)
    ndim = len(tuple(shape)) if hasattr(shape, "__len__") else -1
    if ndim not in (2, 3):
        raise ValueError(f"shape must be (H, W) or (D, H, W), got {shape!r}")
    shp = V.shape_tuple("shape", shape, ndim)
    n = math.prod(shp)
    if n > MAX_GRID_CELLS:
        raise ValueError(f"shape {shp} holds {n:.3g} cells, more than the {MAX_GRID_CELLS:.3g} a grid can index "
                         f"(int32 flat indices); use coarser cells (a larger resolution than {res:g} m) or a "
                         f"smaller extent")
    o = V.array("origin", origin, shape=(ndim,), finite=True)
    return Grid(origin=jnp.asarray(o, jnp.float32), resolution=res, shape=shp)


def grid_2d(width_m: float, height_m: float, resolution: float, origin=(0.0, 0.0)) -> Grid:
    """A 2D grid covering ``width_m`` x ``height_m`` metres (rounded to whole cells)."""
    res = V.positive("resolution", resolution)
    w = int(round(V.positive("width_m", width_m) / res))
    h = int(round(V.positive("height_m", height_m) / res))
    return make_grid(origin, res, (h, w))


def world_to_cell(grid: Grid, points: Float[Array, "... ndim"]) -> tuple[Int[Array, "... ndim"], Bool[Array, "..."]]:
    """Map world points (m) to integer cell indices ``(ix, iy[, iz])`` and an in-bounds mask.

    Uses ``floor`` so that points just left of the origin map to index -1 (out of bounds), never
    to cell 0.  NaN coordinates are out of bounds.
    """
    p = jnp.asarray(points, jnp.float32)
    o = jnp.reshape(grid.origin, (1,) * (p.ndim - 1) + (grid.ndim,))
    g = (p - o) / jnp.float32(grid.resolution)
    finite = jnp.all(jnp.isfinite(g), axis=-1)
    g = jnp.where(jnp.isfinite(g), g, -1.0)
    g = jnp.clip(g, -2.0**30, 2.0**30)
    idx = jnp.floor(g).astype(jnp.int32)
    size = jnp.asarray(grid.size_xyz, jnp.int32).reshape((1,) * (p.ndim - 1) + (grid.ndim,))
    inb = jnp.all((idx >= 0) & (idx < size), axis=-1) & finite
    return idx, inb


def flat_index(grid: Grid, idx: Int[Array, "... ndim"]) -> Int[Array, "..."]:
    """Row-major flat index of cells ``(ix, iy[, iz])`` into an array of ``grid.shape``."""
    sx = grid.size_xyz
    if grid.ndim == 2:
        return idx[..., 1] * sx[0] + idx[..., 0]
    return (idx[..., 2] * sx[1] + idx[..., 1]) * sx[0] + idx[..., 0]


def cell_centres(grid: Grid) -> Float[Array, "*shape ndim"]:
    """World coordinates (m) of every cell centre, shape ``grid.shape + (ndim,)``, ``(x, y[, z])``."""
    axes = [grid.origin[d] + (jnp.arange(n, dtype=jnp.float32) + 0.5) * grid.resolution
            for d, n in enumerate(grid.size_xyz)]
    mesh = jnp.meshgrid(*reversed(axes), indexing="ij")  # arrays indexed [z,] y, x
    return jnp.stack(list(reversed(mesh)), axis=-1)


def shift_cells(data: Array, shift, fill) -> Array:
    """Shift ``data`` so that new cell ``i`` holds old cell ``i + shift`` (per axis, in
    ``(x, y[, z])`` order); cells with no old counterpart become ``fill``.

    ``shift`` may be traced: the output shape is static.  Works on trailing grid axes, so a
    leading batch or channel axis is allowed.
    """
    shift = jnp.asarray(shift, jnp.int32)
    nd = shift.shape[0]
    if nd == 2:
        return _shift_cells_2d(data, shift, fill)
    out = data
    for d in range(nd):  # static loop over axes (2 or 3), not over cells
        axis = data.ndim - 1 - d
        n = data.shape[axis]
        s = shift[d]
        out = jnp.roll(out, -s, axis=axis)
        ar = jnp.arange(n, dtype=jnp.int32) + s
        ok = (ar >= 0) & (ar < n)
        bshape = [1] * data.ndim
        bshape[axis] = n
        out = jnp.where(ok.reshape(bshape), out, jnp.asarray(fill, out.dtype))
    return out


def _shift_cells_2d(data: Array, shift, fill) -> Array:
    """:func:`shift_cells` over the trailing ``(H, W)`` axes as one shift of the flattened
    plane (a single contiguous dynamic slice of a padded copy) plus a column mask.  Rows moved
    off the plane read the padding; columns that would wrap into a neighbouring row are masked.
    Several times faster than two ``roll`` + mask passes, and under ``vmap`` it stays a
    gather of whole planes rather than of single cells."""
    H, W = data.shape[-2:]
    lead = data.shape[:-2]
    sx = jnp.clip(shift[0], -W, W)
    sy = jnp.clip(shift[1], -H, H)
    fill_v = jnp.asarray(fill, data.dtype)
    flat = data.reshape(lead + (H * W,))
    padded = jnp.pad(flat, [(0, 0)] * len(lead) + [(H * W + W, H * W + W)], constant_values=fill_v)
    out = jax.lax.dynamic_slice_in_dim(padded, H * W + W + sy * W + sx, H * W, axis=-1).reshape(data.shape)
    col = jnp.arange(W, dtype=jnp.int32) + sx
    return jnp.where((col >= 0) & (col < W), out, fill_v)


def recentre(grid: Grid, data: Array, new_origin, fill) -> tuple[Grid, Array]:
    """Move a rolling window to ``new_origin`` with costmap_2d semantics.

    As ``Costmap2D::updateOrigin``: the shift in cells is ``int((new - old) / resolution)``
    (truncated toward zero), so the new origin is the old one moved by whole cells; content in
    the overlap keeps its world position; cells newly exposed become ``fill`` (unknown).
    Pure and jittable with a data-dependent shift.

    Args:
        grid: current grid.
        data: array whose trailing axes are ``grid.shape`` (leading axes allowed).
        new_origin: ``(ndim,)`` desired world origin (m).
        fill: value for newly exposed cells.

    Returns:
        ``(new_grid, new_data)``.
    """
    want = jnp.asarray(new_origin, jnp.float32)
    q = (want - grid.origin) / jnp.float32(grid.resolution)
    # a 1e-4-cell nudge away from zero so that float32 rounding of an exact multiple of the
    # resolution (0.3 / 0.03 = 9.9999...) does not truncate one cell short
    cells = jnp.trunc(q + jnp.sign(q) * 1e-4).astype(jnp.int32)
    new_grid = Grid(origin=grid.origin + cells.astype(jnp.float32) * jnp.float32(grid.resolution),
                    resolution=grid.resolution, shape=grid.shape)
    return new_grid, shift_cells(data, cells, fill)


def recentre_on(grid: Grid, data: Array, centre, fill) -> tuple[Grid, Array]:
    """Recentre a rolling window so that world point ``centre`` (m) lies at its middle."""
    c = jnp.asarray(centre, jnp.float32)
    half = jnp.asarray(grid.extent, jnp.float32) / 2.0
    return recentre(grid, data, c - half, fill)


__all__ = ["Grid", "make_grid", "grid_2d", "world_to_cell", "flat_index", "cell_centres",
           "shift_cells", "recentre", "recentre_on"]
