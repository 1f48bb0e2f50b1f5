"""Benchmark: fit the beam-mixture range model of 8 sensors from a 10-minute log.

An 8-sensor SRF08 ring at 8 Hz for 600 s (38,400 readings) in :func:`calib.calibration_world`;
one BFGS fit per sensor, all at once under ``vmap``, standard errors included.  Prints a table
and, as its last line, ``{"fit_s": ..., "compile_s": ...}`` (median of warm fits; first call
minus a warm one).  Target: at most 5 s on 2 CPU cores.

    python -m benchmarks.bench_calib [--repeats 3]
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
    last_line({"fit_s": round(fit_s, 3), "compile_s": round(compile_s, 3)})


if __name__ == "__main__":
    main()
