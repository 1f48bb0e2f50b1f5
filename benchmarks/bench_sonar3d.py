"""Benchmark of the 3D sonar update: pings/s into a 200 x 200 x 100 grid at 0.1 m.

A mechanically scanned 20 x 1.8 deg pencil beam (Lee et al.'s Imagenex 881L at 675 kHz), looking
down and swept +-30 deg across track, from random positions and headings over the 20 x 20 m
grid (10 m deep), ranges 1-9.5 m to the bed, Lee et al.'s model with per-ping confidence; batches
of 2048 pings, warm (compile time listed apart), median of repeats.  Two ways to call it:

* ``batches_per_call = 8``: 8 batches through
  :func:`jaxfusion.underwater.sonar3d.integrate_survey_3d` in one call, the path ``jaxfusion terrain``
  and :func:`jaxfusion.underwater.pipeline.survey_terrain` without a callback take (the headline);
* ``batches_per_call = 1``: one batch per call of
  :func:`jaxfusion.underwater.sonar3d.integrate_batched_3d`.  Each call maps its run buffer
  fresh from the C allocator and faults in its pages.

The same pings through the NumPy reference
(:func:`jaxfusion.reference.sonar3d_numpy.integrate_3d_numpy`, each beam over its cone's
bounding box) on a sample in the same run, and the ratio.  Rows for the sonar set to 10 m (the
headline: the grid's depth) and to 5 m; ``mean_cells_evaluated`` counts the cells of the blocks
of runs each ping's chunk walks (``ns_per_cell`` is per evaluated cell); ``compile_s`` is the
first call's wall time less a warm call's, ``compile_cpu_s`` the CPU seconds of lowering and
compiling the call.  Prints a table, peak
memory and the machine; the last line is one JSON object ``{"pings_per_s": ..., "ratio_vs_numpy": ...,
"pings_per_s_one_batch_per_call": ...}`` (the 10 m rows).

    python benchmarks/bench_sonar3d.py [--quick] [--block G]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import last_line, machine, peak_rss_mib, table, timed

import jaxfusion as jf
from jaxfusion.core.raster2d import beam_limits
from jaxfusion.core.raster3d import prepare_3d
from jaxfusion.reference.sonar3d_numpy import integrate_3d_numpy
from jaxfusion.underwater import scan as SC
from jaxfusion.underwater import sonar3d as S

RES, SHAPE = 0.1, (100, 200, 200)
FOV, FOV_V = math.radians(20), math.radians(1.8)


def pings(rng, n, max_range):
    scan = SC.MechanicalScan(max_range_m=max_range)
    ang, _ = SC.scan_angles(scan, n)
    x, y = rng.uniform(1, 19, n), rng.uniform(1, 19, n)
    bx, by, bz, yaw, pitch = SC.scan_beam_poses(x, y, rng.uniform(-np.pi, np.pi, n), ang)
    r = np.minimum(rng.uniform(1.0, 0.95 * max_range, n) / np.cos(ang), max_range * 0.99)
    conf = rng.uniform(0.3, 1.0, n)
    return scan, dict(x=bx, y=by, z=bz, yaw=yaw, pitch=pitch, r=r, conf=conf)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, smaller NumPy sample")
    ap.add_argument("--block", type=int, default=None,
                    help="runs of a beam's cone per loop step (default: make_sonar_config's)")
    args = ap.parse_args(argv)
    seg_kw = {} if args.block is None else {"block": args.block}
    grid = jf.make_grid((0.0, 0.0, -10.0), RES, SHAPE)
    model = jf.LeeSonarModel()
    B = 2048
    n_np = 4 if args.quick else 12
    rows, head = [], None
    K = 8  # batches per call on the survey path
    for max_range, per_call in ((10.0, K), (10.0, 1), (5.0, K), (5.0, 1)):
        scan, p = pings(np.random.default_rng(int(max_range)), B * per_call, max_range)
        cfg = S.make_sonar_config(RES, max_range, FOV, FOV_V, model, max_tilt=scan.max_tilt + 1e-3, **seg_kw)
        beams = jf.make_beams(p["x"], p["y"], p["yaw"], p["r"], z=p["z"], pitch=p["pitch"], min_range=0.3,
                              max_range=max_range, fov=FOV, fov_v=FOV_V, confidence=p["conf"])
        L0 = jnp.zeros(grid.shape, jnp.float32)
        if per_call == 1:
            fn = jax.jit(lambda b, L, cfg=cfg: S._integrate(cfg, grid, model, b, L, False)[0])
        else:
            fn = jax.jit(lambda b, L, cfg=cfg: S._integrate_survey(cfg, grid, model, b, L, B)[0])
        # the first call (tracing and compiling) less a warm one, in wall and in CPU seconds
        w, t = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(beams, L0))
        first_w, first_c = time.perf_counter() - w, time.process_time() - t
        t = time.process_time()
        jax.block_until_ready(fn(beams, L0))
        comp_cpu = max(first_c - (time.process_time() - t), 0.0)
        _, med, _ = timed(fn, beams, L0, repeats=3 if args.quick else 7)
        comp = max(first_w - med, 0.0)
        med = med / per_call
        p = {k: v[:B] for k, v in p.items()}
        beams = jf.Beams(**{k: getattr(beams, k)[:B] for k in beams.__dataclass_fields__})
        dicts = [dict(x=p["x"][i], y=p["y"][i], z=p["z"][i], yaw=p["yaw"][i], pitch=p["pitch"][i], range=p["r"][i],
                      min_range=0.3, max_range=max_range, fov=FOV, fov_v=FOV_V, confidence=p["conf"][i])
                 for i in range(n_np)]
        t = time.perf_counter()
        integrate_3d_numpy(np.zeros(SHAPE), np.asarray(grid.origin, np.float64), RES, dicts)
        np_rate = n_np / (time.perf_counter() - t)
        w = cfg.window
        # cells evaluated per ping: the blocks of runs each chunk of beams (sorted by their
        # runs) walks, as many as its largest beam needs
        kind, R = jf.classify_readings(beams.range, beams.min_range, beams.max_range)
        band = model.band(R, RES)
        marks, clears, clear_limit = beam_limits(kind, R, beams.max_range, band)
        reach = jnp.where(marks, R + band, jnp.where(clears, clear_limit, 0.0))
        bp = jax.vmap(lambda *a: prepare_3d(w, grid, *a))(beams.x, beams.y, beams.z, beams.yaw, beams.pitch,
                                                         beams.fov / 2, beams.fov_v / 2, reach)
        need = np.sort(np.asarray(bp.run_n.sum(-1)))
        C, G = min(cfg.chunk, B), cfg.block
        blocks = -(-need.reshape(-1, C).max(1) // G)
        cells = float(blocks.mean() * G * w.n_v)
        row = {"max_range_m": max_range, "batches_per_call": per_call, "batch": B, "window": f"{w.n_u}x{w.n_w}x{w.n_v}", "cells_per_ping": w.size,
               "block": cfg.block, "mean_cells_evaluated": cells,
               "compile_s": comp, "compile_cpu_s": comp_cpu, "pings_per_s": B / med, "ns_per_cell": med / B / cells * 1e9,
               "numpy_pings_per_s": np_rate, "ratio_vs_numpy": (B / med) / np_rate}
        rows.append(row)
        head = head or row
    print(f"machine: {machine()}")
    print(f"peak RSS: {peak_rss_mib():.0f} MiB; grid {SHAPE[2]} x {SHAPE[1]} x {SHAPE[0]} at {RES} m; "
          f"target 20,000 pings/s")
    print(table(rows, ["max_range_m", "batches_per_call", "batch", "window", "cells_per_ping", "block", "mean_cells_evaluated",
                       "compile_s", "compile_cpu_s", "pings_per_s", "ns_per_cell",
                       "numpy_pings_per_s", "ratio_vs_numpy"]))
    one = rows[1]
    last_line({"pings_per_s": round(head["pings_per_s"], 1), "ratio_vs_numpy": round(head["ratio_vs_numpy"], 1),
               "pings_per_s_one_batch_per_call": round(one["pings_per_s"], 1),
               "compile_cpu_s": round(head["compile_cpu_s"], 2)})


if __name__ == "__main__":
    main()
