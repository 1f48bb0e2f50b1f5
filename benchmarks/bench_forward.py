"""Benchmark of the forward-model maximum-likelihood mapper (issue 17, after Thrun 2003).

Simulates a 60 s log in scenario 1's room (the 2 m pane, its stands, the box) with a ring of
8 sonars (yaw -15 ... 90 deg, SRF08-like: 35 deg cones, 3 m range, 8 Hz each: about 3,800
readings) driving loops at 0.3 m/s, maps it with the inverse model (the ultrasound layer of
:mod:`jaxfusion.eval.glass_panes`) on a 200 x 200 grid at 0.03 m, then fits the forward map
(:func:`jaxfusion.indoor.forward.forward_map`) from it: once to compile, then ``--repeats``
timed fits.  Prints a table (readings, optimised cells, rounds, L-BFGS steps, result codes,
log-likelihood before and after, seconds) and, last, one JSON object
``{"forward_s": ..., "iterations": ..., "readings": ..., "cells": ...}`` (``forward_s`` the
median seconds of a whole fit after compilation, ``iterations`` the L-BFGS steps of all its
rounds; ``forward_cpu_s`` the process CPU time of that fit (``*_range`` the min and max over the repeats), the figure to compare on a shared
machine, and ``load`` the 1-minute load average at the end).

    python benchmarks/bench_forward.py [--seconds 60] [--repeats 1]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
from _common import last_line, machine, table

from jaxfusion.core.grid import make_grid
from jaxfusion.eval.glass_panes import kind_params
from jaxfusion.indoor.forward import flat_beams, forward_map
from jaxfusion.indoor.fusion import init_state, merged_jit
from jaxfusion.replay.driver import run_chunked
from jaxfusion.replay.timeline import observations_from_simlog
from jaxfusion.sim import indoor as I
from jaxfusion.sim.scenarios import get_scenario

YAWS = np.radians(np.arange(-15.0, 91.0, 15.0))  # 8 sonars


def make_log(seconds: float, seed: int = 0):
    sc = get_scenario("scenario1")
    mounts = np.stack([0.25 * np.cos(YAWS), 0.25 * np.sin(YAWS), YAWS], axis=-1)
    us = I.ultrasound_array(mounts, rate=8.0)
    loop = [(0.6, 0.6), (2.3, 0.6), (2.3, 3.4), (0.6, 3.4)]
    route = I.make_route([loop[0]] + loop[1:] * 4 + [loop[0]])
    return I.simulate(sc.world, route, us, None, duration=seconds, seed=seed, name="bench_forward")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python benchmarks/bench_forward.py")
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds of log (default 60)")
    ap.add_argument("--repeats", type=int, default=1, help="timed fits after the compiling one (default 1)")
    ap.add_argument("--latent-normals", action="store_true",
                    help="each cell's surface normal an unknown of the fit (orientation='latent')")
    a = ap.parse_args(argv)
    print(machine())
    log = make_log(a.seconds)
    obs, _ = observations_from_simlog(log, dt=0.1, use_camera=False)
    grid = make_grid((-0.2, -0.2), 0.03, (200, 200))
    params = kind_params("ultrasound")
    start = init_state(params, grid=grid)
    state = [s for _, s, _ in run_chunked(params, start, obs, 10_000)][-1]
    us_prob = np.asarray(merged_jit(params, state).us_prob)
    beams = flat_beams(obs.beams)
    n_read = int(np.sum(np.isfinite(np.asarray(beams.range)) | np.isinf(np.asarray(beams.range))))
    orient = "latent" if a.latent_normals else "map"
    t0 = time.perf_counter()
    fit = forward_map(grid, beams, us_prob, orientation=orient)
    first = time.perf_counter() - t0
    times, cpus = [], []
    for _ in range(max(1, a.repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        fit = forward_map(grid, beams, us_prob, orientation=orient)
        fit.prob.block_until_ready()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    med = statistics.median(times)
    n_cells = int(np.asarray(fit.known | fit.prior_decided).sum())  # the unknowns: cells some (cut) fan samples
    cpu = statistics.median(cpus)
    rows = [{"readings": n_read, "cells": n_cells, "rounds": len(fit.steps), "steps": "+".join(map(str, fit.steps)),
             "result": ",".join(map(str, fit.result)), "normal moves": "+".join(map(str, fit.normal_moves)) or "-",
             "ll start": fit.log_likelihood[0],
             "ll end": fit.log_likelihood[-1], "first fit s": first, "fit s": med,
             "fit cpu s": cpu, "ms/step": 1e3 * med / max(1, sum(fit.steps))}]
    print(table(rows, list(rows[0])))
    out = {"forward_s": round(med, 3), "iterations": int(sum(fit.steps)), "readings": n_read, "cells": n_cells,
           "first_fit_s": round(first, 3), "forward_cpu_s": round(cpu, 3),
           "forward_s_range": [round(min(times), 3), round(max(times), 3)],
           "forward_cpu_s_range": [round(min(cpus), 3), round(max(cpus), 3)],
           "load": round(os.getloadavg()[0], 2), "orientation": orient, "result": list(fit.result),
           "normal_moves": list(fit.normal_moves), "log_likelihood": round(float(fit.log_likelihood[-1]), 1)}
    if not math.isfinite(med):
        raise SystemExit("no timing")
    last_line(out)
    return out


if __name__ == "__main__":
    main()
