"""Maps judged against ground truth: per-object detection, false positives, a pane's apparent
width (:mod:`~jaxfusion.eval.metrics`); terrain as Lee et al.'s Table 4 judges it, depth spread
and coverage (:mod:`~jaxfusion.eval.terrain`)."""

from jaxfusion.eval.metrics import (GroundTruth, apparent_width, detection, dilate, false_positives, ground_truth,
                                    map_metrics, rasterise_outline)
from jaxfusion.eval.terrain import DepthStats, depth_std_and_coverage

__all__ = ["GroundTruth", "apparent_width", "detection", "dilate", "false_positives", "ground_truth", "map_metrics",
           "rasterise_outline", "DepthStats", "depth_std_and_coverage"]
