"""Compile time of ``integrate_batched`` per new batch shape, each in a fresh process (issue 22).

Users pay this on every new shape (the first call of a batch size), and the test suite pays it
for every shape its tests build.  Each batch size of ``--batches`` (default 8, 100, 1000) is
compiled in its own fresh Python process with JAX's persistent compilation cache off, on
``bench_update.py``'s workload (200 x 200 grid at 0.03 m, 3 m, 35 degree cone, Nav2's model).
Per batch: ``first_s`` (first call, wall), ``compile_s`` (first call minus a warm one, as
``bench_update.py``'s column), and JAX's own split of the first call: ``trace_s`` (Python
tracing to a jaxpr), ``lower_s`` (jaxpr to StableHLO) and ``xla_s`` (XLA's backend compile),
plus ``cpu_s``, the process CPU time of the first call (less sensitive to other jobs' load
than wall time).  Prints a table; the last line is one JSON object.

    python benchmarks/bench_compile_update.py [--batches 8 100 1000] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = r"""
import collections, json, math, time, sys
import jax
jax.config.update("jax_enable_compilation_cache", False)
from jax._src import dispatch
import numpy as np
spans = collections.defaultdict(float)
names = {dispatch.JAXPR_TRACE_EVENT: "trace_s", dispatch.JAXPR_TO_MLIR_MODULE_EVENT: "lower_s",
         dispatch.BACKEND_COMPILE_EVENT: "xla_s"}
def listen(event, secs, **kw):
    if event in names:
        spans[names[event]] += secs
jax.monitoring.register_event_duration_secs_listener(listen)
import jaxfusion as jf
RES, SIZE, MAX_RANGE, FOV = 0.03, 200, 3.0, math.radians(35)
B = int(sys.argv[1])
rng = np.random.default_rng(0)
x, y = rng.uniform(0.5, 5.5, B), rng.uniform(0.5, 5.5, B)
yaw, r = rng.uniform(-np.pi, np.pi, B), rng.uniform(0.2, MAX_RANGE, B)
grid = jf.make_grid((0.0, 0.0), RES, (SIZE, SIZE))
model = jf.Nav2RangeModel()
cfg = jf.make_config(RES, MAX_RANGE, FOV, model)
beams = jf.make_beams(x, y, yaw, r, min_range=0.02, max_range=MAX_RANGE, fov=FOV)
L0 = jf.empty_logodds(grid)
jax.block_until_ready(L0)
spans.clear()
c0, t0 = time.process_time(), time.perf_counter()
jax.block_until_ready(jf.integrate_batched(cfg, grid, model, beams, L0))
first, cpu = time.perf_counter() - t0, time.process_time() - c0
done = dict(spans)
warm = []
for _ in range(3):
    t = time.perf_counter()
    jax.block_until_ready(jf.integrate_batched(cfg, grid, model, beams, L0))
    warm.append(time.perf_counter() - t)
w = sorted(warm)[1]
print(json.dumps(dict(batch=B, first_s=first, compile_s=max(first - w, 0.0), cpu_s=cpu, warm_ms=w * 1e3, **done)))
"""


def compile_once(batch: int) -> dict:
    """One fresh process: the first call of ``integrate_batched`` at ``batch`` beams, timed."""
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false", JAXFUSION_CACHE_DIR="off")
    # (-P: the child imports jaxfusion from PYTHONPATH, by default this checkout's, not from the cwd)
    env.setdefault("PYTHONPATH", os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-P", "-c", CHILD, str(batch)], env=env, check=True, capture_output=True,
                         text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 100, 1000])
    ap.add_argument("--repeats", type=int, default=1, help="fresh processes per batch (median reported)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import machine, table

    load0 = os.getloadavg()[0]
    rows = []
    for batch in args.batches:
        runs = [compile_once(batch) for _ in range(args.repeats)]
        row = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "batch"}
        row.update(batch=batch, runs=len(runs), lo=min(r["compile_s"] for r in runs),
                   hi=max(r["compile_s"] for r in runs))
        rows.append(row)
    print(f"machine: {machine()}; load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after")
    print("integrate_batched, first call of each batch in a fresh process, persistent cache off "
          "(200x200 at 0.03 m, 3 m, 35 deg, Nav2 model)")
    print(table(rows, ["batch", "runs", "first_s", "compile_s", "lo", "hi", "cpu_s", "trace_s", "lower_s", "xla_s",
                       "warm_ms"]))
    print(json.dumps({"compile_s": {str(r["batch"]): round(r["compile_s"], 2) for r in rows},
                      "compile_cpu_s": {str(r["batch"]): round(r["cpu_s"], 2) for r in rows},
                      "xla_s": {str(r["batch"]): round(r["xla_s"], 2) for r in rows}}))


if __name__ == "__main__":
    main()
