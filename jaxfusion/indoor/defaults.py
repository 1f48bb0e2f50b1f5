"""The indoor pipeline's defaults, in one place: every builder, the CLI and the experiment read them here.

Each value is the project's choice; where Forouher et al. give a number it is named, otherwise
the reason (a measurement on the seeded scenarios, or the source of a convention) is given.

Map
    :data:`RESOLUTION` and :data:`WINDOW_M`: the paper's 6.0 x 6.0 m rolling window at 0.03 m
    (section III).  :data:`ROLLING`: the window follows the robot, as the paper's costmap does;
    :func:`jaxfusion.fusion_params` and :func:`jaxfusion.init_state` default to it.  Two runs
    differ and say so in their ``--help``: ``jaxfusion replay`` maps each log on a fixed grid
    around its poses (``--rolling`` for the window), because a window only holds the last 3 m
    around the robot and a replay's map is meant to hold the whole run; the glass-pane
    experiment maps a fixed grid covering the room, because its metrics score the whole room.

Filter
    :data:`THRESHOLD`: the 4-neighbour filter marks a cell whose ultrasound occupancy
    probability (and one 4-neighbour's) exceeds 0.9.  The paper gives no number.  Measured on
    the seeded glass-pane scenarios (seed 0, the two-camera rig, before the Fig. 6 chain was
    wired in): in scenario 2 the fused map has 612 false-positive
    cells at 0.6, 366 at 0.7, 212 at 0.8 and 106 at 0.9, while the pane's detection in scenario
    1 only falls from 0.985 to 0.955 (see :func:`jaxfusion.eval.glass_panes.kind_params`).

Forward mapper (:mod:`jaxfusion.indoor.forward`, after Thrun)
    The cells its readings leave to the prior (``prior_decided``) take an inverse-model map's
    state (:func:`jaxfusion.indoor.forward.forward_map`'s fallback); which cells depends on the
    map (:func:`jaxfusion.indoor.forward.fallback_for` resolves ``"auto"``):

    * :data:`FORWARD_FALLBACK_FUSED` = ``"band"`` when camera cells are held fixed: only the
      cells within the inverse model's range band of a surface the readings (or the camera)
      decided.  The gate's fused map, the fallback there, has already dropped the arc cells
      the band would drop at a pane's foot, so the band only removes what no reading confirmed
      past a surface.  Measured on the glass-pane scenarios (17 Dec): against the inverse
      fallback no worse on any number of any scenario on seed 0 nor of scenarios 1 and 2 on
      seeds 0-3; scenario 2's pane 1.05-1.20 m wide instead of 1.23-1.26, wall_protrusions'
      false positives 5 instead of 65 (seed 0).
    * :data:`FORWARD_FALLBACK_ULTRASOUND` = ``"inverse"`` without a camera: every prior-decided
      cell.  The band there leaves the pane foot's corner cells (which no reading reaches and
      only the inverse model's arcs paint) unknown on seeds 1-3, so pane detection falls to
      0.943-0.971 against the inverse model's 1.000, against the rule that the forward map be
      no worse than the inverse model on every number.

Camera pre-processing (Fig. 6, :mod:`jaxfusion.indoor.preprocess`)
    The paper names the stages (temporal and spatial down-sampling, a statistical outlier
    filter) but none of their parameters.

    * :data:`FRAME_EVERY` = 1: every frame that arrives is used.  The simulated cameras already
      log every 6th frame of 30 Hz (5 Hz, :func:`jaxfusion.sim.indoor.depth_camera`), and a
      replayed log holds what was recorded; a larger divisor keeps frames ``0, k, 2k, ...`` of
      each camera.
    * :data:`VOXEL_GRID` on, :data:`LEAF_SIZE` = 0.03 m (the map's cell), :data:`MAX_VOXELS` =
      20,000 slots (replay's cut of a large frame): a simulated 160 x 120 frame gives a median
      of 1,768-2,338 voxels at 0.03 m and at most 10,820 (scenarios 1, 2 and the side
      approach, every 4th frame), so no voxel is dropped; voxels past the slots would be
      dropped and counted (:class:`jaxfusion.indoor.preprocess.PreprocessCounts`).  A leaf
      coarser than the map's cell can leave holes in the camera layer: a wall's centroids
      then lie 5 cm apart, and a 3 cm cell between two of them gets no point.
    * :data:`OUTLIER_REMOVAL` off; when on, :data:`MEAN_K` = 50 and :data:`STD_MUL` = 1.0, the
      values of PCL's ``StatisticalOutlierRemoval`` tutorial.  Off because of its cost: after
      the voxel grid its neighbour search is an exact grid search
      (:func:`jaxfusion.indoor.preprocess.grid_knn_mean_distance_kernel`, the same result as
      the brute force, no longer quadratic in the slots), but on the 18,000-voxel frame of
      ``benchmarks/bench_step.py`` a step with the full chain takes 94-106 ms (165-180 ms of
      CPU) against 8.5-9.5 ms (14-16 ms of CPU) without it, 10-12 times as long (three quiet
      runs on the 2-core machine, 17 Dec 23:35 UTC); it also adds about 5 s of compile time
      to each jitted step.  The simulated depth noise is Gaussian
      (``1.2e-3 d^2``), without the stray returns the filter is for.
"""

from __future__ import annotations

#: map cell size (m), section III
RESOLUTION = 0.03
#: edge of the rolling window (m), section III
WINDOW_M = 6.0
#: the map follows the robot (a rolling window) unless a run says otherwise
ROLLING = True
#: occupancy probability above which the 4-neighbour filter marks a cell (measured, see above)
THRESHOLD = 0.9

#: the forward mapper's fallbacks for prior-decided cells: ``"auto"`` (the two below, by map),
#: ``"band"``, ``"inverse"``, ``"prior"`` (none: free, not known)
FORWARD_FALLBACKS = ("auto", "band", "inverse", "prior")
#: the forward mapper's fallback where camera cells are held fixed (see above)
FORWARD_FALLBACK_FUSED = "band"
#: the forward mapper's fallback for an ultrasound-only map (see above)
FORWARD_FALLBACK_ULTRASOUND = "inverse"

#: temporal down-sampling: keep every FRAME_EVERY-th frame of each camera (1: all)
FRAME_EVERY = 1
#: spatial down-sampling with a voxel grid on or off
VOXEL_GRID = True
#: voxel-grid leaf (m)
LEAF_SIZE = 0.03
#: static number of voxel slots after the voxel grid
MAX_VOXELS = 20_000
#: statistical outlier removal on or off (off: its cost, see above)
OUTLIER_REMOVAL = False
#: neighbours of the outlier filter (PCL setMeanK)
MEAN_K = 50
#: standard-deviation multiplier of the outlier filter (PCL setStddevMulThresh)
STD_MUL = 1.0

__all__ = ["RESOLUTION", "WINDOW_M", "ROLLING", "THRESHOLD", "FRAME_EVERY", "VOXEL_GRID", "LEAF_SIZE", "MAX_VOXELS",
           "OUTLIER_REMOVAL", "MEAN_K", "STD_MUL", "FORWARD_FALLBACKS", "FORWARD_FALLBACK_FUSED",
           "FORWARD_FALLBACK_ULTRASOUND"]
