"""jaxfusion: occupancy-grid mapping from ultrasound and sonar, fused with depth cameras, in JAX.

The public API is re-exported here name by name (``__all__``). The subpackages follow the
pipeline, and each has a public face of its own:

* :mod:`jaxfusion.core`: grids, beams, sensor models, cone rasterisation, the log-odds update;
* :mod:`jaxfusion.indoor`: the glass-pane fusion of Forouher et al. (camera layer, A/B/C gate,
  4-neighbour filter, merge) and Nav2's RangeSensorLayer;
* :mod:`jaxfusion.underwater`: the pencil-beam sonar of Lee et al., the 3D grid and terrain;
* :mod:`jaxfusion.replay`: logged runs into maps, many at once;
* :mod:`jaxfusion.eval`: maps against ground truth;
* :mod:`jaxfusion.io`: every reader and writer; :mod:`jaxfusion.viz`: figures and rerun
  recordings; :mod:`jaxfusion.sim`: the simulators;
* :mod:`jaxfusion.codes`: every integer code (reading kinds, gate cases, costmap codes).

Kernels are pure functions of arrays and parameter pytrees; ``step_jit``, ``merged_jit`` and
the ``integrate_*`` functions are the jitted entry points.

Importing :mod:`jaxfusion` is cheap: each name above is imported from its subpackage on first
use (PEP 562 ``__getattr__``), so ``jaxfusion --help``, a usage error or ``jaxfusion inspect``
answers without starting JAX.  ``from jaxfusion import step`` and ``jaxfusion.core`` work as
before.
"""

from __future__ import annotations

from jaxfusion import _xla_flags  # noqa: F401  first: XLA flags must be set before JAX starts its CPU backend
from jaxfusion._lazy import attach

#: each public name and the subpackage it is imported from on first use (``replay`` itself
#: stays in jaxfusion.replay: bound here, the function would shadow the subpackage)
_PUBLIC = {
    "jaxfusion.codes": (
        "FREE_COST", "GATE_A", "GATE_B", "GATE_C", "GATE_NAMES", "GATE_NONE", "HIT", "IGNORED", "KIND_NAMES",
        "LETHAL", "NO_ECHO", "NO_INFORMATION", "TOO_CLOSE", "Cost", "GateCase", "ReadingKind"
    ),
    "jaxfusion.core": (
        "Beams", "ForouherGaussian", "Grid", "LeeSonarModel", "Nav2RangeModel", "Raster", "ReadingCounts",
        "SensorModel", "TextbookModel", "UpdateConfig", "cell_centres", "check_model", "classify_readings",
        "count_kinds", "empty_logodds", "expit", "integrate_batched", "integrate_sequential", "logit",
        "make_beams", "make_config", "make_grid", "rasterise", "stack_models", "world_to_cell"
    ),
    "jaxfusion.eval": (
        "GroundTruth", "ground_truth", "map_metrics"
    ),
    "jaxfusion.indoor": (
        "FusionParams", "FusionState", "MergedMap", "Nav2RangeParams", "Observation", "StepInfo",
        "VoxelLayerParams", "beams_from_mounts", "fused_update", "fusion_params", "gate_cases", "init_state",
        "make_observation", "merge", "merged", "merged_jit", "nav2_range_costmap", "neighbour_filter", "run",
        "step", "step_jit", "step_many", "voxel_layer_params"
    ),
    "jaxfusion.io": (
        "LogWriter", "export_costmap", "export_geotiff", "export_occupancy_grid", "load_map", "open_log",
        "save_map"
    ),
    "jaxfusion.replay": (
        "FileLogSource", "ObservationSource", "ReplayResult", "build_timeline", "observations_from_simlog",
        "simlog_source", "sweep_params"
    ),
    "jaxfusion.underwater": (
        "MechanicalScan", "Sonar3DConfig", "TerrainResult", "default_lee_model", "humminbird_terrain",
        "integrate_batched_3d", "integrate_sequential_3d", "integrate_survey_3d", "make_sonar_config",
        "nmea_terrain", "occupied_points", "ping_confidence", "soundings_terrain", "survey_files_terrain",
        "survey_terrain", "terrain_from_grid", "track_crossings"
    ),
}
__getattr__, __dir__, __all__ = attach(__name__, _PUBLIC, (
    "cache", "cli", "codes", "core", "eval", "frames", "indoor", "io", "reference", "replay", "sim", "underwater", "viz"))

__version__ = "0.1.0"

__all__ += ["__version__"]
