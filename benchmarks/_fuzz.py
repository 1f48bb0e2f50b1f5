"""Fuzz harness shared by ``benchmarks/fuzz_readers.py`` and ``tests/unit/io/test_fuzz_readers.py``.

Every reader of the project gets clean seed inputs (written here with the project's own writers
and builders, plus the recordings under ``/work/shared/data`` when present) and seeded damaged
copies of them: byte mutations (truncation at a random offset, flipped bytes, zero-filled,
deleted, duplicated or swapped ranges, random bytes inserted, another format's bytes), line and
record mutations (deleted, duplicated, reordered, truncated, a digit changed) and, for JSON,
structural mutations (wrong types, NaN / inf / huge values, unknown and missing keys).

Each case runs in a worker subprocess (so a hang is cut at the per-case limit and a Rust panic
or a signal death of the reader is a crash, not the end of the run), which classifies it as

* ``documented``: the reader's documented exception (``ValueError`` and its subclasses; the
  CLI's ``InputError`` for ``--config``) whose message names the file;
* ``damage``: returned, with its damage counters / ``skipped`` lists non-empty;
* ``crash``: any other exception, or a documented one whose message does not name the file;
* ``hang``: over the per-case time limit;
* ``silent_detectable``: returned, nothing reported, and the data breaks a property the format
  lets a reader check (listed per reader in ``_check_*``);
* ``silent_undetectable``: returned, nothing reported, data consistent.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import pathlib
import random
import re
import select
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = pathlib.Path("/work/shared/data")
OUTCOMES = ("documented", "damage", "crash", "hang", "silent_detectable", "silent_undetectable")

# ----------------------------------------------------------------------------------------------
# seeds


def _nmea_cs(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}"


def _nmea_lines(n=30, checksum=True, t0=12 * 3600):
    out = []
    for k in range(n):
        s = t0 + k
        hh, mm, ss = s // 3600, (s // 60) % 60, s % 60
        lat_m = 54.738 + 0.001 * k
        body = [f"GPGGA,{hh:02d}{mm:02d}{ss:02d}.00,5954.{int(lat_m * 1000) % 100000:05d},N,01043.4520,E,1,08,0.9,5.0,M,40.0,M,,",
                f"SDDBT,{(5 + 0.1 * k) / 0.3048:.1f},f,{5 + 0.1 * k:.2f},M,{(5 + 0.1 * k) / 1.8288:.2f},F",
                f"SDDPT,{5 + 0.1 * k:.2f},0.30,"]
        if k % 5 == 0:
            body.append(f"GPRMC,{hh:02d}{mm:02d}{ss:02d}.00,A,5954.738,N,01043.452,E,3.1,90.0,161226,,")
        out += [_nmea_cs(b) if checksum else f"${b}" for b in body]
    return out


def _n2k_lines(n=30):
    out = []
    for k in range(n):
        ts = f"2024-06-01T12:00:{k:02d}.{k % 10}00Z"
        la, lo = int((59.9 + 1e-5 * k) * 1e7), int((10.7 + 1e-5 * k) * 1e7)
        pos = struct.pack("<ii", la, lo)
        out.append(f"{ts},2,129025,3,255,8," + ",".join(f"{b:02x}" for b in pos))
        dep = struct.pack("<BIhB", k % 256, 500 + 10 * k, 300, 0)
        out.append(f"{ts},3,128267,35,255,8," + ",".join(f"{b:02x}" for b in dep))
    return out


def _son_record(num, t_ms, depth_dm=50, n=96, bottom=None):
    tags = [(0x80, struct.pack(">i", num)), (0x81, struct.pack(">i", t_ms)),
            (0x82, struct.pack(">i", -12_380_000)), (0x83, struct.pack(">i", 4_430_000 + num)),
            (0x84, struct.pack(">hh", 1, 900)), (0x85, struct.pack(">hh", 1, 25)),
            (0x87, struct.pack(">i", depth_dm)), (0x50, bytes([1])),
            (0x92, struct.pack(">i", 200_000)), (0xA0, struct.pack(">I", n))]
    head = b"\xc0\xde\xab\x21" + b"".join(bytes([t]) + v for t, v in tags) + b"\x21"
    prof = np.full(n, 10, np.uint8)
    i = int(round(depth_dm / 10 / 0.05)) if bottom is None else bottom
    prof[i:i + 6] = 200
    return head + prof.tobytes()


def _dat(n_records, length_ms):
    b = bytearray(64)
    b[0] = 0xC1
    b[1] = 0
    b[20:32] = struct.pack(">iii", 1_500_000_000, -12_380_000, 4_430_000)
    b[32:42] = b"fuzzrec\x00\x00\x00"
    b[44:52] = struct.pack(">ii", n_records, length_ms)
    return bytes(b)


def _write_humminbird(folder: pathlib.Path, n=16):
    folder.mkdir(parents=True)
    recs, idx, pos = [], [], 0
    for k in range(n):
        r = _son_record(10 * k, 200 * k, depth_dm=30 + 3 * (k % 7))
        recs.append(r)
        idx.append(struct.pack(">II", 200 * k, pos))
        pos += len(r)
    (folder / "B001.SON").write_bytes(b"".join(recs))
    (folder / "B001.IDX").write_bytes(b"".join(idx))
    (folder / "REC.DAT").write_bytes(_dat(n, 200 * n))


def _powell_slice(folder: pathlib.Path, n=24) -> bool:
    src = DATA / "humminbird-lake-powell"
    if not (src / "B000.SON").is_file():
        return False
    folder.mkdir(parents=True)
    b = (src / "B000.SON").read_bytes()[:400_000]
    starts = [m.start() for m in re.finditer(re.escape(b"\xc0\xde\xab\x21"), b)][: n + 1]
    if len(starts) < n + 1:
        shutil.rmtree(folder)
        return False
    (folder / "B000.SON").write_bytes(b[: starts[n]])
    idx = (src / "B000.IDX").read_bytes()
    (folder / "B000.IDX").write_bytes(idx[: 8 * n])
    shutil.copy(src / "test.DAT", folder / "test.DAT")
    return True


def _write_log(path: pathlib.Path, *, appended: bool):
    from jaxfusion.io.log import LogWriter

    with LogWriter(path, metadata={"site": "fuzz"}, row_group_rows=4) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.2)
        w.add_sensor("cam", "camera", x=0.2, y=0.0, z=0.3)
        w.add_sensor("son", "sonar", x=0.0, y=0.0, pitch=1.5)
        t = 100.0 + 0.1 * np.arange(10)
        w.write_ranges(t, "us0", 1.0 + 0.1 * np.arange(10), min_range=0.05, max_range=4.0, fov=0.4)
        w.write_poses(t, 0.01 * np.arange(10), 0.0, 0.02 * np.arange(10))
        w.write_gps(t, 59.9 + 1e-6 * np.arange(10), 10.7)
        for k in range(3):
            w.write_cloud(100.0 + 0.3 * k, "cam", np.arange(9, dtype=np.float32).reshape(3, 3) + k)
            w.write_depth_image(100.0 + 0.3 * k, "cam", np.full((2, 3), 1.5 + k), fx=300, fy=300, cx=1.5, cy=1.0)
            w.write_echo(100.0 + 0.3 * k, "son", np.linspace(0, 1, 8), spacing=0.05)
    if appended:
        with LogWriter(path, mode="a", row_group_rows=4) as w:
            t = 101.0 + 0.1 * np.arange(6)
            w.write_ranges(t, "us0", 2.0, min_range=0.05, max_range=4.0, fov=0.4)
            w.write_poses(t, 0.1, 0.0, 0.2)


def _load_test_module(name, rel):
    spec = importlib.util.spec_from_file_location(name, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write_bags(d: pathlib.Path) -> list:
    tb = _load_test_module("_fuzz_rosbag_builders", "tests/unit/io/test_rosbag.py")
    out = []
    for kind in tb.KINDS:
        out.append(tb._bag(d, kind))
    return out


def _write_rrd(path: pathlib.Path, steps=3):
    import jaxfusion as jf
    from jaxfusion import viz

    grid = jf.make_grid((0.0, 0.0), 0.1, (3, 4))
    cost = np.array([[0, 254, 255, 0], [0, 0, 254, 255], [255, 255, 0, 0]], np.uint8)
    prob = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    with viz.MapRecorder(path, grid, truth=cost == 254) as rec:
        for k in range(steps):
            rec.set_time(k, 0.1 * k)
            rec.log_pose([0.1, 0.1, 0.0])
            rec.log_maps(cost, cost, prob)
            rec.log_metrics({"a": float(k)})


PARAMS_SEED = {"format": "jaxfusion-params", "version": 1,
               "inverse_model": {"type": "ForouherGaussian", "params": {}},
               "fov": 0.5, "range_model": {"sensors": [{"sigma": 0.02, "bias": 0.0}]},
               "underwater": {"absorption_db_per_m": 0.1, "reflection": {"sand": 0.4, "rock": 0.7}}}
CONFIG_SEED = {"threshold": 0.6, "gate": True, "use_camera": True, "use_ultrasound": True, "rolling": False,
               "prior": 0.5, "clamp_min": -2.0, "clamp_max": 3.5, "max_range": 3.0, "max_fov": 0.6,
               "resolution": 0.05}


def _params_seed():
    import calib

    doc = json.loads(json.dumps(PARAMS_SEED))
    doc["format"], doc["version"] = calib.FORMAT, calib.VERSION
    m = calib.MODEL_TYPES
    name = "ForouherGaussian" if "ForouherGaussian" in m else sorted(m)[0]
    doc["inverse_model"] = {"type": name, "params": {}}
    try:
        import jaxfusion as jf
        doc["inverse_model"] = calib.model_to_params(jf.ForouherGaussian()).get("inverse_model", doc["inverse_model"])
    except Exception:  # noqa: BLE001 -- the seed stays the plain one
        pass
    calib.validate_params(doc)
    return doc


def build_seeds(d: pathlib.Path) -> dict:
    """``{reader: [seed path, ...]}`` written under ``d``."""
    d.mkdir(parents=True, exist_ok=True)
    s: dict[str, list] = {}
    _write_log(d / "a.jflog", appended=False)
    _write_log(d / "b.jflog", appended=True)
    s["log"] = [d / "a.jflog", d / "b.jflog"]
    s["log_manifest"] = list(s["log"])
    (d / "nmea").mkdir()
    (d / "nmea/cs.log").write_text("\r\n".join(_nmea_lines()) + "\r\n")
    (d / "nmea/nocs.log").write_text("\n".join(_nmea_lines(checksum=False)) + "\n")
    s["nmea0183"] = [d / "nmea/cs.log", d / "nmea/nocs.log"]
    for name in ("gofree-merrimac.log", "plaka.log"):
        src = DATA / "nmea-depth-signalk" / name
        if src.is_file():
            lines = src.read_bytes().splitlines(keepends=True)[:300]
            (d / "nmea" / name).write_bytes(b"".join(lines))
            s["nmea0183"].append(d / "nmea" / name)
    (d / "nmea/n2k.csv").write_text("\n".join(_n2k_lines()) + "\n")
    s["n2k"] = [d / "nmea/n2k.csv"]
    src = DATA / "nmea-depth-signalk/aava-n2k.data"
    if src.is_file():
        (d / "nmea/aava.csv").write_bytes(b"".join(src.read_bytes().splitlines(keepends=True)[:400]))
        s["n2k"].append(d / "nmea/aava.csv")
    (d / "tab").mkdir()
    rows = ["time,lat,lon,depth (m),quality"] + [
        f"12:00:{k:02d}.0,59.{912000 + 7 * k},10.{752000 + 3 * k},{4.5 + 0.1 * k:.2f},{'A' if k % 9 else 'V'}"
        for k in range(30)]
    (d / "tab/a.csv").write_text("\n".join(rows) + "\n")
    rows = ["Latitude;Longitude;Depth;Timestamp"] + [
        f"59°54.{738 + k:03d}'N;10°45.{100 + k:03d}'E;{5 + 0.1 * k:.2f}".replace(".", ",", 1)[::1] + f";{1700000000 + k}"
        for k in range(30)]
    (d / "tab/b.csv").write_text("\n".join(rows) + "\n")
    rows = ["# exported", "easting northing depth"] + [f"{500000 + k}.5 {6640000 + 2 * k}.0 {7 + 0.05 * k:.2f}"
                                                       for k in range(30)]
    (d / "tab/c.txt").write_text("\n".join(rows) + "\n")
    s["table"] = [d / "tab/a.csv", d / "tab/b.csv", d / "tab/c.txt"]
    _write_humminbird(d / "hb1")
    s["humminbird"] = [d / "hb1"]
    if _powell_slice(d / "hb2"):
        s["humminbird"].append(d / "hb2")
    (d / "bags").mkdir()
    s["rosbag"] = _write_bags(d / "bags")
    (d / "params.json").write_text(json.dumps(_params_seed(), indent=1))
    s["params"] = [d / "params.json"]
    (d / "config.json").write_text(json.dumps(CONFIG_SEED, indent=1))
    (d / "config_min.json").write_text(json.dumps({"threshold": 0.7, "gate": False}))
    s["config"] = [d / "config.json", d / "config_min.json"]
    _write_rrd(d / "r.rrd")
    s["rrd"] = [d / "r.rrd"]
    return s


# ----------------------------------------------------------------------------------------------
# mutations (in the parent: cheap, seeded)


def mutate_bytes(rng: random.Random, b: bytes, others=()) -> tuple[str, bytes]:
    n = len(b)
    op = rng.choice(["truncate", "flip", "flip", "zero", "delete", "duplicate", "swap", "insert",
                     "bitflip", "wrong_kind"])
    if n == 0:
        op = "insert"
    i = rng.randrange(max(n, 1))
    L = max(1, min(n - i, int(rng.expovariate(1 / 16)) + 1))
    if op == "truncate":
        return op, b[:i]
    if op == "flip":
        a = bytearray(b)
        for _ in range(rng.randint(1, 8)):
            j = rng.randrange(n)
            a[j] ^= rng.randint(1, 255)
        return op, bytes(a)
    if op == "bitflip":
        a = bytearray(b)
        a[i] ^= 1 << rng.randrange(8)
        return op, bytes(a)
    if op == "zero":
        return op, b[:i] + bytes(L) + b[i + L:]
    if op == "delete":
        return op, b[:i] + b[i + L:]
    if op == "duplicate":
        return op, b[:i + L] + b[i:i + L] + b[i + L:]
    if op == "swap":
        j = rng.randrange(max(n, 1))
        i, j = sorted((i, j))
        L = max(1, min(L, (j - i) or 1))
        return op, b[:i] + b[j:j + L] + b[i + L:j] + b[i:i + L] + b[j + L:]
    if op == "insert":
        return op, b[:i] + bytes(rng.randrange(256) for _ in range(L)) + b[i:]
    other = rng.choice(list(others)) if others else b""
    k = rng.choice(["other", "empty", "random"])
    if k == "other" and other:
        return "wrong_kind", other
    if k == "empty":
        return "wrong_kind:empty", b""
    return "wrong_kind:random", bytes(rng.randrange(256) for _ in range(rng.randint(1, 300)))


def mutate_lines(rng: random.Random, b: bytes) -> tuple[str, bytes]:
    lines = b.splitlines(keepends=True)
    if len(lines) < 2:
        return mutate_bytes(rng, b)
    op = rng.choice(["delete", "duplicate", "swap", "reverse", "cut_line", "digit", "digit", "join",
                     "garbage_line", "drop_tail"])
    i = rng.randrange(len(lines))
    j = rng.randrange(len(lines))
    if op == "delete":
        del lines[i:i + rng.randint(1, 3)]
    elif op == "duplicate":
        lines.insert(j, lines[i])
    elif op == "swap":
        lines[i], lines[j] = lines[j], lines[i]
    elif op == "reverse":
        i, j = sorted((i, j))
        lines[i:j + 1] = lines[i:j + 1][::-1]
    elif op == "cut_line":
        ln = lines[i]
        lines[i] = ln[:rng.randrange(max(len(ln), 1))] + b"\n"
    elif op == "digit":
        ln = lines[i]
        pos = [k for k, c in enumerate(ln) if 48 <= c <= 57]
        if pos:
            k = rng.choice(pos)
            lines[i] = ln[:k] + bytes([48 + (ln[k] - 48 + rng.randint(1, 9)) % 10]) + ln[k + 1:]
    elif op == "join":
        if i + 1 < len(lines):
            lines[i:i + 2] = [lines[i].rstrip(b"\r\n") + lines[i + 1]]
    elif op == "garbage_line":
        lines.insert(i, bytes(rng.randrange(32, 127) for _ in range(rng.randint(1, 60))) + b"\n")
    elif op == "drop_tail":
        lines = lines[:i]
    return "line:" + op, b"".join(lines)


def _json_paths(doc, path=()):
    yield path
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _json_paths(v, path + (k,))
    elif isinstance(doc, list):
        for k, v in enumerate(doc):
            yield from _json_paths(v, path + (k,))


_WEIRD = ["NaN", "Infinity", "-Infinity", 1e308, -1e308, 10 ** 400, -1, 0, 1, True, False, None, "",
          "0.5", [], {}, [1, 2], {"x": 1}, 2 ** 63, -(2 ** 31), 1e-320, "x" * 200]


def mutate_json(rng: random.Random, b: bytes) -> tuple[str, bytes]:
    try:
        doc = json.loads(b)
    except (ValueError, UnicodeDecodeError):
        return mutate_bytes(rng, b)
    paths = list(_json_paths(doc))
    path = rng.choice(paths)
    op = rng.choice(["replace", "replace", "replace", "unknown_key", "delete_key", "wrap"])
    parent, key = None, None
    node = doc
    for k in path[:-1]:
        node = node[k]
    if path:
        parent, key = node, path[-1]
    v = rng.choice(_WEIRD)
    v = {"NaN": float("nan"), "Infinity": math.inf, "-Infinity": -math.inf}.get(v, v) if isinstance(v, str) else v
    if op == "replace":
        if parent is None:
            doc = v
        else:
            parent[key] = v
    elif op == "unknown_key":
        tgt = parent[key] if parent is not None else doc
        if not isinstance(tgt, dict):
            tgt = doc if isinstance(doc, dict) else None
        if tgt is None:
            doc = {"unknown_key": v}
        else:
            tgt[f"zz_{rng.randrange(100)}"] = v
    elif op == "delete_key":
        if parent is None:
            doc = {}
        elif isinstance(parent, dict):
            del parent[key]
        else:
            parent.pop(key)
    elif op == "wrap":
        if parent is None:
            doc = [doc]
        else:
            parent[key] = [parent[key]]
    return f"json:{op}:{'.'.join(map(str, path)) or '<top>'}", json.dumps(doc, allow_nan=True).encode()


def mutate_records(rng: random.Random, b: bytes, magic: bytes) -> tuple[str, bytes]:
    starts = [m.start() for m in re.finditer(re.escape(magic), b)]
    if len(starts) < 2:
        return mutate_bytes(rng, b)
    recs = [b[s:e] for s, e in zip(starts, starts[1:] + [len(b)])]
    head = b[:starts[0]]
    op = rng.choice(["delete", "duplicate", "swap", "reverse", "truncate_record", "flip_header"])
    i, j = rng.randrange(len(recs)), rng.randrange(len(recs))
    if op == "delete":
        del recs[i:i + rng.randint(1, 3)]
    elif op == "duplicate":
        recs.insert(j, recs[i])
    elif op == "swap":
        recs[i], recs[j] = recs[j], recs[i]
    elif op == "reverse":
        i, j = sorted((i, j))
        recs[i:j + 1] = recs[i:j + 1][::-1]
    elif op == "truncate_record":
        recs[i] = recs[i][:rng.randrange(len(recs[i]))]
    else:
        r = bytearray(recs[i])
        k = rng.randrange(4, min(len(r), 70))
        r[k] ^= rng.randint(1, 255)
        recs[i] = bytes(r)
    return "record:" + op, head + b"".join(recs)


def _parquet_rows(rng: random.Random, path: pathlib.Path, fix_manifest: pathlib.Path | None):
    import pyarrow.parquet as pq

    tab = pq.read_table(path)
    n = len(tab)
    if n == 0:
        return "rows:none"
    idx = list(range(n))
    op = rng.choice(["delete", "duplicate", "swap", "reverse"])
    i, j = rng.randrange(n), rng.randrange(n)
    if op == "delete":
        del idx[i]
    elif op == "duplicate":
        idx.insert(j, i)
    elif op == "swap":
        idx[i], idx[j] = idx[j], idx[i]
    else:
        idx = idx[::-1]
    pq.write_table(tab.take(idx), path, row_group_size=4)
    if fix_manifest is not None:
        m = json.loads(fix_manifest.read_text())
        for e in m["tables"].values():
            for p in e["parts"]:
                if p["file"] == path.name:
                    p["rows"] = len(idx)
        fix_manifest.write_text(json.dumps(m))
    return f"rows:{op}" + ("+manifest" if fix_manifest else "")


def make_case(reader: str, rng: random.Random, seed: pathlib.Path, out: pathlib.Path, others) -> str:
    """Write one damaged copy of ``seed`` at ``out``; returns the mutation's name."""
    if seed.is_dir():
        shutil.copytree(seed, out)
        files = sorted(p for p in out.rglob("*") if p.is_file())
        if reader == "log_manifest":
            f = out / "manifest.json"
            op, data = mutate_json(rng, f.read_bytes()) if rng.random() < 0.8 else mutate_bytes(rng, f.read_bytes())
            f.write_bytes(data)
            return op
        if reader == "log":
            parts = [p for p in files if p.suffix == ".parquet"]
            r = rng.random()
            f = rng.choice(parts)
            if r < 0.55:
                op, data = mutate_bytes(rng, f.read_bytes(), [p.read_bytes() for p in parts if p != f])
                f.write_bytes(data)
                return f"{f.name}:{op}"
            if r < 0.65:
                f.unlink()
                return f"{f.name}:removed"
            if r < 0.75 and len(parts) > 1:
                g = rng.choice([p for p in parts if p != f])
                shutil.copy(g, f)
                return f"{f.name}:replaced_by:{g.name}"
            return f"{f.name}:" + _parquet_rows(rng, f, out / "manifest.json" if rng.random() < 0.5 else None)
        if reader == "humminbird":
            son = [p for p in files if p.suffix.upper() == ".SON"]
            r = rng.random()
            if r < 0.7 or len(files) == len(son):
                f = rng.choice(son)
                op, data = (mutate_records(rng, f.read_bytes(), b"\xc0\xde\xab\x21") if rng.random() < 0.5
                            else mutate_bytes(rng, f.read_bytes()))
            else:
                f = rng.choice([p for p in files if p not in son])
                op, data = mutate_bytes(rng, f.read_bytes())
            f.write_bytes(data)
            return f"{f.name}:{op}"
        # a ROS 2 bag directory: the storage file or metadata.yaml
        f = rng.choice(files)
        b = f.read_bytes()
        op, data = mutate_lines(rng, b) if f.suffix == ".yaml" and rng.random() < 0.6 else mutate_bytes(rng, b)
        f.write_bytes(data)
        return f"{f.name}:{op}"
    b = seed.read_bytes()
    out.parent.mkdir(parents=True, exist_ok=True)
    if reader in ("params", "config"):
        r = rng.random()
        op, data = mutate_json(rng, b) if r < 0.7 else (mutate_lines(rng, b) if r < 0.8 else mutate_bytes(rng, b, others))
    elif reader in ("nmea0183", "n2k", "table"):
        op, data = mutate_lines(rng, b) if rng.random() < 0.6 else mutate_bytes(rng, b, others)
    else:
        op, data = mutate_bytes(rng, b, others)
    if data == b:  # make sure something changed
        data = b[:-1] if b else b"\x00"
        op += "+cut1"
    out.write_bytes(data)
    return op


