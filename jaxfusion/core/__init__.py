"""The mapping core, shared by the indoor and the underwater pipelines.

One module per stage, in pipeline order:

* :mod:`~jaxfusion.core.grid`: grid storage and coordinates (:class:`Grid`, ``world_to_cell``).
* :mod:`~jaxfusion.core.beams`: range readings and their REP-117 rules (:class:`Beams`).
* :mod:`~jaxfusion.core.models`: inverse sensor models as ``equinox.Module``s.
* :mod:`~jaxfusion.core.raster2d` / :mod:`~jaxfusion.core.raster3d`: which cells a cone
  touches (static windows sized from the maximum range, field of view and resolution).
* :mod:`~jaxfusion.core.update`: the log-odds update (add, then clamp; each cell at most once
  per beam).

The names below are the core's public face; the raster and update modules also hold the
kernels' internals (``prepare``, ``run_buffer``, ``scatter_runs``, ...), importable from their
modules for tests and for new pipelines, and not part of the stable API.
"""

from jaxfusion.core.beams import Beams, ReadingCounts, classify_readings, count_kinds, make_beams, sanitise_beams
from jaxfusion.core.grid import Grid, cell_centres, make_grid, world_to_cell
from jaxfusion.core.models import (
    ForouherGaussian,
    LeeSonarModel,
    Nav2RangeModel,
    SensorModel,
    TextbookModel,
    check_model,
)
from jaxfusion.core.raster2d import Raster, rasterise
from jaxfusion.core.raster3d import Raster3D, rasterise_3d
from jaxfusion.core.update import (
    UpdateConfig,
    empty_logodds,
    expit,
    integrate_batched,
    integrate_sequential,
    logit,
    make_config,
    stack_models,
)

__all__ = ["Beams", "ReadingCounts", "classify_readings", "count_kinds", "make_beams", "sanitise_beams", "Grid", "cell_centres",
           "make_grid", "world_to_cell", "ForouherGaussian", "LeeSonarModel", "Nav2RangeModel", "SensorModel",
           "TextbookModel", "check_model", "Raster", "rasterise", "Raster3D", "rasterise_3d", "UpdateConfig",
           "empty_logodds", "expit", "integrate_batched", "integrate_sequential", "logit", "make_config",
           "stack_models"]
