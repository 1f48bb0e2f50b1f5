"""Benchmark of the batched log-odds update (issue: core kernels; issue 22).

Batches of 1, 64, 1024 and 8192 beams into a 200 x 200 grid at 0.03 m (6 m x 6 m), max range
3 m, 35 degree cone, Nav2's sensor model, warm, plus compile time; the same workload through
the NumPy reference (``jaxfusion.reference.update_numpy.integrate_numpy``) in the same run,
and the ratio.  Prints a table; the last line is one JSON object with the headline figures.

The JAX batches are timed the same way with and without ``--quick`` (only the NumPy sample is
smaller there), so both report the same figure within noise: after compiling all of them,
``ROUNDS`` rounds time each batch in turn for ``MIN_TIME`` seconds, so a burst of load from
other jobs falls on every batch alike instead of on whichever ran then.  A batch's figure is
the median over all its calls; ``lo``/``hi`` are the slowest and fastest round's medians, and
``cpu_ms`` the process CPU time per call (less sensitive to other jobs than wall time; both
cores' time counts; ``beams_per_cpu_s_*`` in the JSON line).  The machine line gives the load
average before and after.  ``beams_per_s_1024_full`` is the headline ``beams_per_s_1024`` of a
full run (None with ``--quick``).  ``compile_s`` (column and JSON key) is each batch's first call
less a warm one, in this one process (the first batch also pays the process's first trace);
``bench_compile_update.py`` measures it in fresh processes with the persistent cache off.

Sections are functions returning table rows and JSON keys (:func:`jax_section`,
:func:`numpy_section`); :func:`main` runs them and prints.

    python benchmarks/bench_update.py [--quick] [--nav2-only]

Then (:func:`nav2_mode`) the Nav2-exact mode (``jf.nav2_range_costmap``) on 2,000 readings of
the same geometry, against its NumPy port of Nav2's C++ (on a sample) and, where ``g++`` is
there, Nav2's update loop compiled from ``nav2_range_layer.cpp``, all on the same readings;
``--nav2-only`` runs this part alone.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import resource
import shutil
import statistics
import subprocess
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import last_line, machine, peak_rss_mib, table

import jaxfusion as jf
from jaxfusion.core import update as core_update
from jaxfusion.reference.update_numpy import integrate_numpy, nav2_prob_np

RES, SIZE, MAX_RANGE, FOV = 0.03, 200, 3.0, math.radians(35)
BATCHES = (1, 64, 1024, 8192)
ROUNDS, MIN_TIME, MIN_CALLS = 3, 0.4, 3


def beams(rng, n):
    x = rng.uniform(0.5, 5.5, n)
    y = rng.uniform(0.5, 5.5, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.2, MAX_RANGE, n)
    return x, y, yaw, r


def nav2_mode(quick: bool) -> dict:
    """Readings/s of the Nav2-exact mode, its NumPy port and the C++ update loop, same readings.

    The JAX mode and the C++ loop (where ``g++`` is there) alternate in ``ROUNDS`` rounds, each
    JAX call and each C++ pass over all the readings timed on its own (wall, and CPU time: the
    process's for JAX, the child's for the C++), so a burst of load falls on both alike; the
    port runs on a sample (its cost is linear in readings).  Prints a table and returns the
    JSON keys (``*_per_cpu_s`` and ``nav2_vs_cpp_cpu`` from the CPU times)."""
    from jaxfusion.reference.nav2_numpy import nav2_range_costmap_reference

    rng = np.random.default_rng(1)
    n = 2000
    x, y, yaw, r = beams(rng, n)
    poses = np.column_stack([x, y, yaw])
    grid = jf.make_grid((0.0, 0.0), RES, (SIZE, SIZE))
    fn = lambda: jf.nav2_range_costmap(poses, r, 0.02, MAX_RANGE, FOV, grid)  # noqa: E731
    cxx = shutil.which("g++")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        if cxx is not None:
            src = pathlib.Path(__file__).with_name("nav2_range_layer.cpp")
            subprocess.run([cxx, "-O2", "-o", tmp / "nav2", src], check=True)
            fov = np.float32(FOV)
            table_ = np.column_stack([poses, r, np.full(n, 0.02), np.full(n, MAX_RANGE), np.full(n, fov)])
            table_.astype(np.float64).tofile(tmp / "readings.f64")
        calls = 3 if quick else 5
        t = time.perf_counter()
        master, prob = jax.block_until_ready(fn())
        first = time.perf_counter() - t
        jax_wall, jax_cpu, cpp_rps, cpp_cpu = [], [], [], []
        for _ in range(ROUNDS):
            for _ in range(calls):
                t, c = time.perf_counter(), time.process_time()
                jax.block_until_ready(fn())
                jax_wall.append(time.perf_counter() - t)
                jax_cpu.append(time.process_time() - c)
            if cxx is not None:
                c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                res = subprocess.run([tmp / "nav2", tmp / "readings.f64", str(SIZE), str(SIZE), "0", "0", str(RES),
                                      "1.2", str(calls), tmp / "maps.u8"], check=True, capture_output=True, text=True)
                c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpp_rps += [float(v) for v in res.stdout.split()[1:]]
                cpp_cpu.append((c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime) / calls)
        if cxx is not None:
            maps = np.fromfile(tmp / "maps.u8", np.uint8).reshape(2, SIZE, SIZE)
    med = statistics.median(jax_wall)
    jax_rps = [n / t for t in jax_wall]
    jax_cpu_rps = n / statistics.median(jax_cpu)
    rows = [dict(impl="jax nav2 mode", readings=n, compile_s=max(first - med, 0.0), readings_per_s=n / med,
                 low=min(jax_rps), high=max(jax_rps), per_cpu_s=jax_cpu_rps)]
    n_np = 30 if quick else 100
    np_rps = []
    for _ in range(3):
        t = time.perf_counter()
        nav2_range_costmap_reference(poses[:n_np], r[:n_np], [0.02] * n_np, [MAX_RANGE] * n_np,
                                     [FOV] * n_np, (0.0, 0.0), RES, (SIZE, SIZE))
        np_rps.append(n_np / (time.perf_counter() - t))
    np_med = float(np.median(np_rps))
    rows.append(dict(impl="numpy port", readings=n_np, readings_per_s=np_med, low=min(np_rps),
                     high=max(np_rps)))
    out = {"nav2_readings_per_s": round(n / med), "nav2_readings_per_cpu_s": round(jax_cpu_rps),
           "nav2_vs_numpy_port": round(n / med / np_med, 1)}
    if cxx is not None:
        same = bool(np.array_equal(maps[0], np.asarray(prob)) and np.array_equal(maps[1], np.asarray(master)))
        cpp_med = float(np.median(cpp_rps))
        cpp_cpu_rps = n / statistics.median(cpp_cpu)
        rows.append(dict(impl="C++ update loop (g++ -O2)", readings=n, readings_per_s=cpp_med,
                         low=min(cpp_rps), high=max(cpp_rps), per_cpu_s=cpp_cpu_rps, maps_equal_jax=same))
        out.update(nav2_cpp_readings_per_s=round(cpp_med), nav2_cpp_readings_per_cpu_s=round(cpp_cpu_rps),
                   nav2_vs_cpp=round(n / med / cpp_med, 2), nav2_vs_cpp_cpu=round(jax_cpu_rps / cpp_cpu_rps, 2),
                   nav2_cpp_maps_equal=same)
    print(f"Nav2-exact mode: {n} readings into {SIZE}x{SIZE} at {RES} m, ranges 0.2-{MAX_RANGE} m, "
          f"cone {math.degrees(FOV):.0f} deg; one update cycle per reading; JAX and C++ alternated in "
          f"{ROUNDS} rounds of {calls} passes ('per_cpu_s': readings per CPU second)")
    print(table(rows, ["impl", "readings", "compile_s", "readings_per_s", "low", "high", "per_cpu_s",
                       "maps_equal_jax"]))
    return out


def setup():
    grid = jf.make_grid((0.0, 0.0), RES, (SIZE, SIZE))
    model = jf.Nav2RangeModel()
    cfg = jf.make_config(RES, MAX_RANGE, FOV, model)
    return grid, model, cfg


def _time_call(fn, args, min_time):
    """Calls of ``fn(*args)`` for ``min_time`` s (at least ``MIN_CALLS``): wall times, CPU s per call."""
    walls = []
    c0 = time.process_time()
    t_start = time.perf_counter()
    while len(walls) < MIN_CALLS or time.perf_counter() - t_start < min_time:
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t)
    return walls, (time.process_time() - c0) / len(walls)


def evaluated_cells(cfg, grid, model, bb, chunk=128):
    """Cells the one-pass update evaluates per beam for ``bb``: each chunk of ``chunk`` beams
    (sorted by their own segment counts) runs as many blocks of ``SEG_BLOCK`` segments as its
    largest beam needs (:func:`jaxfusion.core.update.batched_update_many`), ``SEG_CELLS``
    cells a segment."""
    from jaxfusion.core import raster2d
    from jaxfusion.core.beams import sanitise_beams

    kind, R, bb = sanitise_beams(bb)
    band = model.band(R, grid.resolution)
    need = jax.jit(jax.vmap(lambda *a: jnp.sum(raster2d.prepare(cfg.window, grid, *a).seg_n)))(
        bb.x, bb.y, bb.yaw, bb.fov / 2, R, band, kind, bb.max_range)
    need = np.sort(np.asarray(need))
    n = len(need)
    chunk = max(1, min(chunk, -(-n // 2)))  # as the update cuts its chunks
    pad = -n % chunk
    need = np.concatenate([need, np.full(pad, need[-1])]).reshape(-1, chunk).max(axis=1)
    G = raster2d.SEG_BLOCK
    per_chunk = -(-need // G) * G
    return float(per_chunk.sum() * chunk * raster2d.SEG_CELLS / n)


def jax_section(args, rng):
    """``integrate_batched`` at each batch size: compile all, then interleaved timing rounds."""
    grid, model, cfg = setup()
    L0 = jf.empty_logodds(grid)
    fn = lambda bb, L: jf.integrate_batched(cfg, grid, model, bb, L)[0]  # noqa: E731
    data, compile_s, cone_cells, evaluated = {}, {}, None, {}
    for B in BATCHES:
        x, y, yaw, r = beams(rng, B)
        data[B] = jf.make_beams(x, y, yaw, r, min_range=0.02, max_range=MAX_RANGE, fov=FOV)
        evaluated[B] = evaluated_cells(cfg, grid, model, data[B])
        if B == 1024:  # cells touched per beam, on a realistic batch
            upd = jax.jit(lambda bb: core_update.beam_updates(cfg, grid, model, bb))(data[B])
            cone_cells = float(np.mean(np.sum(np.asarray(upd.flat) < SIZE * SIZE, axis=(1, 2))))
            del upd
        t = time.perf_counter()
        jax.block_until_ready(fn(data[B], L0))
        compile_s[B] = time.perf_counter() - t
    walls = {B: [] for B in BATCHES}
    rounds = {B: [] for B in BATCHES}
    cpu = {B: [] for B in BATCHES}
    for _ in range(ROUNDS):
        for B in BATCHES:
            w, c = _time_call(fn, (data[B], L0), MIN_TIME)
            walls[B] += w
            rounds[B].append(statistics.median(w))
            cpu[B].append(c)
    rows = []
    for B in BATCHES:
        med = statistics.median(walls[B])
        compile_s[B] = max(compile_s[B] - med, 0.0)
        rows.append(dict(batch=B, impl="jax", compile_s=compile_s[B], calls=len(walls[B]), ms=med * 1e3,
                         cpu_ms=statistics.median(cpu[B]) * 1e3, beams_per_s=B / med,
                         lo=B / max(rounds[B]), hi=B / min(rounds[B]), cells_per_s=B * cone_cells / med,
                         evaluated=evaluated[B], evaluated_cells_per_s=B * evaluated[B] / med))
    return rows, dict(cone_cells=cone_cells, window=cfg.window, compile_s=compile_s)


def numpy_section(args, rng):
    """The NumPy reference on a sample of beams (its cost is linear in beams)."""
    n_np = 64 if args.quick else 256
    x, y, yaw, r = beams(rng, n_np)
    dicts = [dict(x=x[i], y=y[i], yaw=yaw[i], range=r[i], min_range=0.02, max_range=MAX_RANGE, fov=FOV,
                  confidence=1.0) for i in range(n_np)]
    model_np = lambda rr, t, R, h, m, c: np.clip(nav2_prob_np(rr, t, R, h, RES), 1e-4, 1 - 1e-4)  # noqa: E731
    ts = []
    for _ in range(1 if args.quick else 3):
        t = time.perf_counter()
        integrate_numpy(np.zeros((SIZE, SIZE)), (0.0, 0.0), RES, dicts, model_np, lambda R: RES * R,
                        reach_margin=0.1)
        ts.append(time.perf_counter() - t)
    med = float(np.median(ts))
    return [dict(batch=n_np, impl="numpy", calls=len(ts), ms=med * 1e3, beams_per_s=n_np / med,
                 lo=n_np / max(ts), hi=n_np / min(ts))]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller NumPy sample (the JAX timing is the same)")
    ap.add_argument("--nav2-only", action="store_true",
                    help="only the Nav2-exact mode against its NumPy port and the C++ loop")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    load0 = os.getloadavg()[0]
    if args.nav2_only:
        print(f"machine: {machine()}; load average {load0:.1f} before")
        nav2 = nav2_mode(args.quick)
        print(f"load average {os.getloadavg()[0]:.1f} after")
        last_line({"quick": bool(args.quick), "nav2_only": True, **nav2})
        return
    jax_rows, info = jax_section(args, rng)
    np_rows = numpy_section(args, rng)
    np_bps = np_rows[0]["beams_per_s"]
    rows = jax_rows + np_rows
    for row in rows:
        row["x_numpy"] = row["beams_per_s"] / np_bps
    np_rows[0]["cells_per_s"] = np_bps * info["cone_cells"]
    w = info["window"]
    print(f"machine: {machine()}; load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after")
    print(f"grid {SIZE}x{SIZE} at {RES} m, max range {MAX_RANGE} m, cone {math.degrees(FOV):.0f} deg, "
          f"window {w.n_u}x{w.n_v} = {w.size} cells, {info['cone_cells']:.0f} cells touched per beam on average "
          f"('evaluated': cells the update evaluates per beam, in segments of the beam's own cone); "
          f"{ROUNDS} interleaved rounds of >= {MIN_TIME} s per batch")
    print(table(rows, ["batch", "impl", "compile_s", "calls", "ms", "cpu_ms", "beams_per_s", "lo", "hi",
                       "cells_per_s", "evaluated", "evaluated_cells_per_s", "x_numpy"]))
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    bps = {r_["batch"]: r_["beams_per_s"] for r_ in jax_rows}
    cpu_bps = {r_["batch"]: r_["batch"] / (r_["cpu_ms"] * 1e-3) for r_ in jax_rows}
    nav2 = nav2_mode(args.quick)
    last_line({"beams_per_s_1024": round(bps[1024]), "beams_per_s_1024_full": None if args.quick else round(bps[1024]),
               "beams_per_s_8192": round(bps[8192]), "ratio_vs_numpy": round(bps[8192] / np_bps, 1),
               "beams_per_cpu_s_1024": round(cpu_bps[1024]), "beams_per_cpu_s_8192": round(cpu_bps[8192]),
               "compile_s": {str(B): round(v, 2) for B, v in info["compile_s"].items()},
               "quick": bool(args.quick), **nav2})


if __name__ == "__main__":
    main()