# ----------------------------------------------------------------------------------------------
# readers and their checks (in the worker)


def _mono(a) -> bool:
    a = np.asarray(a, np.float64)
    a = a[np.isfinite(a)]
    return bool(np.all(np.diff(a) >= 0))


def _latlon(lat, lon) -> list:
    v = []
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    if np.any(np.abs(lat[np.isfinite(lat)]) > 90):
        v.append("latitude outside [-90, 90]")
    if np.any(np.abs(lon[np.isfinite(lon)]) > 180):
        v.append("longitude outside [-180, 180]")
    return v


def _depths(d, valid=None) -> list:
    d = np.asarray(d, np.float64)
    if valid is not None:
        d = d[np.asarray(valid, bool)]
    if not np.all(np.isfinite(d)):
        return ["a valid depth is not finite"]
    if np.any((d <= 0) | (d > 11000)):
        return ["a depth outside (0, 11000] m"]
    return []


def _run_log(path):
    from jaxfusion.io import log as L

    lg = L.open_log(path)
    out = {n: lg.read(n) for n in L.TABLES}
    chunks = list(lg.iter_chunks(0.25))
    return lg, out, chunks


def _check_log(res):
    from jaxfusion.io import log as L

    lg, out, chunks = res
    v = []
    for n in L.TIMED_TABLES:
        tab = out[n]
        if not _mono(tab.t) or not np.all(np.isfinite(tab.t)):
            v.append(f"{n}: t not finite and non-decreasing")
        parts = lg.manifest["tables"].get(n, {}).get("parts", [])
        rows = sum(p.get("rows") or 0 for p in parts)
        if all(isinstance(p.get("rows"), int) for p in parts) and rows != len(tab):  # "rows" is optional
            v.append(f"{n}: manifest says {rows} rows, {len(tab)} read")
        if lg.num_rows(n) != len(tab):
            v.append(f"{n}: num_rows says {lg.num_rows(n)}, {len(tab)} read")
        if sum(len(getattr(c, n)) for c in chunks) != len(tab):
            v.append(f"{n}: iter_chunks gives another row count than read")
        for p in parts:
            lo, hi = p.get("t_min"), p.get("t_max")
            if isinstance(lo, (int, float)) and len(tab) and lo < float(np.min(tab.t)) - 1e-9:
                v.append(f"{n}: manifest t_min before every row")
            if isinstance(hi, (int, float)) and len(tab) and hi > float(np.max(tab.t)) + 1e-9:
                v.append(f"{n}: manifest t_max after every row")
    v += _latlon(out["gps"].lat, out["gps"].lon)
    for n, cols in (("poses", ("x", "y", "z", "yaw")), ("ranges", ("min_range", "max_range", "fov")),
                    ("echoes", ("spacing",)), ("depth_images", ("fx", "fy", "cx", "cy"))):
        for c in cols:
            if not np.all(np.isfinite(getattr(out[n], c))):
                v.append(f"{n}.{c} not finite")
    for n, lc in (("clouds", "points"), ("depth_images", "depth"), ("echoes", "samples")):
        o = out[n].offsets
        if len(o) != len(out[n]) + 1 or (len(o) and o[-1] != len(getattr(out[n], lc))):
            v.append(f"{n}: offsets inconsistent")
    return False, v


