"""Every reader under seeded damaged inputs (the harness of ``benchmarks/fuzz_readers.py``, fewer
cases): no crash and no hang per reader; the silent-detectable counts are printed.

The ``--config`` reader (``jaxfusion.cli._params_from``) is fuzzed by the benchmark only: it
still raises errors that do not name the file (reported in issue 21), and its file is not this
suite's to fix.
"""

import pathlib
import struct
import sys

import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from jaxfusion.io import humminbird as H
from jaxfusion.io import nmea

ROOT = pathlib.Path(__file__).resolve().parents[3]
if str(ROOT) not in sys.path:  # the harness lives with the benchmark that shares it
    sys.path.insert(0, str(ROOT))
from benchmarks import _fuzz as F  # noqa: E402

# cases per reader, sized so the whole file runs in about a minute on 2 loaded cores
CASES = {"log": 60, "log_manifest": 120, "nmea0183": 300, "n2k": 300, "table": 300, "humminbird": 150,
         "rosbag": 80, "params": 250, "rrd": 12, "config": 150}
# rrd: each case starts the child process inspect reads in (about 3 s on 2 cores), so the suite
# holds few of them; benchmarks/fuzz_readers.py runs 1,000


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    seeds = F.build_seeds(d / "seeds")
    worker = F.Worker(timeout_s=10.0)
    yield d, seeds, worker
    worker.kill()


@pytest.mark.slow
@pytest.mark.parametrize("reader", list(CASES))
def test_damaged_inputs_never_crash_or_hang_the_reader(harness, reader, capsys):
    d, seeds, worker = harness
    res = F.fuzz([reader], per_reader=CASES, seed=7, workdir=d / reader, seeds=seeds, worker=worker)[reader]
    with capsys.disabled():
        print(f"\n  fuzz {reader}: {res.inputs} inputs, " + ", ".join(f"{k} {v}" for k, v in res.counts.items()))
    assert res.inputs == CASES[reader]
    assert res.counts["crash"] == 0, res.examples.get("crash")
    assert res.counts["hang"] == 0, res.examples.get("hang")


def test_the_mutations_are_seeded_and_change_their_input():
    import random

    b = bytes(range(256)) * 4
    for k in range(200):
        op1, out1 = F.mutate_bytes(random.Random(k), b, [b"other"])
        op2, out2 = F.mutate_bytes(random.Random(k), b, [b"other"])
        assert (op1, out1) == (op2, out2)
    op, out = F.mutate_json(random.Random(3), b'{"a": {"b": [1, 2]}, "c": 1.5}')
    assert op.startswith("json:") and out != b'{"a": {"b": [1, 2]}, "c": 1.5}'


@hsettings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=400))
def test_any_bytes_to_the_nmea_reader_are_read_or_refused_naming_the_file(tmp_path, data):
    p = tmp_path / "any.log"
    p.write_bytes(data)
    try:
        r = nmea.read_nmea_depths(p)
    except ValueError as e:
        assert str(p) in str(e)
    else:
        assert len(r.depth_m) == len(r.line) == len(r.valid)


@hsettings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300), st.integers(0, 2))
def test_any_bytes_around_son_records_are_read_or_refused_naming_the_file(tmp_path, data, where):
    recs = [F._son_record(10 * k, 200 * k, depth_dm=30 + 3 * k) for k in range(4)]
    recs.insert(where, data)  # garbage before, between or after records
    if where == 2:
        recs[1] = recs[1][: len(recs[1]) // 2]  # and a record cut short
    p = tmp_path / "B001.SON"
    p.write_bytes(b"".join(recs) + struct.pack(">I", len(data)))
    try:
        beam = H.read_son(p)
    except ValueError as e:
        assert str(p) in str(e)
    else:
        assert beam.amplitude.shape[0] == beam.mask.shape[0] == beam.n_pings
        assert (beam.record_number[1:] > beam.record_number[:-1]).all()
