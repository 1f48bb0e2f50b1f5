"""``jaxfusion replay`` killed with SIGKILL mid-run and resumed loses nothing: the recording has
every frame of an uninterrupted run, frame by frame, and the summary is the same; ``--resume``
of a finished folder changes no file; temporary files of a killed run are removed."""

import hashlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxfusion import cli
from jaxfusion.sim.scenarios import run_scenario
from jaxfusion.sim.to_log import write_simlog
from jaxfusion.viz.record import RecordingError, inspect_recording, read_recording

CHUNK_S = "0.5"
ROOT = pathlib.Path(__file__).resolve().parents[2]


def _replay(log, out, cache, *extra):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "JAXFUSION_CACHE_DIR": str(cache)}
    return subprocess.Popen([sys.executable, "-m", "jaxfusion", "replay", str(log), "--out", str(out),
                             "--chunk-s", CHUNK_S, *extra], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _files(folder: pathlib.Path) -> dict:
    """``{relative path: (sha256, mtime_ns, inode)}`` of every file under ``folder``."""
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns,
                                         p.stat().st_ino)
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    log = d / "s2.jflog"
    write_simlog(run_scenario("scenario2", 0, duration=3.0), log)
    cache = d / "xla"
    full, cut = d / "full", d / "cut"
    # the uninterrupted run first: it fills the compilation cache, so the run to kill (and the
    # resumed one) compile nothing (side by side, both compiled the same scan at once)
    a = _replay(log, full, cache)
    _, err = a.communicate(timeout=300)
    assert a.returncode == 0, err
    b = _replay(log, cut, cache)
    state = cut / f"{log.name}.state" / "replay_state.npz"
    t0 = time.monotonic()
    while not state.exists() and b.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.005)
    b.send_signal(signal.SIGKILL)
    b.communicate()
    assert b.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_files = _files(cut)
    r = _replay(log, cut, cache, "--resume")
    out, err = r.communicate(timeout=300)
    assert r.returncode == 0, err
    return log, full, cut, cache, killed_files, out


def test_a_killed_replay_stopped_after_a_chunk_and_before_its_recording(killed_and_resumed):
    log, full, cut, cache, killed_files, out = killed_and_resumed
    # the kill came after a finished chunk: its state is there, the run's outputs are not
    assert f"{log.name}.state/replay_state.npz" in killed_files
    assert f"{log.name}.rrd" not in killed_files and "replay_summary.json" not in killed_files


def test_a_killed_and_resumed_recording_has_every_frame_of_an_uninterrupted_one(killed_and_resumed):
    log, full, cut, cache, killed_files, out = killed_and_resumed
    a, b = full / f"{log.name}.rrd", cut / f"{log.name}.rrd"
    ia, ib = inspect_recording(a, isolate=False), inspect_recording(b, isolate=False)
    assert ia["entities"] == ib["entities"]
    for name in ("step", "time"):
        assert ia["timelines"][name] == ib["timelines"][name]
    assert ia["frames"] > 3
    ra, rb = read_recording(a), read_recording(b)
    assert sorted(ra) == sorted(rb) and "map/fused" in ra
    for entity, sa in ra.items():
        sb = rb[entity]
        np.testing.assert_array_equal(sa.steps, sb.steps, err_msg=entity)
        np.testing.assert_array_equal(sa.times, sb.times, err_msg=entity)
        assert len(sa.values) == len(sb.values)
        for va, vb in zip(sa.values, sb.values):
            np.testing.assert_array_equal(va, vb, err_msg=entity)


def test_a_killed_and_resumed_replay_writes_the_summary_and_map_of_an_uninterrupted_one(killed_and_resumed):
    log, full, cut, cache, killed_files, out = killed_and_resumed
    sa = json.loads((full / "replay_summary.json").read_text())["logs"][str(log)]
    sb = json.loads((cut / "replay_summary.json").read_text())["logs"][str(log)]
    for k in ("map", "recording"):
        sa.pop(k), sb.pop(k)
    assert sa == sb and sa["readings"]["hit"] > 0
    with np.load(full / f"{log.name}.map.npz") as ma, np.load(cut / f"{log.name}.map.npz") as mb:
        assert sorted(ma.files) == sorted(mb.files)
        for k in ma.files:
            np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
    # the segments went into the recording and are gone
    assert not (cut / f"{log.name}.state" / "recording").exists()


def _resume_in_process(log, out, capsys) -> tuple[int, str, str]:
    # a finished folder compiles nothing: the CLI as a user types it, in this process
    rc = cli.main(["replay", str(log), "--out", str(out), "--chunk-s", CHUNK_S, "--resume"])
    c = capsys.readouterr()
    return rc, c.out, c.err


def test_resume_of_a_finished_folder_changes_no_file_and_says_it_was_complete(killed_and_resumed, capsys):
    log, full, cut, cache, killed_files, out = killed_and_resumed
    before = _files(full)
    rc, stdout, err = _resume_in_process(log, full, capsys)
    assert rc == cli.EXIT_OK, err
    assert "complete already" in stdout and "no file changed" in stdout
    assert _files(full) == before


def test_the_temporary_files_of_a_killed_run_are_removed_and_inspect_refuses_them(killed_and_resumed, capsys):
    log, full, cut, cache, killed_files, out = killed_and_resumed
    leftovers = [cut / f".tmp-{log.name}.rrd.abc123.rrd", cut / f"{log.name}.state" / ".tmp-replay_state.npz.x.npz",
                 cut / f"{log.name}.state" / "recording" / ".tmp-seg-000001.rrd.y.rrd"]
    for p in leftovers:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"half a file")
    with pytest.raises(RecordingError, match=r"temporary file of a write that did not finish.*s2\.jflog\.rrd"):
        inspect_recording(leftovers[0])
    assert cli.main(["inspect", str(leftovers[0])]) == cli.EXIT_INPUT
    assert "temporary file" in capsys.readouterr().err
    before = {k: v for k, v in _files(cut).items() if ".tmp-" not in k}
    rc, stdout, err = _resume_in_process(log, cut, capsys)
    assert rc == cli.EXIT_OK, err
    assert "removed 3 temporary file(s)" in err
    assert not any(p.exists() for p in leftovers)
    assert {k: v for k, v in _files(cut).items() if ".tmp-" not in k} == before