def _run_nmea(path):
    from jaxfusion.io.nmea import read_nmea_depths
    return read_nmea_depths(path)


def _run_n2k(path):
    from jaxfusion.io.nmea import read_n2k_depths
    return read_n2k_depths(path)


def _check_fixes(r, *, tod: bool):
    # what the reader counts without skipping a line is reported damage too (the terrain
    # pipeline's report prints these counts)
    damage = bool(r.skipped) or r.n_bad_checksum > 0 or r.n_time_backwards > 0 or r.n_bad_position > 0 \
        or r.n_bad_offset > 0
    v = _depths(r.depth_m, r.valid) + _latlon(r.latitude_deg, r.longitude_deg)
    if np.any(np.diff(r.line) <= 0):
        v.append("line numbers not increasing")
    t = np.asarray(r.time_s, np.float64)
    t = t[np.isfinite(t)]
    if tod:
        if np.any((t < 0) | (t >= 86401)):
            v.append("time of day outside [0, 86400] s")
        back = np.diff(t)
        if np.any((back < 0) & (back > -43200)):  # a day's wrap is allowed
            v.append("time of day goes backwards")
    elif np.any(np.diff(t) < 0):
        v.append("time goes backwards")
    off = np.asarray(r.offset_m, np.float64)
    if np.any(np.abs(off[np.isfinite(off)]) > 100):
        v.append("transducer offset over 100 m")
    return damage, v


