"""Maps judged against ground truth: per-object detection, false positives, a pane's apparent
width (:mod:`~jaxfusion.eval.metrics`); the glass-pane experiment of Forouher et al., every
scenario mapped camera only, ultrasound only and fused, and scored
(:mod:`~jaxfusion.eval.glass_panes`)."""

from jaxfusion.eval import glass_panes
from jaxfusion.eval.glass_panes import kind_params, map_summary, run_scenario_maps
from jaxfusion.eval.metrics import (GroundTruth, apparent_width, detection, dilate, false_positives, ground_truth,
                                    map_metrics, rasterise_outline)

__all__ = ["GroundTruth", "apparent_width", "detection", "dilate", "false_positives", "ground_truth", "map_metrics",
           "rasterise_outline", "glass_panes", "kind_params", "map_summary", "run_scenario_maps"]
