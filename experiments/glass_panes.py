"""Forouher et al., "Sensor Fusion of Depth Camera and Ultrasound Data for Obstacle Detection
and Robot Navigation": section IV (scenarios 1-3, Figs. 8-10) and section V (failure cases),
on the seeded indoor simulator.

Every scenario of :data:`jaxfusion.sim.scenarios.SCENARIO_NAMES` (``scenario1``: the 2 x 1 m
pane across the path, Fig. 8; ``scenario2``: the 1 x 0.5 m pane at right angles to a wall,
Fig. 9; ``scenario3``: scenario 2 with the cameras blinded, Fig. 10; ``rotated_pane`` and
``wall_protrusions``: section V; ``side_approach``: scenario 2's pane approached at right angles
to the wall, a failure case of the gate found here) is simulated with ``--seed`` and mapped three
ways on a fixed 0.03 m grid covering the room: **camera** only, **ultrasound** only, and
**fused** (the A/B/C gate, the 4-neighbour filter, the merge).  Each map is scored against the
rasterised ground truth: per-object detection, false-positive cells, and the pane's apparent
width against its real width.  The work is :mod:`jaxfusion.eval.glass_panes`; this script
parses the arguments, runs it and prints.

Prints the table scenario x {camera, ultrasound, fused} x metrics (pane detection, mean
detection of the other objects, false-positive cells and fraction, the pane's apparent and real
width) and writes, under ``--out`` (default ``out/``):

* ``glass_panes_<scenario>_<kind>.png``: the map like Figs. 8-10 (ground truth grey, occupied
  yellow, unknown dark, the path, the last step's ultrasound cones, a 1 m grid);
* ``glass_panes.json``: every metric by scenario, map kind and object, with the settings;
* ``glass_panes_<scenario>.rrd``: a rerun recording (``rerun out/glass_panes_scenario1.rrd``):
  the fused costmap, camera layer and ultrasound layer (all unknown at step 0, then every
  ``--every`` steps, on one colour scale, with the 1 m grid and a scale bar), the robot pose,
  each step's cones coloured by gate case, the gate counts and the metrics as time series, one
  panel per unit with each map kind in its own colour (:func:`jaxfusion.eval.glass_panes.metric_panels`).

Settings (:data:`jaxfusion.eval.glass_panes.SETTINGS`): 0.1 s steps, a fixed grid over the room
(the pipeline's default map is the 6 m rolling window; the metrics score the whole room), the
project's two-Gaussian SRF08 model (:class:`jaxfusion.ForouherGaussian` with its defaults; the
paper gives its shape, Fig. 3, but no formula), and the filter threshold (0.9) and Fig. 6
pre-processing of :mod:`jaxfusion.indoor.defaults` (see
:func:`jaxfusion.eval.glass_panes.kind_params`).

    python -m experiments.glass_panes [--out out] [--scenarios scenario1 ...] [--seed N | --seeds N ...] [--quick] [--forward]
        [--frame-every N] [--no-voxel-grid] [--leaf-size M] [--max-voxels N] [--outlier-removal]

``--forward`` adds the forward-model maps (:mod:`jaxfusion.indoor.forward`, after Thrun, "Learning
Occupancy Grid Maps with Forward Sensor Models"): ``forward`` (ultrasound only) and
``forward_fused`` (the camera's occupied cells as fixed evidence), rows of the same table, with
their PNGs and, in each ``.rrd``, their fitted maps (one view each) and metrics, fitted at 3
checkpoints over the log (the readings so far) and at its end, so they are time series too.
The cells the readings leave to the prior (``prior_decided``: concave corners, pane ends past
the cones' nearest points) take the inverse-model map's state (the ultrasound layer for
``forward``, the gate's fused map for ``forward_fused``).  By default (``--forward-fallback
auto``, :func:`jaxfusion.indoor.forward.fallback_for`) every such cell does in an
ultrasound-only map (``inverse``), and where the camera holds cells only those within the inverse
model's range band (0.08 m) of a surface the readings decided (``band``: farther ones, where the
inverse model's arc would extend structure no reading confirmed, stay at the prior: free, not
known); ``--forward-fallback inverse`` / ``band`` sets one for both, ``prior`` gives it to none.
Each checkpoint resolves ``auto`` on its own camera map, so an early one without camera cells
takes the inverse fallback.

``--seeds 0 1 2 3`` maps every chosen scenario on each seed instead (no figures or
recordings) and prints each number's range over the seeds, also written to
``glass_panes_seeds.json``; with ``--forward``, e.g. ``python -m experiments.glass_panes
--forward --seeds 0 1 2 3 --scenarios scenario1 scenario2``.

``--quick`` runs scenario 1 only without recordings (what ``make demo`` shows is
:func:`jaxfusion.eval.glass_panes.demo`).
"""