def _run_table(path):
    from jaxfusion.io.soundings import read_soundings_table
    return read_soundings_table(path)


def _check_table(r):
    damage = bool(r.skipped) or r.time_source.startswith("row order (time unreadable")
    d = np.asarray(r.depth_m)
    v = _depths(d[np.isfinite(d)], np.asarray(r.valid)[np.isfinite(d)])
    if r.geographic:
        v += _latlon(r.latitude_deg, r.longitude_deg)
    else:
        x, y = np.asarray(r.x_m), np.asarray(r.y_m)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            v.append("x / y not finite")
    if r.time_source == "column" and not _mono(r.time_s):
        v.append("times go backwards")
    if np.any(np.diff(r.line) <= 0):
        v.append("line numbers not increasing")
    return damage, v


def _run_humminbird(path):
    from jaxfusion.io.humminbird import read_recording
    return read_recording(path)


def _check_humminbird(r):
    damage = False
    v = []
    for name, b in r.beams.items():
        damage |= bool(b.skipped) or bool(b.gaps) or bool(b.index_problems)
        if np.any(np.diff(b.record_number) <= 0):
            v.append(f"{name}: record numbers not increasing")
        if not _mono(b.time_s) or np.any(b.time_s < 0):
            v.append(f"{name}: times go backwards or negative")
        v += [f"{name}: {x}" for x in _latlon(b.latitude_deg, b.longitude_deg)]
        if not np.all(np.isfinite(b.depth_m)) or np.any((b.depth_m < 0) | (b.depth_m > 11000)):
            v.append(f"{name}: depth outside [0, 11000] m")
        if b.amplitude.shape[0] != b.n_pings or b.mask.shape[0] != b.n_pings:
            v.append(f"{name}: amplitude has {b.amplitude.shape[0]} rows for {b.n_pings} pings")
        if np.any(b.mask.sum(1) != b.n_samples[: b.mask.shape[0]]) if b.mask.shape[0] <= b.n_pings else False:
            v.append(f"{name}: mask disagrees with n_samples")
        if not (math.isfinite(b.sample_spacing_m) and b.sample_spacing_m > 0):
            v.append(f"{name}: sample spacing not a positive number")
        if np.any(np.abs(b.speed_m_s) > 100):
            v.append(f"{name}: speed over 100 m/s")
    h = r.header
    if h is not None:
        damage |= bool(h.get("problems"))
        if not (-90 <= h["latitude_deg"] <= 90 and -180 <= h["longitude_deg"] <= 180):
            v.append("DAT position outside the globe")
        if h["n_records"] < 0 or h["length_ms"] < 0:
            v.append("DAT record count or length negative")
    return damage, v


