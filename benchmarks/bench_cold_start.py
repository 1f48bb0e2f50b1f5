"""Start-up time a user feels: the first and the second ``jaxfusion replay`` of a 20 s, 3-sonar log
and ``jaxfusion terrain`` of a 4,000-sounding NMEA log, each a fresh process, with JAX's
persistent compilation cache in a fresh folder (:mod:`jaxfusion.cache`).

The first call compiles and fills the cache; the second finds the compiled kernels there. The
inputs are made here: the log with :class:`jaxfusion.io.LogWriter` (stamps near 1.7e9 s, as a
real ROS recording has), the NMEA file as GGA + DPT sentences along a survey track.

    python benchmarks/bench_cold_start.py [--repeats 1]

Prints a table (wall seconds per call) and, last, one JSON line
``{"replay_first_s", "replay_second_s", "terrain_first_s", "terrain_second_s", ...}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402


def write_sonar_log(path: pathlib.Path, *, seconds: float = 20.0, rate_hz: float = 10.0, epoch: float = 1.7e9):
    """A 3-sonar robot driving along a corridor 2 m wide: readings at ``rate_hz`` per sonar."""
    from jaxfusion.io import LogWriter

    rng = np.random.default_rng(0)
    t = np.arange(0.0, seconds, 0.05)
    x, y, yaw = 0.3 * t, np.zeros_like(t), np.zeros_like(t)
    mounts = {"sonar_left": (0.1, 0.1, math.radians(60)), "sonar_front": (0.15, 0.0, 0.0),
              "sonar_right": (0.1, -0.1, math.radians(-60))}
    with LogWriter(path, metadata={"source": "benchmarks/bench_cold_start.py"}) as w:
        for sid, (mx, my, myaw) in mounts.items():
            w.add_sensor(sid, "ultrasound", x=mx, y=my, z=0.2, yaw=myaw)
        w.write_poses(epoch + t, x, y, yaw)
        ts, ids, rs = [], [], []
        for k, (sid, (_, _, myaw)) in enumerate(mounts.items()):
            tk = np.arange(k / (3 * rate_hz), seconds, 1.0 / rate_hz)
            wall = 1.0 / max(abs(math.sin(myaw)), 1e-3) if myaw else 4.0  # walls at y = +-1 m, an end at 4 m
            ts.append(tk)
            ids += [sid] * len(tk)
            rs.append(np.minimum(wall + rng.normal(0.0, 0.02, len(tk)), 3.5))
        order = np.argsort(np.concatenate(ts), kind="stable")
        w.write_ranges(epoch + np.concatenate(ts)[order], np.array(ids, dtype=object)[order],
                       np.concatenate(rs)[order], min_range=0.02, max_range=3.0, fov=math.radians(30))


def _nmea(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}"


def write_nmea_log(path: pathlib.Path, n: int = 4000):
    """``n`` soundings (GGA position + DPT depth, 1 Hz) along a lawn-mower track over a sloping bed."""
    lat0, lon0 = 37.9, 23.7
    lines = []
    for i in range(n):
        leg, s = divmod(i, 200)
        e = (s if leg % 2 == 0 else 199 - s) * 1.0
        north = leg * 10.0
        lat = lat0 + north / 111_320.0
        lon = lon0 + e / (111_320.0 * math.cos(math.radians(lat0)))
        depth = 3.0 + 0.02 * e + 0.05 * north
        hh, mm, ss = (i // 3600) % 24, (i // 60) % 60, i % 60
        la = f"{int(lat):02d}{(lat % 1) * 60:07.4f}"
        lo = f"{int(lon):03d}{(lon % 1) * 60:07.4f}"
        lines.append(_nmea(f"GPGGA,{hh:02d}{mm:02d}{ss:02d}.00,{la},N,{lo},E,1,08,0.9,0.0,M,0.0,M,,"))
        lines.append(_nmea(f"SDDPT,{depth:.2f},0.0"))
    path.write_text("\n".join(lines) + "\n")


def _call(argv, env) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "jaxfusion", *argv], env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"jaxfusion {' '.join(argv)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return dt


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1, help="second calls to time (median quoted)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="jaxfusion-cold-") as tmp:
        tmp = pathlib.Path(tmp)
        log, nmea = tmp / "run.jflog", tmp / "survey.nmea"
        write_sonar_log(log)
        write_nmea_log(nmea)
        env = dict(os.environ, JAXFUSION_CACHE_DIR=str(tmp / "cache"))
        jobs = {"replay": ["replay", str(log), "--out", str(tmp / "out")],
                "terrain": ["terrain", str(nmea), "-o", str(tmp / "t.map.npz")]}
        rows, out = [], {}
        for name, cmd in jobs.items():
            first = _call(cmd, env)
            seconds = [_call(cmd, env) for _ in range(max(1, a.repeats))]
            off = _call(cmd, dict(env, JAXFUSION_CACHE_DIR="off"))
            out[f"{name}_first_s"], out[f"{name}_second_s"] = first, statistics.median(seconds)
            out[f"{name}_no_cache_s"] = off
            rows.append(dict(command=f"jaxfusion {name}", first_s=first, second_s=statistics.median(seconds),
                             second_range_s=f"{min(seconds):.1f}-{max(seconds):.1f}", no_cache_s=off))
    print(f"machine: {machine()}")
    print(table(rows, ["command", "first_s", "second_s", "second_range_s", "no_cache_s"]))
    out["machine"] = machine()
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
