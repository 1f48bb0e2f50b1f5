"""jaxfusion: occupancy-grid mapping from ultrasound and sonar, fused with depth cameras, in JAX."""

from ._grid import (Grid, cell_centres, flat_index, grid_2d, make_grid, recentre, recentre_on,
                    shift_cells, world_to_cell)

__version__ = "0.1.0"
