"""Maps judged against ground truth: per-object detection, false positives, a pane's apparent
width (:mod:`~jaxfusion.eval.metrics`)."""

from jaxfusion.eval.metrics import (GroundTruth, apparent_width, detection, dilate, false_positives, ground_truth,
                                    map_metrics, rasterise_outline)

__all__ = ["GroundTruth", "apparent_width", "detection", "dilate", "false_positives", "ground_truth", "map_metrics",
           "rasterise_outline"]
