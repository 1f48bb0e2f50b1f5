"""Tables 3 and 4 of Lee et al. on a simulated lake: raw sonar points against the grid terrain.

The paper: Lee et al., "Development of Advanced Sonar Sensor Model for Underwater Terrain
Mapping based on Occupancy Grids".

A surface vehicle drives a lawnmower route over a seeded lake (1-10 m deep, tilted toward the
centre, features, clay / sandstone / granite bottoms) with a mechanically scanned 1.8 x 20 deg
pencil beam (2.4 deg steps, 0.013 s per degree); pings from the turns are dropped; each ping's
echo profile gives ``p_confidence``; the pings update a 3D occupancy grid with the paper's
model; the occupied cells form the grid terrain.  The harness is
:func:`jaxfusion.eval.lake_survey.run_experiment`; this script parses, calls it and prints.

Prints Table 4 (depth standard deviation average and coverage, raw sonar points against the
grid map) and writes, under ``--out`` (default ``out/``):

* ``lake_survey.json``: ``raw_std_m``, ``grid_std_m``, ``raw_coverage_m2``,
  ``grid_coverage_m2``, their ratios and the run's settings;
* ``lake_raw_<angle>.png`` and ``lake_grid_<angle>.png`` for view angles 0, 30, 50, 70, 90 deg
  (Table 3; 90 deg looks straight down, 0 deg from the side; points coloured by depth);
* ``lake_survey.rrd``: a rerun recording with its own layout (the terrain so far in 3D and as a
  top-down depth map with its colour scale, the raw soundings so far, the vehicle's path, the
  depth std and coverage over the batches; depth on one viridis scale; see
  :func:`jaxfusion.eval.lake_survey.record_survey`).

Expected (the issue's bar): grid std at least 35 % below raw, grid coverage at least 85 % of
raw.  ``--quick`` runs a 20 x 20 m lake at 0.1 m, the full run a 30 x 30 m lake.

Then the truth-based table: the grid terrain and the hydrographers' baselines (per-cell mean and
median, CUBE-style; :mod:`jaxfusion.reference.gridding`) on the same soundings, each against the
true bed under IHO S-44 (6th edition) Order 1a and Special Order, and with ``--realistic`` the
crossing-line differences.

    python -m experiments.lake_survey [--out out] [--quick] [--seed 0] [--realistic]
"""

from __future__ import annotations

import argparse
import time

from jaxfusion.eval.lake_survey import format_table4, format_truth, run_experiment


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--quick", action="store_true", help="a 20 x 20 m lake (well under 2 minutes on 2 cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--realistic", action="store_true",
                    help="heave, roll, a 1 m wandering GNSS error, 1.5 %% sound-speed error and crossing lines")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    result = run_experiment(args.out, quick=args.quick, seed=args.seed, realistic=args.realistic)
    print(format_table4(result, time.perf_counter() - t0))
    print(format_truth(result))
    return result


if __name__ == "__main__":
    main()
