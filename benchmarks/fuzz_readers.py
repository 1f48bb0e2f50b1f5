"""Fuzz benchmark of every reader (issue 21 item 7): seeded damaged inputs, outcomes per reader.

Feeds ``--per-reader`` damaged copies of small valid inputs (written with the project's own
writers, plus the recordings under ``/work/shared/data`` when present) to the log directory
reader and its manifest, the NMEA-0183 and NMEA-2000 depth readers, the sounding table reader,
the Humminbird ``.SON`` / ``.DAT`` / ``.IDX`` reader, ROS bag conversion, calibration params
files, ``--config`` files and ``.rrd`` recordings (``jaxfusion inspect``); the CLI's path cases
(row ``cli_paths``: each case once, a fixed list) and ``--resume-runs`` replays SIGKILLed
mid-run and resumed (row ``resume``, :func:`benchmarks._fuzz.fuzz_resume`).  The mutations and
the outcome classes are described in :mod:`benchmarks._fuzz`; each case runs in a worker
subprocess with a per-case time limit.

Prints the outcome table, then one JSON line
``{"crashes": N, "hangs": N, "silent_detectable": N, "inputs": N, "per_reader": {...}}``
(``per_reader`` holds the counts and up to three kept example cases per bad outcome).

Usage: ``python benchmarks/fuzz_readers.py [--per-reader 1000] [--seed 0] [--quick]
[--readers log,nmea0183] [--timeout-s 10] [--keep DIR] [--resume-runs 3]``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile

try:
    from benchmarks import _fuzz as F
except ImportError:  # run as a script from benchmarks/
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    from benchmarks import _fuzz as F


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-reader", type=int, default=1000, help="damaged inputs per reader (default 1000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="50 inputs per reader")
    ap.add_argument("--readers", help=f"comma-separated subset of {','.join(F.READERS)},resume")
    ap.add_argument("--timeout-s", type=float, default=10.0, help="per-case limit; over it is a hang")
    ap.add_argument("--keep", help="folder for the seeds and the kept example cases (default: a temp folder)")
    ap.add_argument("--resume-runs", type=int, default=3,
                    help="replays SIGKILLed mid-run and resumed, compared with an uninterrupted one (row 'resume'; "
                         "default 3; 0: none)")
    a = ap.parse_args(argv)
    n = 50 if a.quick else a.per_reader
    names = a.readers.split(",") if a.readers else None
    resume = a.resume_runs if names is None or "resume" in names else 0
    names = [r for r in names if r != "resume"] if names is not None else None
    for r in names or []:
        if r not in F.READERS:
            ap.error(f"--readers: unknown reader {r!r}; readers are {', '.join(F.READERS)}")
    work = a.keep or tempfile.mkdtemp(prefix="jf-fuzz-")

    def progress(name, k, total):
        if k % 100 == 0 or k == total:
            print(f"  {name}: {k}/{total}", file=sys.stderr, flush=True)

    res = F.fuzz(names, per_reader=n, seed=a.seed, timeout_s=a.timeout_s, workdir=work,
                 progress=progress) if names != [] else {}
    if resume > 0:
        res["resume"] = F.fuzz_resume(resume, seed=a.seed, workdir=work, progress=progress)
    print(f"fuzz: {n} inputs per reader, seed {a.seed}, per-case limit {a.timeout_s:g} s, cases kept in {work}")
    print(F.table(res))
    print(json.dumps(F.summary(res)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
