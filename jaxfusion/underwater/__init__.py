"""The underwater pipeline of Lee et al., "Development of Advanced Sonar Sensor Model for
Underwater Terrain Mapping based on Occupancy Grids".

* :mod:`~jaxfusion.underwater.acoustics`: absorption, reflection and the echo-evidence
  confidence of a ping.
* :mod:`~jaxfusion.underwater.sonar3d`: the mechanically scanned pencil beam, the 3D log-odds
  update of a survey's pings, and terrain extraction from the grid.
* :mod:`~jaxfusion.underwater.pipeline`: soundings (Humminbird, NMEA depth logs, any x, y,
  depth table) to a terrain grid, and track crossings.
"""

from jaxfusion.underwater.acoustics import (AbsorptionModel, ConstantAbsorption, FrancoisGarrison, Material,
                                            echo_evidence, paper_absorption, reflection_coefficient,
                                            sonar_confidence)
from jaxfusion.underwater.pipeline import (Crossings, TerrainResult, humminbird_terrain, nmea_terrain,
                                           soundings_terrain, track_crossings)
from jaxfusion.underwater.sonar3d import (DepthStats, MechanicalScan, Sonar3DConfig, default_lee_model,
                                          depth_std_and_coverage, integrate_batched_3d, integrate_batches_3d,
                                          integrate_sequential_3d, make_sonar_config, occupied_points,
                                          ping_confidence, raw_points, scan_angles, scan_beam_poses,
                                          terrain_from_grid)

__all__ = ["AbsorptionModel", "ConstantAbsorption", "FrancoisGarrison", "Material", "echo_evidence",
           "paper_absorption", "reflection_coefficient", "sonar_confidence", "Crossings", "TerrainResult",
           "humminbird_terrain", "nmea_terrain", "soundings_terrain", "track_crossings", "DepthStats",
           "MechanicalScan", "Sonar3DConfig", "default_lee_model", "depth_std_and_coverage", "integrate_batched_3d",
           "integrate_batches_3d", "integrate_sequential_3d", "make_sonar_config", "occupied_points",
           "ping_confidence", "raw_points", "scan_angles", "scan_beam_poses", "terrain_from_grid"]