def _run_rosbag(path):
    from jaxfusion.io import log as L
    from jaxfusion.io.rosbag import convert

    out = pathlib.Path(str(path) + ".out.jflog")
    rep = convert(path, out)
    lg = L.open_log(out) if rep.written else None
    tabs = {n: lg.read(n) for n in L.TIMED_TABLES} if lg is not None else {}
    return path, rep, tabs


def _check_rosbag(res):
    path, rep, tabs = res
    damage = rep.n_failed > 0
    v = []
    conv = sum(rep.converted.values())
    rows = sum(len(t) for n, t in tabs.items() if n != "poses")
    if tabs and rows < sum(n for t, n in rep.converted.items() if "odom" not in t):
        v.append(f"log holds {rows} sensor rows, the report says {conv} converted")
    if "gps" in tabs:
        v += _latlon(tabs["gps"].lat, tabs["gps"].lon)
    meta = pathlib.Path(path) / "metadata.yaml"
    if meta.is_file():
        try:
            import yaml
            md = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            for tm in md["topics_with_message_count"]:
                name, cnt = tm["topic_metadata"]["name"], int(tm["message_count"])
                if name in rep.messages and rep.messages[name] != cnt:
                    v.append(f"{name}: metadata.yaml says {cnt} messages, {rep.messages[name]} read")
        except Exception:  # noqa: BLE001 -- a metadata.yaml we cannot read is not a property
            pass
    return damage, v


def _run_params(path):
    import calib
    doc = calib.load_params(path)
    return doc, calib.model_from_params(path)


def _finite_leaves(x) -> bool:
    import jax
    for leaf in jax.tree_util.tree_leaves(x):
        a = np.asarray(leaf)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            return False
    return True


def _check_params(res):
    doc, model = res
    v = []
    if not _finite_leaves(model):
        v.append("model parameters not finite")
    f = doc.get("fov")
    if f is not None and not (0 < f < math.pi):
        v.append("fov outside (0, pi)")
    return False, v


def _run_config(path):
    from jaxfusion import cli
    return cli._params_from(argparse.Namespace(config=str(path), params=None))


def _check_config(p):
    v = []
    for k in ("gate", "use_camera", "use_ultrasound", "rolling"):
        if not isinstance(getattr(p, k), (bool, np.bool_)):
            v.append(f"{k} is {type(getattr(p, k)).__name__}, not bool")
    if not _finite_leaves(p):
        v.append("a parameter is not finite")
    th = float(p.threshold)
    if not 0 < th < 1:
        v.append("threshold outside (0, 1)")
    return False, v


def _run_rrd(path):
    from jaxfusion.viz.record import inspect_recording
    return inspect_recording(path)


def _check_rrd(info):
    v = []
    if not info["entities"]:
        v.append("no entity")
    span = info["time_range_s"]
    if span is not None and not (math.isfinite(span[0]) and math.isfinite(span[1]) and span[0] <= span[1]):
        v.append("time range not finite / ordered")
    if span is not None and (span[0] < 0):
        v.append("negative time")
    return False, v


# ---- CLI path cases: each case file is JSON {"argv": [...], "bad": the path at fault}

