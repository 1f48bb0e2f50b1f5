"""Maps judged against ground truth: per-object detection, false positives, a pane's apparent
width (:mod:`~jaxfusion.eval.metrics`); the glass-pane experiment of Forouher et al., every
scenario mapped camera only, ultrasound only and fused, and scored
(:mod:`~jaxfusion.eval.glass_panes`); terrain as Lee et al.'s Table 4 judges it, depth spread
and coverage, and a depth grid against the true bed under IHO S-44's uncertainty
(:mod:`~jaxfusion.eval.terrain`), and their lake survey, Tables 3 and 4 on a
simulated lake (:mod:`~jaxfusion.eval.lake_survey`)."""

from jaxfusion.eval import glass_panes, lake_survey
from jaxfusion.eval.glass_panes import kind_params, map_summary, run_scenario_maps
from jaxfusion.eval.metrics import (
    GroundTruth,
    apparent_width,
    detection,
    dilate,
    false_positives,
    ground_truth,
    map_metrics,
    rasterise_outline,
)
from jaxfusion.eval.terrain import IHO_ORDERS, DepthGridJudgement, DepthStats, depth_std_and_coverage, judge_depth_grid, tvu

__all__ = ["GroundTruth", "apparent_width", "detection", "dilate", "false_positives", "ground_truth", "map_metrics",
           "rasterise_outline", "glass_panes", "kind_params", "map_summary", "run_scenario_maps", "DepthStats",
           "depth_std_and_coverage", "lake_survey", "IHO_ORDERS", "tvu", "DepthGridJudgement", "judge_depth_grid"]
