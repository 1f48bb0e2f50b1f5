"""Benchmark: fit the beam-mixture range model of 8 sensors from a 10-minute log.

An 8-sensor SRF08 ring at 8 Hz for 600 s (38,400 readings) in :func:`calib.calibration_world`;
one BFGS fit per sensor, all at once under ``vmap``, standard errors included.  Prints a table
and, as its last line, ``{"fit_s": ..., "compile_s": ..., "fit_log_s": [...], ...}`` (median of
warm fits; first call minus a warm one).  Target: at most 5 s on 2 CPU cores.

``fit_log_s`` is what ``jaxfusion calibrate ultrasound LOG --reference REF --holdout 0`` spends
fitting: the same 10-minute run written as a jaxfusion log (true poses), the simulator's map as
a ``.map.npz`` reference at ``--ref-resolution`` (0.05 m, a usual lidar map's cell), and
:func:`calib.calibrate_logs` on it (reading the log, the range model of every sensor against the
reference's cell edges, the occupancy tables and the inverse model), every run after the first
(which compiles); the
range of ``--repeats`` runs is given, with the median wall and CPU seconds of each stage
(:attr:`calib.LogCalibration.timings`).  Target: at most 10 s on 2 CPU cores.

    python -m benchmarks.bench_calib [--repeats 3] [--skip-log]
"""

from __future__ import annotations

import argparse
import math

import jax

try:
    from benchmarks._common import last_line, machine, peak_rss_mib, table, timed
except ImportError:  # run as a script: python benchmarks/bench_calib.py
    from _common import last_line, machine, peak_rss_mib, table, timed


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--ref-resolution", type=float, default=0.05)
    ap.add_argument("--skip-log", action="store_true", help="leave out fit_log_s")
    args = ap.parse_args(argv)
    import calib
    log = calib.srf08_calibration_log(fov=math.radians(35.0), range_noise=0.02, scale=1.02, bias=0.03,
                                      duration=args.duration, seed=5)
    data = calib.range_data_from_simlog(log)
    seg = calib.segments_from_world(log.world)

    def fit():
        return calib.fit_range_model(data, seg).params

    compile_s, fit_s, runs = timed(fit, repeats=args.repeats)
    res = calib.fit_range_model(data, seg)
    jax.block_until_ready(res.params)
    print(machine())
    print(table([{"readings": int(log.us_range.size), "sensors": data.n_sensors, "segments": int(seg.a.shape[0]),
                  "fit_s": fit_s, "compile_s": compile_s, "max_steps": int(max(res.steps)),
                  "ok": int(res.ok.sum()), "peak_rss_mib": peak_rss_mib()}],
                ["readings", "sensors", "segments", "fit_s", "compile_s", "max_steps", "ok", "peak_rss_mib"]))
    out = {"fit_s": round(fit_s, 3), "compile_s": round(compile_s, 3)}
    if not args.skip_log:
        out.update(fit_log(log, args.ref_resolution, args.repeats))
    last_line(out)


def fit_log(log, resolution: float, repeats: int) -> dict:
    """``fit_log_s``: :func:`calib.calibrate_logs` on the run written as a log (see the module docs)."""
    import tempfile
    import time

    import numpy as np

    import calib
    import jaxfusion as jf
    from jaxfusion.eval import metrics as M
    from jaxfusion.io.maps import save_map
    from jaxfusion.sim.to_log import write_simlog

    with tempfile.TemporaryDirectory() as d:
        write_simlog(log, f"{d}/run.jflog", true_poses=True)
        g = jf.make_grid((-0.2, -0.2), resolution, (int(round(4.4 / resolution)), int(round(6.4 / resolution))))
        occ = M.ground_truth(log.world, g).any
        ref = save_map(f"{d}/ref.map.npz", costmap=np.where(occ, 254, 0).astype(np.uint8), origin=(-0.2, -0.2),
                       resolution=resolution)
        runs, cpus, stages = [], [], []
        for _ in range(repeats + 1):  # the first compiles
            t, c = time.perf_counter(), time.process_time()
            cal = calib.calibrate_logs([f"{d}/run.jflog"], ref, holdout=0.0)
            runs.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
            stages.append(cal.timings)
        n_seg = int(calib.segments_from_occupancy(occ, (-0.2, -0.2), resolution).a.shape[0])
    fov = np.degrees([s.fit.value("fov")[0] for s in cal.sensors])
    bfgs = int(sum(int(np.asarray(s.fit.steps)[0]) for s in cal.sensors))
    print(table([{"readings": cal.counts["fitted"], "ref_cells": f"{g.shape[0]}x{g.shape[1]}", "segments": n_seg,
                  "first_s": runs[0], "fit_log_s_min": min(runs[1:]), "fit_log_s_max": max(runs[1:]),
                  "failed": len(cal.failed), "fov_deg_median": float(np.median(fov)), "bfgs_steps": bfgs}],
                ["readings", "ref_cells", "segments", "first_s", "fit_log_s_min", "fit_log_s_max", "failed",
                 "fov_deg_median", "bfgs_steps"]))
    # per stage, the warm runs' median wall and CPU seconds (CPU over wall > 1: both cores busy)
    names = list(stages[-1])
    rows = [{"stage": k, "wall_s": float(np.median([st[k][0] for st in stages[1:]])),
             "cpu_s": float(np.median([st[k][1] for st in stages[1:]]))} for k in names]
    rows.append({"stage": "total", "wall_s": float(np.median(runs[1:])), "cpu_s": float(np.median(cpus[1:]))})
    print(table(rows, ["stage", "wall_s", "cpu_s"]))
    return {"fit_log_s": [round(min(runs[1:]), 3), round(max(runs[1:]), 3)], "fit_log_first_s": round(runs[0], 3),
            "fit_log_cpu_s": round(float(np.median(cpus[1:])), 3), "fit_log_cpu_s_all": [round(c, 3) for c in cpus[1:]],
            "fit_log_segments": n_seg, "fit_log_bfgs_steps": bfgs,
            "fit_log_stages_s": {r["stage"]: round(r["wall_s"], 3) for r in rows}}


if __name__ == "__main__":
    main()
