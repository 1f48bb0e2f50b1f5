"""Shared helpers for the benchmarks: timing by medians, a machine line, peak memory, a table."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import time

import jax


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = ", ".join(sorted({d.device_kind for d in jax.devices()}))
    flags = os.environ.get("XLA_FLAGS", "")
    opts = f"; XLA_FLAGS {flags}" if flags else ""
    return f"{cpu}; {os.cpu_count()} cores; jax {jax.__version__} on {jax.default_backend()} ({dev}){opts}"


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn, *args, repeats: int = 7, min_time: float = 0.0):
    """Compile-and-run once, then return ``(compile_s, median_s, all_s)`` of warm calls."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    t_start = time.perf_counter()
    while len(runs) < repeats or time.perf_counter() - t_start < min_time:
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t)
    med = statistics.median(runs)
    return max(first - med, 0.0), med, runs


def table(rows: list[dict], cols: list[str]) -> str:
    w = {c: max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in cols}
    head = " | ".join(c.ljust(w[c]) for c in cols)
    sep = "-|-".join("-" * w[c] for c in cols)
    body = "\n".join(" | ".join(_fmt(r.get(c)).ljust(w[c]) for c in cols) for r in rows)
    return f"{head}\n{sep}\n{body}"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
    return "" if v is None else str(v)


def last_line(obj: dict) -> None:
    print(json.dumps(obj))
