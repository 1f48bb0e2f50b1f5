"""Array type aliases used across jaxfusion (shapes in the strings, units in the docs)."""

from jaxtyping import Array, Bool, Float, Int, UInt8

#: A 2D field over a grid, indexed ``[iy, ix]`` (rows along y, columns along x).
Map2D = Float[Array, "H W"]
#: A 3D field over a grid, indexed ``[iz, iy, ix]``.
Map3D = Float[Array, "D H W"]
#: Float32 log-odds of occupancy.
LogOdds = Float[Array, "..."]
#: A batch of scalars, one per beam.
PerBeam = Float[Array, " B"]
Mask = Bool[Array, "..."]
Index = Int[Array, "..."]
Cost = UInt8[Array, "H W"]

__all__ = ["Map2D", "Map3D", "LogOdds", "PerBeam", "Mask", "Index", "Cost"]