def cli_path_cases(d: pathlib.Path) -> list:
    """Every CLI path case (an input that is missing, a folder, empty, random bytes, below a
    plain file, a symbolic-link loop, a ``.tmp-*`` leftover; an output that is a plain file or
    below one), written as case files under ``d``; returns their paths."""
    d.mkdir(parents=True, exist_ok=True)
    _cli_seeds(d)
    plain = d / "plain"
    plain.write_text("x")
    inputs = {"missing": lambda q: q, "folder": lambda q: (q.mkdir(), q)[1],
              "empty": lambda q: (q.write_bytes(b""), q)[1],
              "random": lambda q: (q.write_bytes(random.Random(str(q)).randbytes(97)), q)[1],
              "below_a_file": lambda q: plain / q.name,
              "link_loop": lambda q: (os.symlink(q.name, q), q)[1],
              "tmp_leftover": lambda q: (q.with_name(f".tmp-{q.name}.abc123{q.suffix}").write_bytes(b"half"),
                                         q.with_name(f".tmp-{q.name}.abc123{q.suffix}"))[1]}
    # (what, file name, argv with {} for the path)
    takes = [("replay LOG", "x.jflog", ["replay", "{}", "--out", "{out}"]),
             ("sweep LOG", "x.jflog", ["sweep", "{}"]),
             ("replay --config", "c.json", ["replay", "{log}", "--config", "{}", "--out", "{out}"]),
             ("replay --params", "p.json", ["replay", "{log}", "--params", "{}", "--out", "{out}"]),
             ("inspect", "r.rrd", ["inspect", "{}"]),
             ("export", "m.map.npz", ["export", "{}", "--format", "costmap"]),
             ("convert", "b.bag", ["convert", "{}", "-o", "{out}"]),
             ("convert --mounts", "mounts.json", ["convert", "{bag}", "-o", "{out}", "--mounts", "{}"]),
             ("terrain", "B001.SON", ["terrain", "{}", "-o", "{out}/t.npz"])]
    cases = []
    for what, name, argv in takes:
        for kind, make in inputs.items():
            k = len(cases)
            case = d / f"{k:03d}"
            case.mkdir()
            bad = make(case / name)
            out = case / "out"
            fill = {"out": str(out), "log": str(case / "missing-log.jflog"), "bag": str(d / "seed.bag")}
            if what in ("replay --config", "replay --params"):  # the log must not be what fails first
                fill["log"] = str(_tiny_log(d))
            args = [a.replace("{}", str(bad)).format(**fill) if "{" in a else a for a in argv]
            f = case / "case.json"
            f.write_text(json.dumps({"what": f"{what}: {kind}", "argv": args, "bad": str(bad)}))
            cases.append(f)
    outputs = [("replay --out a plain file", ["replay", "{log}", "--out", "{plain}"], "{plain}"),
               ("replay --out below a plain file", ["replay", "{log}", "--out", "{plain}/o"], "{plain}"),
               ("convert -o a plain file", ["convert", "{bag}", "-o", "{plain}"], "{plain}"),
               ("convert -o a log", ["convert", "{bag}", "-o", "{log}"], "{log}"),
               ("terrain -o a folder", ["terrain", "{son}", "-o", "{folder}"], "{folder}"),
               ("terrain -o below a plain file", ["terrain", "{son}", "-o", "{plain}/t.npz"], "{plain}"),
               ("calibrate --out a folder", ["calibrate", "ultrasound", "--quick", "--out", "{folder}"], "{folder}"),
               ("export -o below a plain file", ["export", "{map}", "--format", "costmap", "-o", "{plain}/m.pgm"],
                "{plain}")]
    for what, argv, bad in outputs:
        k = len(cases)
        case = d / f"{k:03d}"
        case.mkdir()
        (case / "folder").mkdir()
        fill = {"plain": str(plain), "log": str(_tiny_log(d)), "folder": str(case / "folder"),
                "bag": str(d / "seed.bag"), "son": str(d / "seed-son"), "map": str(d / "seed.map.npz")}
        f = case / "case.json"
        f.write_text(json.dumps({"what": what, "argv": [a.format(**fill) for a in argv], "bad": bad.format(**fill)}))
        cases.append(f)
    return cases


def _tiny_log(d: pathlib.Path) -> pathlib.Path:
    log = d / "tiny.jflog"
    if not log.exists():
        from jaxfusion.sim.scenarios import run_scenario
        from jaxfusion.sim.to_log import write_simlog
        write_simlog(run_scenario("scenario2", 0, duration=1.0), log)
    return log


def _cli_seeds(d: pathlib.Path) -> None:
    """The valid inputs the output cases read (a bag, a Humminbird recording, a map)."""
    if not (d / "seed.bag").exists():
        (d / "bags").mkdir(parents=True, exist_ok=True)
        bags = _write_bags(d / "bags")
        src = next((b for b in bags if pathlib.Path(b).suffix == ".bag"), bags[0])
        (d / "seed.bag").symlink_to(pathlib.Path(src).resolve())
    if not (d / "seed-son").exists():
        _write_humminbird(d / "seed-son")
    if not (d / "seed.map.npz").exists():
        from jaxfusion.io.maps import save_map
        save_map(d / "seed.map.npz", costmap=np.zeros((4, 4), np.uint8), origin=(0.0, 0.0), resolution=0.1)


def _run_cli(path):
    """One CLI path case: exit 3 (bad input), 2 (usage) or 1 (the work failed) with one message
    naming the path at fault is documented; a traceback or another exit is a crash; exit 0 is a
    bad path accepted."""
    import contextlib
    import io

    from jaxfusion import cli

    case = json.loads(pathlib.Path(path).read_text())
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            try:
                rc = cli.main(case["argv"])
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else 2
    except Exception as e:  # noqa: BLE001 -- a traceback for a user's mistake
        return {"outcome": "crash", "detail": f"{case['what']}: {type(e).__name__}: {e}"[:400]}
    text = err.getvalue().strip()
    bad = case["bad"]
    named = bad in text or pathlib.Path(bad).name in text
    if "Traceback" in text or rc not in (0, 1, 2, 3):
        return {"outcome": "crash", "detail": f"{case['what']}: exit {rc}: {text[-200:]}"}
    if rc == 0:
        return {"outcome": "silent_detectable", "detail": f"{case['what']}: exit 0"}
    if not named:
        return {"outcome": "crash", "detail": f"{case['what']}: exit {rc}, message does not name {bad}: {text[:200]}"}
    return {"outcome": "documented", "detail": f"{case['what']}: exit {rc}"}


@dataclasses.dataclass(frozen=True)
class Reader:
    run: object
    check: object
    errors: tuple = (ValueError,)


def _errors_config():
    from jaxfusion.cli import InputError
    return (ValueError, InputError)


READERS = {
    "log": Reader(_run_log, _check_log),
    "log_manifest": Reader(_run_log, _check_log),
    "nmea0183": Reader(_run_nmea, lambda r: _check_fixes(r, tod=True)),
    "n2k": Reader(_run_n2k, lambda r: _check_fixes(r, tod=False)),
    "table": Reader(_run_table, _check_table),
    "humminbird": Reader(_run_humminbird, _check_humminbird),
    "rosbag": Reader(_run_rosbag, _check_rosbag),
    "params": Reader(_run_params, _check_params),
    "config": Reader(_run_config, _check_config, errors=None),
    "rrd": Reader(_run_rrd, _check_rrd),
    "cli_paths": Reader(_run_cli, None),
}
#: readers whose cases are a fixed list (:func:`cli_path_cases`), not seeded mutations
FIXED_CASES = {"cli_paths": cli_path_cases}


