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

The names below are imported from their modules on first use (:func:`jaxfusion._lazy.attach`),
so :mod:`jaxfusion.indoor.defaults` can be read without starting JAX.
"""

from jaxfusion._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "jaxfusion.indoor.fusion": (
        "FusionParams", "FusionState", "MergedMap", "Observation", "StepInfo", "beams_from_mounts", "fusion_params",
        "init_state", "make_observation", "merge", "merged", "merged_jit", "run", "step", "step_jit", "step_many",
    ),
    "jaxfusion.indoor.gate": ("fused_update", "gate_cases", "neighbour_filter"),
    "jaxfusion.indoor.nav2": ("Nav2RangeParams", "nav2_range_costmap"),
    "jaxfusion.indoor.preprocess": (
        "PreprocessCounts", "PreprocessParams", "depth_to_points", "keep_frame", "preprocess_params",
        "statistical_outlier_removal", "voxel_downsample",
    ),
    "jaxfusion.indoor.voxel_layer": ("VoxelLayerParams", "camera_layer", "init_voxels", "voxel_layer_params"),
}, ("defaults", "forward", "fusion", "gate", "nav2", "preprocess", "voxel_layer"))
