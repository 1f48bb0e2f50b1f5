"""jaxfusion: occupancy-grid mapping from ultrasound and sonar, fused with depth cameras, in JAX.

The public API is re-exported here name by name; the modules behind it are private and follow
the pipeline: ``_grid`` (storage and coordinates), ``_beams`` (readings and their rules),
``_raster`` (which cells a beam touches), ``_models`` (inverse sensor models), ``_update``
(log-odds updates).
"""

from . import _xla_flags  # first: XLA flags must be set before JAX starts its CPU backend
from ._beams import (HIT, IGNORED, KIND_NAMES, NO_ECHO, TOO_CLOSE, Beams, ReadingCounts,
                     classify_readings, count_kinds, make_beams)
from ._fusion import (FREE_COST, LETHAL, NO_INFORMATION, FusionParams, FusionState, MergedMap, Observation, StepInfo, beams_from_mounts,
                      fusion_params, init_state, make_observation, merge, merged, merged_jit,
                      neighbour_filter, run, step, step_jit, step_many)
from ._grid import (Grid, cell_centres, flat_index, grid_2d, make_grid, recentre, recentre_on,
                    shift_cells, world_to_cell)
from ._models import (ForouherGaussian, LeeSonarModel, Nav2RangeModel, SensorModel, TextbookModel,
                      check_model)
from ._raster import (CLEARING, IRRELEVANT, MARKING, BeamPrep, ConeWindow, Raster, bearing, cells, cone_window,
                      cone_windows, gather_runs, prepare, rasterise, run_buffer, scatter_runs)
from ._nav2 import Nav2RangeParams, nav2_range_costmap
from ._update import (GATE_A, GATE_B, GATE_C, GATE_NAMES, GATE_NONE, BeamUpdates, fused_update, gate_cases, UpdateConfig, apply_batched, apply_sequential, beam_updates,
                      empty_logodds, expit, gated_delta, integrate_batched, integrate_sequential,
                      logit, make_config)

__version__ = "0.1.0"