from __future__ import annotations

import argparse

from jaxfusion.eval import glass_panes as G
from jaxfusion.sim.scenarios import SCENARIO_NAMES


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.glass_panes",
                                 description="Forouher et al., sections IV-V: glass panes, camera vs ultrasound vs "
                                             "fused. Differs from the pipeline's defaults (jaxfusion.indoor.defaults) "
                                             "in one way: it maps a fixed grid over the room, not the 6 m rolling "
                                             "window, because the metrics score the whole room.")
    ap.add_argument("--out", default="out", help="output folder (default out/)")
    ap.add_argument("--scenarios", nargs="+", default=None, choices=SCENARIO_NAMES, help="scenarios to run (default all)")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None,
                    help="map on each of these seeds instead (no figures or recordings) and print each number's "
                         "range over them; writes glass_panes_seeds.json")
    ap.add_argument("--quick", action="store_true", help="scenario 1 only, no recordings")
    ap.add_argument("--no-record", action="store_true", help="skip the .rrd recordings")
    ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    ap.add_argument("--forward", action="store_true",
                    help="also map with the forward model (kinds forward and forward_fused, Thrun 2003)")
    ap.add_argument("--latent-normals", action="store_true",
                    help="forward kinds: each cell's surface normal an unknown of the fit (orientation='latent'; "
                         "default: the map's structure tensor, held fixed within a round)")
    ap.add_argument("--forward-fallback", choices=G.FORWARD_FALLBACKS, default=G.SETTINGS["forward_fallback"],
                    help="forward kinds: the cells the readings leave to the prior take the inverse-model map's state "
                         "in every such cell (inverse), only within its range band of a surface the readings "
                         "decided (band; the rest stay at the prior), or stay at the prior (prior: free, and not known); "
                         "auto (default): band where the camera holds cells (forward_fused), inverse otherwise")
    ap.add_argument("--every", type=int, default=G.SETTINGS["every"], help="log the maps every N steps")
    ap.add_argument("--frame-every", type=int, default=G.SETTINGS["frame_every"],
                    help="Fig. 6 temporal down-sampling: keep every N-th frame of each camera (default %(default)s)")
    ap.add_argument("--no-voxel-grid", action="store_true", help="switch the Fig. 6 voxel grid off")
    ap.add_argument("--leaf-size", type=float, default=G.SETTINGS["leaf_size"],
                    help="voxel-grid leaf in metres (default %(default)s)")
    ap.add_argument("--max-voxels", type=int, default=G.SETTINGS["max_voxels"],
                    help="voxel slots after the voxel grid (default %(default)s)")
    ap.add_argument("--outlier-removal", action="store_true",
                    help="switch the Fig. 6 outlier filter on (default off: its cost; use --max-voxels 4096)")
    a = ap.parse_args(argv)
    if a.every < 1:
        ap.error("--every must be >= 1")
    if a.frame_every < 1:
        ap.error("--frame-every must be >= 1")
    if not a.leaf_size > 0:
        ap.error("--leaf-size must be > 0")
    if a.max_voxels < 1:
        ap.error("--max-voxels must be >= 1")
    pre = {"frame_every": a.frame_every, "voxel_grid": not a.no_voxel_grid, "leaf_size": a.leaf_size,
           "max_voxels": a.max_voxels, "outlier_removal": a.outlier_removal,
           "forward_orientation": "latent" if a.latent_normals else "map", "forward_fallback": a.forward_fallback}
    scen = ("scenario1",) if a.quick and a.scenarios is None else a.scenarios
    kinds = G.ALL_KINDS if a.forward else G.KINDS
    if a.seeds is not None:
        if len(set(a.seeds)) != len(a.seeds):
            ap.error("--seeds must be distinct")
        res = G.run_seeds(a.out, scen, a.seeds, kinds=kinds, settings={"every": a.every, **pre}, verbose=True)
        print(res["table"])
        print(f"\n{len(a.seeds)} seed(s) in {res['seconds']:.1f} s; wrote:\n  {res['json']}")
        return res
    res = G.run_experiment(a.out, scen, seed=a.seed, record=not (a.quick or a.no_record), figures=not a.no_figures,
                           settings={"every": a.every, **pre}, verbose=True,
                           kinds=kinds)
    print(res["table"])
    print(f"\n{len(res['results'])} scenario(s) in {res['seconds']:.1f} s; wrote:")
    for f in res["files"]:
        print(f"  {f}")
    return res


if __name__ == "__main__":
    main()
