"""Calibrate the sensor models from logged runs (issue 5; seed 000 section V's open question).

What it does and prints:

1. Simulates an 8-sensor SRF08 array (:func:`calib.srf08_calibration_log`) with a known
   opening angle, range noise, range scale and bias, fits the beam-mixture range model of
   every sensor at once (BFGS) and prints true against fitted values with standard errors.
2. Fits seed 000's inverse model (:class:`jaxfusion.ForouherGaussian`) to the empirical
   occupancy frequencies of that run (Levenberg-Marquardt, widths and amplitudes bounded) and
   prints its parameters with their bounds; a parameter that ends at its bound is printed as
   such (the data do not identify it) instead of with a standard error.
3. Simulates 881L-like echo intensities over Table 2 bottoms and fits the absorption (dB/m)
   and reflection coefficients, printed beside the paper's 0.2 dB/m and Table 2.
4. Maps seed 000's glass-pane scenarios 1 and 2 (ultrasound only, fixed grid) with the
   default and the calibrated inverse model and prints :func:`jaxfusion._metrics.map_metrics`.
5. Maps the real 8-sonar Pioneer log (``../shared/data/pioneer-8-sonar``; skipped when absent)
   with the default textbook model and with one calibrated against the reference map, and
   prints the occupied-cell IoU with ``Map_reference_output.png`` (frames aligned by the
   README's grid; also the best over shifts of up to 2 cells).

Writes ``<out>/calibration.json`` (the file the mapping pipeline loads with
:func:`calib.load_params` / :func:`calib.fusion_kwargs`).  Exits non-zero with the solver's
message when a fit fails.

    python -m experiments.calibrate_sensors [--out out] [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys

import numpy as np


def _fmt(v, e, scale=1.0, digits=4):
    e_s = "nan" if e is None or not np.isfinite(e) else f"{e * scale:.{digits}f}"
    return f"{v * scale:.{digits}f} +/- {e_s}"


def calibrate_srf08(quick: bool, seed: int = 1):
    import calib
    truth = dict(fov=math.radians(35.0), sigma=0.02, scale=1.02, bias=0.03)
    log = calib.srf08_calibration_log(fov=truth["fov"], range_noise=truth["sigma"], scale=truth["scale"],
                                      bias=truth["bias"], duration=60.0 if quick else 120.0, seed=seed)
    data = calib.range_data_from_simlog(log)
    fit = calib.fit_range_model(data, calib.segments_from_world(log.world))
    print(f"\n== SRF08 range model: {log.us_range.size} readings, {data.n_sensors} sensors (BFGS, vmap) ==")
    print(f"{'parameter':<10} {'true':>10} | " + " | ".join(f"sensor {i}".ljust(22) for i in range(data.n_sensors)))
    scale = {"fov": 180 / math.pi}
    for name in ("fov", "sigma", "scale", "bias"):
        s = scale.get(name, 1.0)
        vals = " | ".join(_fmt(v, e, s).ljust(22) for v, e in zip(fit.value(name), fit.error(name)))
        print(f"{name + (' deg' if name == 'fov' else ''):<10} {truth[name] * s:>10.4f} | {vals}")
    print("weights (hit/short/max/rand), sensor 0:",
          " ".join(f"{fit.value(n)[0]:.4f}" for n in ("w_hit", "w_short", "w_max", "w_rand")))
    print("solver:", ", ".join(f"{m} ({s} steps)" for m, s in zip(fit.messages(), np.asarray(fit.steps))))
    return log, fit, truth


def calibrate_inverse(log, fit):
    import jaxfusion as jf
    import calib
    from jaxfusion._metrics import ground_truth
    scale = float(np.median(fit.value("scale")))
    bias = float(np.median(fit.value("bias")))
    fov = float(np.median(fit.value("fov")))
    r = log.us_range.astype(np.float64)
    r = np.where(np.isfinite(r), (np.where(np.isfinite(r), r, 0.0) - bias) / scale, r)  # corrected readings
    p, us = log.us_pose_true, log.ultrasound
    beams = jf.make_beams(p[:, 0], p[:, 1], p[:, 2], r.astype(np.float32), min_range=us.min_range,
                          max_range=us.max_range, fov=fov)
    grid = jf.make_grid((-0.2, -0.2), 0.03, (148, 214))
    table = calib.occupancy_table(grid, ground_truth(log.world, grid).any, beams, d_min=-0.9, d_max=0.12)
    inv = calib.fit_inverse_model(table, jf.ForouherGaussian())
    print("\n== ForouherGaussian inverse model from empirical occupancy (LM) ==")
    default = jf.ForouherGaussian()
    for n, (lo, hi), v, e in zip(inv.fit.names, inv.fit.bounds, np.asarray(inv.fit.params), np.asarray(inv.fit.stderr)):
        side = {1: "upper", -1: "lower"}.get(int(inv.fit.pinned(n)))
        shown = f"{float(v):.4f} at its {side} bound (not identified)" if side else _fmt(float(v), float(e))
        print(f"{n:<17} default {float(getattr(default, n)):8.4f}   bounds ({lo:g}, {hi:.4g})   fitted {shown}")
    print("solver:", inv.fit.messages()[0], f"({int(inv.fit.steps)} steps)")
    if inv.fit.notes()[0]:
        print("at a bound:", inv.fit.notes()[0])
    return inv, fov


def calibrate_underwater(quick: bool):
    import calib
    log = calib.echo_intensity_log(n=2000 if quick else 4000, absorption_db_per_m=0.2, seed=3)
    fit = calib.fit_absorption(log.range, log.intensity, log.material, materials=log.materials,
                               source_level=log.source_level)
    print(f"\n== 881L underwater: {log.range.size} pings, absorption and reflection (LM, log domain) ==")
    print(f"absorption dB/m  true {log.absorption_db_per_m:.4f}  fitted {_fmt(fit.value('absorption_db_per_m'), fit.error('absorption_db_per_m'))}"
          f"  (paper: 0.2 dB/m at 675 kHz, 0.6 at 1000 kHz)")
    for name, c in zip(log.materials, log.reflection):
        v, e = fit.value(f"C_{name}"), fit.error(f"C_{name}")
        near = ", ".join(f"{n} {cc:+.2f}" for n, cc in calib.nearest_materials(float(v)))
        print(f"C {name:<10} true {c:.4f}  fitted {_fmt(v, e)}  (Table 2 nearest: {near})")
    print("solver:", fit.messages()[0], f"({int(fit.steps)} steps)")
    return fit


def glass_pane(model_default, model_cal, fov_cal, quick: bool):
    import jaxfusion as jf
    from jaxfusion._metrics import ground_truth, map_metrics
    from jaxfusion._timeline import observations_from_simlog
    from jaxfusion.sim.scenarios import run_scenario
    rows = {}
    print("\n== glass-pane metrics, ultrasound only, fixed grid (default vs calibrated) ==")
    for name in ("scenario1", "scenario2"):
        log = run_scenario(name, seed=0, duration=None)
        obs, _ = observations_from_simlog(log, dt=0.25, true_poses=True, use_camera=False)
        for tag, model in (("default", model_default), ("calibrated", model_cal)):
            params = jf.fusion_params(model=model, use_camera=False, rolling=False, max_fov=max(math.radians(40), fov_cal))
            st = jf.init_state(params, size_m=6.6, centre=(3.0, 2.0))
            st, _ = jf.run(params, st, obs)
            mm = jf.merged_jit(params, st)
            truth = ground_truth(log.world, st.grid)
            met = map_metrics(np.asarray(mm.occupied), np.asarray(st.us_observed), truth, pane="pane")
            rows[(name, tag)] = met
            print(f"{name:<10} {tag:<10} pane detected {met['detection'].get('pane', float('nan')):.3f}  "
                  f"pane width {met['pane_width']:.3f} m (real {met['pane_real_width']:.2f})  "
                  f"false-positive fraction {met['false_positive_fraction']:.4f}  occupied {met['occupied_cells']}")
    return rows


def pioneer(data_dir: pathlib.Path):
    import jaxfusion as jf
    import calib
    folder = data_dir / "pioneer-8-sonar"
    if not folder.is_dir():
        print(f"\n== Pioneer 8-sonar log: skipped ({folder} is absent) ==")
        return None
    log = calib.read_pioneer(folder)
    ref = calib.reference_map(folder / "Map_reference_output.png")
    grid = calib.pioneer_grid()
    print(f"\n== Pioneer 8-sonar log: {log.counts()} ==")

    def build(model, fov):
        cfg = jf.make_config(grid.resolution, calib._pioneer.MAX_RANGE_M, fov, model)
        lo, _ = jf.integrate_sequential(cfg, grid, model, log.beams(fov), jf.empty_logodds(grid))
        return np.asarray(lo) > 1e-6

    out = {}
    default = jf.TextbookModel()
    beams = log.beams(calib.BEAM_WIDTH_RAD)
    table = calib.occupancy_table(grid, ref.occupied, beams, d_min=-1.5, d_max=0.3, n_theta=4)
    inv = calib.fit_inverse_model(table, jf.TextbookModel(alpha=0.2))
    fov_cal = float(2 * inv.width)
    for tag, model, fov in (("default", default, calib.BEAM_WIDTH_RAD), ("calibrated", inv.model, fov_cal)):
        occ = build(model, min(fov, math.radians(170)))
        iou0, _ = calib.occupied_iou(occ, ref.occupied)
        iou, shift = calib.occupied_iou(occ, ref.occupied, max_shift=2)
        out[tag] = {"iou": iou0, "iou_best_shift": iou, "shift_cells": shift, "occupied": int(occ.sum())}
        print(f"{tag:<10} fov {math.degrees(fov):6.2f} deg  IoU {iou0:.3f}  (best {iou:.3f} at shift {shift})"
              f"  occupied cells {int(occ.sum())} (reference {int(ref.occupied.sum())})")
    print("calibrated textbook model:", ", ".join(f"{n} {_fmt(float(v), float(e), digits=3)}"
                                                  for n, v, e in zip(inv.fit.names, np.asarray(inv.fit.params),
                                                                     np.asarray(inv.fit.stderr))),
          f"[{inv.fit.messages()[0]}]")
    print("note: the calibrated model is fitted against the same reference map it is scored on (in-sample).")
    out["fit"] = inv.fit.to_json()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.calibrate_sensors", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out", help="output folder (calibration.json)")
    ap.add_argument("--quick", action="store_true", help="shorter simulated logs")
    ap.add_argument("--data", default=os.environ.get("JAXFUSION_DATA", str(pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data")),
                    help="folder holding pioneer-8-sonar/")
    args = ap.parse_args(argv)
    import jaxfusion as jf
    import calib

    log, rfit, truth = calibrate_srf08(args.quick)
    inv, fov = calibrate_inverse(log, rfit)
    ufit = calibrate_underwater(args.quick)
    failed = [(what, m) for what, f in (("range model", rfit), ("inverse model", inv.fit), ("underwater", ufit))
              for m in f.messages() if m != "successful"]
    pane = glass_pane(jf.ForouherGaussian(), inv.model, fov, args.quick)
    pio = pioneer(pathlib.Path(args.data))

    doc = {"inverse_model": calib.model_to_params(inv.model), "fov": fov,
           "range_model": {"sensors": [{n: float(v) for n, v in zip(rfit.names, row)} for row in np.asarray(rfit.params)],
                           "truth": truth},
           "underwater": {"absorption_db_per_m": float(ufit.value("absorption_db_per_m")),
                          "reflection": {n[2:]: float(ufit.value(n)) for n in ufit.names[1:]}},
           "fits": {"range_model": rfit.to_json(), "inverse_model": inv.fit.to_json(), "underwater": ufit.to_json()},
           "glass_pane": {f"{k[0]}/{k[1]}": v for k, v in pane.items()}, "pioneer": pio}
    path = calib.save_params(pathlib.Path(args.out) / "calibration.json", doc)
    print(f"\nwrote {path}")
    if failed:
        for what, m in failed:
            print(f"fit failed ({what}): {m}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