def classify(reader: str, path: str) -> dict:
    """Run one case in this process; ``{"outcome": ..., "detail": ...}``."""
    spec = READERS[reader]
    errors = spec.errors if spec.errors is not None else _errors_config()
    p = pathlib.Path(path)
    if spec.check is None:  # the run classifies its own case
        return spec.run(p)
    try:
        res = spec.run(p)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 -- a Rust panic is a BaseException
        msg = f"{type(e).__name__}: {e}"[:400]
        if isinstance(e, errors) and not isinstance(e, (UnicodeError,)):
            named = str(p) in str(e) or p.name in str(e)
            return {"outcome": "documented" if named else "crash",
                    "detail": msg if named else "message does not name the file: " + msg}
        tb = traceback.extract_tb(e.__traceback__)
        where = f" at {tb[-1].filename.rsplit('/', 2)[-1]}:{tb[-1].lineno}" if tb else ""
        return {"outcome": "crash", "detail": msg + where}
    try:
        damage, v = spec.check(res)
    except Exception as e:  # noqa: BLE001 -- the returned object breaks its own layout
        return {"outcome": "silent_detectable", "detail": f"checking the result failed: {type(e).__name__}: {e}"[:400]}
    if damage:
        return {"outcome": "damage", "detail": "; ".join(v)[:400], "violations": bool(v)}
    if v:
        return {"outcome": "silent_detectable", "detail": "; ".join(v)[:400]}
    return {"outcome": "silent_undetectable", "detail": ""}


def _serve() -> None:
    """Worker loop: ``reader<TAB>path`` lines in, one JSON line out per case."""
    import warnings
    warnings.simplefilter("ignore")
    import logging
    logging.disable(logging.CRITICAL)
    out = sys.stdout
    sys.stdout = sys.stderr  # a reader that prints must not break the protocol
    # import every reader now: a restart after a crash must not spend the next case's time limit
    # importing JAX and rerun
    import calib  # noqa: F401
    import jaxfusion.cli  # noqa: F401
    import jaxfusion.io.humminbird  # noqa: F401
    import jaxfusion.io.log  # noqa: F401
    import jaxfusion.io.nmea  # noqa: F401
    import jaxfusion.io.rosbag  # noqa: F401
    import jaxfusion.io.soundings  # noqa: F401
    import jaxfusion.viz.record  # noqa: F401
    out.write("ready\n")
    out.flush()
    for line in sys.stdin:
        reader, path = line.rstrip("\n").split("\t", 1)
        res = classify(reader, path)
        out.write(json.dumps(res) + "\n")
        out.flush()


# ----------------------------------------------------------------------------------------------
# the driver (in the parent)


