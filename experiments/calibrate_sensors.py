"""Calibrate the sensor models from logged runs (Forouher et al., section V's open question).

The ultrasound models of Forouher et al. and the absorption and reflection coefficients of
Lee et al. (Table 2), fitted on seeded simulated runs with known truth, and on a real log.

What it does and prints:

1. Simulates an 8-sensor SRF08 array (:func:`calib.srf08_calibration_log`) with a known
   opening angle, range noise, range scale and bias, fits the beam-mixture range model of
   every sensor at once (BFGS) and prints true against fitted values with standard errors.
2. Fits the inverse model of Forouher et al. (:class:`jaxfusion.ForouherGaussian`) for the glass-pane
   robot to the empirical occupancy frequencies of its own calibration run
   (:func:`calib.office_calibration_log`: the Fig. 5 array through an office with painted
   walls, a glass pane and boxes, a layout unlike the scenarios'; Levenberg-Marquardt, widths
   and amplitudes bounded) and prints its parameters with their bounds; a parameter that ends
   at its bound is printed as such (the data do not identify it) instead of with a standard
   error.  The run is the robot's own, in rooms like the ones it maps: in a room of diffuse
   surfaces every cell short of the first echo is free, while painted walls and glass that a
   beam meets past their specular limit leave occupied cells there (about 0.8 % of them),
   which the clearing amplitude and its angular width are fitted to.
3. Simulates 881L-like echo intensities over Table 2 bottoms and fits the absorption (dB/m)
   and reflection coefficients, printed beside the paper's 0.2 dB/m and Table 2.
4. Maps the glass-pane scenarios 1 and 2 of Forouher et al. the way ``experiments.glass_panes`` does
   (ultrasound only and fused; seed 0, or each of ``--seeds``) with the default and the calibrated inverse model, prints the
   metrics and PASS or FAIL under the stated rule :func:`calib.no_worse` for every map (a FAIL
   names the broken conditions; it does not change the exit status, which is about fits).
   The claim "calibrated no worse" is made for the fused maps, the system's output and the
   maps the glass-pane expectations are about; the ultrasound-only maps are printed under
   the same rule as a measured trade-off (see :func:`calib.glass_pane`).  Then maps a held-out run
   in the calibration office (:func:`calib.office_holdout_route`, another loop and seed, so
   readings the fit never saw) ultrasound only, under the same rule (:func:`calib.office_holdout`).
5. The real 8-sonar Pioneer log (``../shared/data/pioneer-8-sonar``; skipped when absent):
   first Udacity's own rules re-implemented (:func:`calib.udacity_reference_map`) against
   ``Map_reference_output.png`` (IoU of occupied, free and unknown cells: checks the reader
   and the frames), and those rules with a 20 deg cone limit or with no-echo clearing (what
   each difference from our mapping costs); then our library's maps (default textbook model;
   no-echo readings ignored; calibrated against the reference map in-sample) and a held-out
   score: fitted on the cells west of the median x of the reference's occupied cells and
   scored on the east.

Writes ``<out>/calibration.json`` (the file the mapping pipeline loads with
:func:`calib.load_params` / :func:`calib.fusion_kwargs`).  Exits non-zero with the solver's
message when a fit fails.  The work is :func:`calib.run_calibration` (``calib/_pipelines.py``);
this script parses the arguments, runs it and reports failed fits.

With ``--forward``, after step 4: scenarios 1 and 2 mapped with the forward model
(:mod:`jaxfusion.indoor.forward`, after Thrun) with its default beam mixture and with the one
step 1 fitted (:func:`calib.forward_model_from_fit`: the median over sensors of sigma, the
short rate and the weights), under the same rule (:func:`calib.glass_pane_forward`); the
JSON gains ``glass_pane_forward``.

    python -m experiments.calibrate_sensors [--out out] [--quick] [--forward] [--seeds 0 1 2 3]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import calib


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.calibrate_sensors", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out", help="output folder (calibration.json)")
    ap.add_argument("--quick", action="store_true", help="shorter simulated logs")
    ap.add_argument("--forward", action="store_true",
                    help="also map scenarios 1 and 2 with the forward model (Thrun 2003), default and with the "
                         "fitted beam mixture (kinds forward, forward_fused)")
    ap.add_argument("--data", default=os.environ.get("JAXFUSION_DATA", str(pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data")),
                    help="folder holding pioneer-8-sonar/")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="K",
                    help="simulator seeds of the glass-pane maps (default 0; e.g. --seeds 0 1 2 3)")
    args = ap.parse_args(argv)
    try:
        seeds = calib.check_seeds(args.seeds)
    except ValueError as e:
        ap.error(str(e))  # exit 2, before minutes of fitting
    res = calib.run_calibration(args.out, quick=args.quick, data_dir=pathlib.Path(args.data),
                                forward=args.forward, seeds=seeds)
    if res["failed"]:
        for what, m in res["failed"]:
            print(f"fit failed ({what}): {m}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
