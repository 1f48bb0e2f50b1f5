"""The indoor pipeline of Forouher et al., "Sensor Fusion of Depth Camera and Ultrasound Data for
Obstacle Detection and Robot Navigation".

One module per stage, in pipeline order:

* :mod:`~jaxfusion.indoor.defaults`: the pipeline's defaults and their reasons, in one place.
* :mod:`~jaxfusion.indoor.preprocess`: the depth camera's Fig. 6 pre-processing (temporal
  down-sampling, voxel grid, statistical outlier removal), each stage switchable
  (``PreprocessParams``).
* :mod:`~jaxfusion.indoor.voxel_layer`: the 3D voxel layer and its binary 2D camera layer.
* :mod:`~jaxfusion.indoor.gate`: the A/B/C plausibility gate inside the one-pass ultrasound
  update, and the 4-neighbour filter.
* :mod:`~jaxfusion.indoor.fusion`: one fusion step (move the rolling window, the camera layer,
  the gated ultrasound update), the merge, and ``run`` over time.
* :mod:`~jaxfusion.indoor.nav2`: Nav2's RangeSensorLayer, reproduced cell for cell.

Poses and frames (camera poses, sensor mounts) are :mod:`jaxfusion.frames`.
"""

from jaxfusion.indoor.fusion import (
    FusionParams,
    FusionState,
    MergedMap,
    Observation,
    StepInfo,
    beams_from_mounts,
    fusion_params,
    init_state,
    make_observation,
    merge,
    merged,
    merged_jit,
    run,
    step,
    step_jit,
    step_many,
)
from jaxfusion.indoor.gate import fused_update, gate_cases, neighbour_filter
from jaxfusion.indoor.nav2 import Nav2RangeParams, nav2_range_costmap
from jaxfusion.indoor.preprocess import (
    PreprocessCounts,
    PreprocessParams,
    depth_to_points,
    keep_frame,
    preprocess_params,
    statistical_outlier_removal,
    voxel_downsample,
)
from jaxfusion.indoor.voxel_layer import VoxelLayerParams, camera_layer, init_voxels, voxel_layer_params

__all__ = ["PreprocessCounts", "PreprocessParams", "preprocess_params",
           "fused_update", "gate_cases", "VoxelLayerParams", "camera_layer", "depth_to_points", "init_voxels",
           "keep_frame", "statistical_outlier_removal", "voxel_downsample", "voxel_layer_params", "FusionParams",
           "FusionState", "MergedMap", "Observation", "StepInfo", "beams_from_mounts", "fusion_params",
           "init_state", "make_observation", "merge", "merged", "merged_jit", "neighbour_filter", "run", "step",
           "step_jit", "step_many", "Nav2RangeParams", "nav2_range_costmap"]