class Worker:
    """A subprocess running :func:`_serve`, restarted after a hang or a death."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.proc = None

    def _start(self):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                   JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"), RUST_BACKTRACE="0")
        self.proc = subprocess.Popen([sys.executable, "-c", "import benchmarks._fuzz as F; F._serve()"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True, cwd=str(ROOT), env=env, bufsize=1)
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"fuzz worker did not start (exit {self.proc.poll()})")

    def run(self, reader: str, path: pathlib.Path) -> dict:
        if self.proc is not None and self.proc.poll() is not None:
            self.kill()
        if self.proc is None:
            self._start()
        self.proc.stdin.write(f"{reader}\t{path}\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], self.timeout_s)
        if not ready:
            self.kill()
            return {"outcome": "hang", "detail": f"no answer within {self.timeout_s} s"}
        line = self.proc.stdout.readline()
        if not line:
            rc = self.proc.wait()
            self.kill()
            how = f"killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
            return {"outcome": "crash", "detail": f"the reader's process {how}"}
        return json.loads(line)

    def kill(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            for f in (self.proc.stdin, self.proc.stdout):
                try:
                    f.close()
                except OSError:  # a pipe to a dead process
                    pass
            self.proc = None


@dataclasses.dataclass
class Tally:
    inputs: int = 0
    counts: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(OUTCOMES, 0))
    examples: dict = dataclasses.field(default_factory=dict)
    seconds: float = 0.0
    causes: dict = dataclasses.field(default_factory=dict)  # "outcome: detail" -> count, bad outcomes


def fuzz(readers=None, *, per_reader=1000, seed: int = 0, timeout_s: float = 10.0,
         workdir=None, keep_examples: int = 3, progress=None, seeds=None, worker=None) -> dict:
    """Run ``per_reader`` damaged inputs (an int, or ``{reader: int}``) through each reader;
    ``{reader: Tally}``.  ``seeds`` (from :func:`build_seeds`) and ``worker`` (a :class:`Worker`,
    left running) may be shared between calls."""
    names = list(READERS) if readers is None else list(readers)
    tmp = pathlib.Path(workdir) if workdir else pathlib.Path(tempfile.mkdtemp(prefix="jf-fuzz-"))
    seeds = build_seeds(tmp / "seeds") if seeds is None else seeds
    others = [p.read_bytes() for ps in seeds.values() for p in ps if p.is_file() and p.stat().st_size < 200_000]
    own = worker is None
    worker = Worker(timeout_s) if own else worker
    out = {}
    try:
        for name in names:
            rng = random.Random(f"{seed}:{name}")
            tally = Tally()
            t0 = time.perf_counter()
            if name in FIXED_CASES:  # every case once
                cases = FIXED_CASES[name](tmp / "cases" / name)
                for k, case in enumerate(cases):
                    res = worker.run(name, case)
                    tally.inputs += 1
                    tally.counts[res["outcome"]] += 1
                    if res["outcome"] in ("crash", "hang", "silent_detectable"):
                        what = json.loads(case.read_text())["what"]
                        tally.causes[f'{res["outcome"]}: {what}: {res["detail"]}'[:200]] = 1
                    if progress:
                        progress(name, k + 1, len(cases))
                tally.seconds = time.perf_counter() - t0
                out[name] = tally
                continue
            total = per_reader[name] if isinstance(per_reader, dict) else per_reader
            for k in range(total):
                s = rng.choice(seeds[name])
                case_dir = tmp / "cases" / name / f"{k:05d}"
                case = case_dir / s.name
                op = make_case(name, rng, s, case, [o for o in others if o != (s.read_bytes() if s.is_file() else b"")])
                res = worker.run(name, case)
                tally.inputs += 1
                tally.counts[res["outcome"]] += 1
                if res["outcome"] in ("crash", "hang", "silent_detectable"):
                    cause = f'{res["outcome"]}: ' + re.sub(r"\d+(\.\d+)?", "N", res["detail"].split(str(case))[-1])[:120]
                    tally.causes[cause] = tally.causes.get(cause, 0) + 1
                ex = tally.examples.get(res["outcome"], [])
                if res["outcome"] in ("crash", "hang", "silent_detectable") and len(ex) < keep_examples:
                    tally.examples[res["outcome"]] = ex
                    keep = tmp / "kept" / name / f"{k:05d}"
                    shutil.copytree(case_dir, keep, dirs_exist_ok=True)
                    ex.append({"case": str(keep / s.name), "seed": s.name, "mutation": op, "detail": res["detail"]})
                shutil.rmtree(case_dir, ignore_errors=True)
                if progress:
                    progress(name, k + 1, total)
            tally.seconds = time.perf_counter() - t0
            out[name] = tally
    finally:
        if own:
            worker.kill()
    return out


# ---- kill and resume: `jaxfusion replay` SIGKILLed mid-run, then --resume

def _replay_proc(log, out, cache, *extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               JAXFUSION_CACHE_DIR=str(cache), JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    return subprocess.Popen([sys.executable, "-m", "jaxfusion", "replay", str(log), "--out", str(out), "--chunk-s",
                             "0.5", *map(str, extra)], env=env, cwd=str(ROOT), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _chunks_done(state: pathlib.Path) -> int:
    try:
        with np.load(state, allow_pickle=False) as z:
            return int(json.loads(str(z["meta"]))["chunk"])
    except (OSError, ValueError, KeyError):
        return 0


def replay_outputs(out: pathlib.Path, log: pathlib.Path) -> dict:
    """What a replay of ``log`` left in ``out``, to compare two runs: every recorded series
    (entity -> steps, times, values), the summary entry without its paths and the map arrays."""
    from jaxfusion.viz.record import read_recording

    rec = {k: (v.steps.tobytes(), v.times.tobytes(), [np.asarray(x).tobytes() for x in v.values])
           for k, v in read_recording(out / f"{log.name}.rrd").items()}
    entry = dict(json.loads((out / "replay_summary.json").read_text())["logs"][str(log)])
    entry.pop("map"), entry.pop("recording")
    with np.load(out / f"{log.name}.map.npz") as z:
        arrays = {k: z[k].tobytes() for k in z.files}
    return {"recording": rec, "summary": entry, "map": arrays}


def _file_bytes(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def fuzz_resume(runs: int = 3, *, seed: int = 0, workdir=None, timeout_s: float = 600.0, progress=None) -> Tally:
    """``runs`` replays of a small simulated log (3 s, 0.5 s chunks), each SIGKILLed once a
    random number of chunks is done (plus a random 0-300 ms, so the kill also lands between a
    segment and its state), then resumed, and compared with an uninterrupted run: recording
    frame by frame, summary and map.  Then ``--resume`` of the finished folder must leave every
    file byte-identical.  ``documented``: both hold; ``silent_detectable``: something differs;
    ``crash``: a run or resume failed; ``hang``: over ``timeout_s``."""
    from jaxfusion.sim.scenarios import run_scenario
    from jaxfusion.sim.to_log import write_simlog

    rng = random.Random(f"{seed}:resume")
    d = pathlib.Path(workdir or tempfile.mkdtemp(prefix="jf-fuzz-")) / "resume"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    log, cache = d / "s2.jflog", d / "xla"
    write_simlog(run_scenario("scenario2", 0, duration=3.0), log)
    tally = Tally()
    t0 = time.perf_counter()
    full = _replay_proc(log, d / "full", cache)
    _, err = full.communicate(timeout=timeout_s)
    if full.returncode != 0:
        raise RuntimeError(f"the uninterrupted replay failed: {err[-400:]}")
    ref = replay_outputs(d / "full", log)
    n_chunks = _chunks_done(d / "full" / f"{log.name}.state" / "replay_state.npz")

    def bad(outcome, detail):
        tally.counts[outcome] += 1
        tally.causes[f"{outcome}: {detail}"[:200]] = tally.causes.get(f"{outcome}: {detail}"[:200], 0) + 1

    for k in range(runs):
        tally.inputs += 1
        out = d / f"cut{k}"
        state = out / f"{log.name}.state" / "replay_state.npz"
        target = rng.randint(1, max(1, n_chunks - 1))
        extra = rng.uniform(0.0, 0.3)
        p = _replay_proc(log, out, cache)
        t_start = time.monotonic()
        while p.poll() is None and _chunks_done(state) < target and time.monotonic() - t_start < timeout_s:
            time.sleep(0.01)
        time.sleep(extra)
        killed = p.poll() is None
        p.kill()
        p.communicate()
        r = _replay_proc(log, out, cache, "--resume")
        try:
            _, err = r.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            r.kill()
            r.communicate()
            bad("hang", f"run {k}: --resume over {timeout_s:g} s")
            continue
        if r.returncode != 0:
            bad("crash", f"run {k}: --resume exit {r.returncode}: {err.strip()[-200:]}")
            continue
        got = replay_outputs(out, log)
        diff = [part for part in ref if got[part] != ref[part]]
        before = _file_bytes(out)
        again = _replay_proc(log, out, cache, "--resume")
        stdout, err = again.communicate(timeout=timeout_s)
        if again.returncode != 0 or "complete already" not in stdout:
            diff.append(f"--resume of the finished folder: exit {again.returncode}")
        elif _file_bytes(out) != before:
            diff.append("--resume of the finished folder changed files")
        if diff:
            bad("silent_detectable", f"run {k} (killed after chunk {target} + {extra:.2f} s): {', '.join(diff)} differ")
        else:
            tally.counts["documented"] += 1
            tally.examples.setdefault("runs", []).append({"killed_after_chunks": target, "extra_s": round(extra, 3),
                                                          "killed_mid_run": killed})
        if progress:
            progress("resume", k + 1, runs)
    tally.seconds = time.perf_counter() - t0
    return tally


def table(results: dict) -> str:
    head = ["reader", "inputs", "documented error", "damage reported", "crash", "hang",
            "silent detectable", "silent undetectable", "s"]
    rows = [[n, str(t.inputs)] + [str(t.counts[o]) for o in OUTCOMES] + [f"{t.seconds:.0f}"]
            for n, t in results.items()]
    tot = [sum(t.inputs for t in results.values())] + [sum(t.counts[o] for t in results.values()) for o in OUTCOMES]
    rows.append(["total"] + [str(x) for x in tot] + [f"{sum(t.seconds for t in results.values()):.0f}"])
    w = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    lines = ["| " + " | ".join(h.ljust(w[i]) for i, h in enumerate(head)) + " |",
             "|" + "|".join("-" * (x + 2) for x in w) + "|"]
    lines += ["| " + " | ".join(c.ljust(w[i]) for i, c in enumerate(r)) + " |" for r in rows]
    return "\n".join(lines)


def summary(results: dict) -> dict:
    return {"crashes": sum(t.counts["crash"] for t in results.values()),
            "hangs": sum(t.counts["hang"] for t in results.values()),
            "silent_detectable": sum(t.counts["silent_detectable"] for t in results.values()),
            "inputs": sum(t.inputs for t in results.values()),
            "per_reader": {n: dict(t.counts, inputs=t.inputs, examples=t.examples, causes=t.causes)
                           for n, t in results.items()}}
