"""The underwater pipeline of Lee et al., "Development of Advanced Sonar Sensor Model for
Underwater Terrain Mapping based on Occupancy Grids".

One module per stage:

* :mod:`~jaxfusion.underwater.acoustics`: absorption, reflection and the echo-evidence
  confidence of a ping.
* :mod:`~jaxfusion.underwater.scan`: the mechanically scanned pencil beam: where each ping
  points, its raw point and its ``p_confidence``.
* :mod:`~jaxfusion.underwater.sonar3d`: the 3D log-odds update of a survey's pings.
* :mod:`~jaxfusion.underwater.terrain`: terrain and occupied points from the 3D grid.
* :mod:`~jaxfusion.underwater.pipeline`: the pipelines end to end: a scanned survey
  (:func:`survey_terrain`), soundings (Humminbird, NMEA depth logs, any x, y, depth table) to a
  terrain grid, and track crossings.
* :mod:`~jaxfusion.underwater.quality`: the echo-sounder quality step (no-bottom, gate, despiker).
* :mod:`~jaxfusion.underwater.datum`: soundings reduced to a datum (draft and tide).
* :mod:`~jaxfusion.underwater.survey`: a survey of many files (each its own reader and quality
  step, one frame, one grid, each sounding's line kept for the crossings).

The paper's Table 4 metrics are in :mod:`jaxfusion.eval.terrain`; GeoTIFF and XYZ export in
:mod:`jaxfusion.io.geotiff`.
"""

from jaxfusion.underwater.acoustics import (
    AbsorptionModel,
    ConstantAbsorption,
    FrancoisGarrison,
    Material,
    echo_evidence,
    paper_absorption,
    reflection_coefficient,
    sonar_confidence,
)
from jaxfusion.underwater.datum import DatumReduction, reduce_to_datum
from jaxfusion.underwater.pipeline import (
    Crossings,
    CrossingStats,
    GridTooLargeError,
    SurveyMap,
    TerrainResult,
    auto_resolution,
    course_over_ground,
    humminbird_terrain,
    map_pings,
    nmea_terrain,
    soundings_terrain,
    straight_segments,
    survey_terrain,
    track_crossings,
)
from jaxfusion.underwater.scan import (
    MechanicalScan,
    beam_axis,
    ping_confidence,
    raw_points,
    scan_angles,
    scan_beam_poses,
)
from jaxfusion.underwater.sonar3d import (
    Sonar3DConfig,
    default_lee_model,
    integrate_batched_3d,
    integrate_sequential_3d,
    integrate_survey_3d,
    make_sonar_config,
)
from jaxfusion.underwater.survey import survey_files_terrain
from jaxfusion.underwater.terrain import occupied_points, terrain_from_grid

__all__ = ["AbsorptionModel", "ConstantAbsorption", "FrancoisGarrison", "Material", "echo_evidence",
           "paper_absorption", "reflection_coefficient", "sonar_confidence",
           "Crossings", "CrossingStats", "DatumReduction", "reduce_to_datum", "survey_files_terrain",
           "SurveyMap", "TerrainResult", "humminbird_terrain", "map_pings", "nmea_terrain",
           "soundings_terrain", "straight_segments", "survey_terrain", "track_crossings", "GridTooLargeError",
           "auto_resolution", "course_over_ground",
           "MechanicalScan", "beam_axis", "ping_confidence", "raw_points", "scan_angles", "scan_beam_poses",
           "Sonar3DConfig", "default_lee_model", "integrate_batched_3d", "integrate_sequential_3d",
           "integrate_survey_3d", "make_sonar_config",
           "occupied_points", "terrain_from_grid"]
