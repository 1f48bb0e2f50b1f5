"""The ``jaxfusion`` command: every subcommand's help, outputs, and exit codes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from jaxfusion import cli
from jaxfusion.io.maps import load_map, save_map
from jaxfusion.sim.scenarios import run_scenario
from jaxfusion.sim.to_log import write_simlog
from jaxfusion.viz.record import RecordingError, inspect_recording, read_recording

SUBCOMMANDS = ["demo", "replay", "sweep", "calibrate", "experiment", "convert", "terrain", "inspect", "export"]


@pytest.mark.parametrize("sub", SUBCOMMANDS)
def test_every_subcommand_has_help(sub, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([sub, "--help"])
    assert e.value.code == 0
    assert "usage: jaxfusion " + sub in capsys.readouterr().out


def test_every_positional_argument_has_help():
    sub = cli.build_parser()._subparsers._group_actions[0]
    missing = [(name, a.dest) for name, p in sub.choices.items() for a in p._actions
               if not a.option_strings and not a.help]
    assert missing == []


def test_unknown_subcommand_is_a_usage_error():
    with pytest.raises(SystemExit) as e:
        cli.main(["frobnicate"])
    assert e.value.code == cli.EXIT_USAGE


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    log = d / "s2.jflog"
    write_simlog(run_scenario("scenario2", 0, duration=3.0), log)
    out = d / "out"
    rc = cli.main(["replay", str(log), "--out", str(out), "--chunk-s", "1.5"])
    return d, log, out, rc


def test_replay_writes_a_map_a_summary_and_a_recording(replayed):
    d, log, out, rc = replayed
    assert rc == cli.EXIT_OK
    summary = json.loads((out / "replay_summary.json").read_text())
    entry = summary["logs"][str(log)]
    assert entry["occupied_cells"] > 20 and entry["readings"]["hit"] > 0
    m = load_map(entry["map"])
    assert set(np.unique(m["costmap"])) <= {0, 254, 255}
    info = inspect_recording(entry["recording"])
    assert "/map/fused" in info["entities"] and info["frames"] >= 2


def test_inspect_prints_what_the_library_reads(replayed, capsys):
    d, log, out, rc = replayed
    rrd = out / f"{log.name}.rrd"
    info = inspect_recording(rrd)
    assert cli.main(["inspect", str(rrd), "--json"]) == cli.EXIT_OK
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(info))
    assert cli.main(["inspect", str(rrd)]) == cli.EXIT_OK
    text = capsys.readouterr().out
    assert f"{rrd}: loads; {len(info['entities'])} entities, {len(info['timelines'])} timelines" in text
    step = info["timelines"]["step"]
    assert f"  timeline step (sequence): {step['frames']} frames, {step['range'][0]} - {step['range'][1]}" in text
    assert "  /map/fused: SegmentationImage" in text


def test_replay_with_a_missing_log_among_good_ones_exits_1_and_names_it(replayed, tmp_path, capsys):
    d, log, out, rc = replayed
    rc = cli.main(["replay", str(log), str(tmp_path / "missing.jflog"), "--out", str(tmp_path / "o"),
                   "--chunk-s", "1.5", "--record-every", "0"])
    assert rc == cli.EXIT_FAILED
    assert "missing.jflog" in capsys.readouterr().err
    summary = json.loads((tmp_path / "o" / "replay_summary.json").read_text())
    assert str(log) in summary["logs"] and len(summary["failed"]) == 1


def test_replay_maps_logs_in_threads_as_it_maps_them_one_at_a_time(replayed, tmp_path, monkeypatch):
    import threading

    from jaxfusion.replay import jobs
    d, log, out, rc = replayed
    other = tmp_path / "s1.jflog"
    write_simlog(run_scenario("scenario1", 1, duration=2.0), other)
    one_log, threads = jobs.replay_to_folder, {}

    def recording_thread(path, *a, **kw):
        threads.setdefault(workers, set()).add(threading.current_thread().name)
        return one_log(path, *a, **kw)

    monkeypatch.setattr(jobs, "replay_to_folder", recording_thread)
    runs = {}
    for workers in ("1", "2"):
        o = tmp_path / f"w{workers}"
        assert cli.main(["replay", str(log), str(other), "--out", str(o), "--chunk-s", "1.5", "--record-every", "0",
                         "--workers", workers]) == cli.EXIT_OK
        runs[workers] = json.loads((o / "replay_summary.json").read_text())["logs"]
    assert threads["1"] == {threading.main_thread().name}
    assert len(threads["2"]) == 2 and all(t.startswith("jaxfusion-replay-log") for t in threads["2"])
    assert list(runs["2"]) == [str(log), str(other)]  # the order given, whichever log finished first
    for path in (log, other):
        one, two = runs["1"][str(path)], runs["2"][str(path)]
        assert {k: v for k, v in one.items() if k != "map"} == {k: v for k, v in two.items() if k != "map"}
        a, b = load_map(one["map"]), load_map(two["map"])
        np.testing.assert_array_equal(a["costmap"], b["costmap"])
        np.testing.assert_array_equal(a["us_prob"], b["us_prob"])


@pytest.mark.parametrize("bad", ["0", "-1", "two"])
def test_replay_workers_must_be_a_positive_integer(bad, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["replay", "some.jflog", "--workers", bad])
    assert e.value.code == cli.EXIT_USAGE
    assert f"expected a positive integer, got '{bad}'" in capsys.readouterr().err


def test_replay_of_only_missing_logs_is_an_input_error(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path / "nope.jflog")]) == cli.EXIT_INPUT
    assert "nope.jflog: no such log" in capsys.readouterr().err


def _log_without_poses(path):
    from jaxfusion.io.log import LogWriter

    with LogWriter(path) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges([0.0, 0.1, 0.2], "us0", [1.0, 1.1, 1.2], min_range=0.05, max_range=3.0, fov=0.5)
    return path


def _log_with_a_bad_cloud_late(log, path):
    """A copy of ``log`` whose last camera frame holds 4 values (not x, y, z triples): the log
    opens, and the frame fails when its chunk is read."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    shutil.copytree(log, path)
    part = next(path.glob("clouds-*.parquet"))
    t = pq.read_table(part)
    i = t.schema.get_field_index("points")
    pts = t.column("points").to_pylist()
    pts[-1] = pts[-1][:4]
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(pts, t.schema.field(i).type)), part)
    return path


def _bad_logs(tmp_path, log):
    """Logs that are not usable as they stand, and a piece of the one line each gets."""
    notalog = tmp_path / "notalog"
    notalog.mkdir()
    (notalog / "notes.txt").write_text("not a log")
    return {"not a log": (notalog, "notalog/manifest.json: not a jaxfusion log: manifest.json is missing"),
            "no poses": (_log_without_poses(tmp_path / "still.jflog"), "still.jflog: the log has no robot poses"),
            "bad cloud": (_log_with_a_bad_cloud_late(log, tmp_path / "badcloud.jflog"),
                          "clouds-00000.parquet, field 'points', row")}


def _errors(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return [line for line in err.splitlines() if "[" not in line]  # progress bars aside


def test_replay_of_a_directory_that_is_not_a_log_exits_3_with_one_line(tmp_path, capsys):
    d = tmp_path / "photos"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"jpg")
    assert cli.main(["replay", str(d), "--out", str(tmp_path / "o")]) == cli.EXIT_INPUT
    assert _errors(capsys) == [f"error: {d}/manifest.json: not a jaxfusion log: manifest.json is missing"]


def test_replay_of_a_log_without_poses_exits_3_saying_how_to_convert_it_with_poses(tmp_path, capsys):
    log = _log_without_poses(tmp_path / "still.jflog")
    assert cli.main(["replay", str(log), "--out", str(tmp_path / "o")]) == cli.EXIT_INPUT
    (line,) = _errors(capsys)
    assert line.startswith(f"error: {log}: the log has no robot poses; ")
    # the fix in convert's own syntax, with flags convert has
    assert "`jaxfusion convert BAG -o LOG --static-pose X,Y,YAW`" in line
    opts = {o for a in cli.build_parser()._subparsers._group_actions[0].choices["convert"]._actions
            for o in a.option_strings}
    assert {"-o", "--static-pose", "--topics", "--base-frame"} <= opts
    assert "--topics" in line and "--base-frame" in line


@pytest.mark.parametrize("which", ["not a log", "no poses", "bad cloud"])
def test_sweep_reports_a_bad_log_as_replay_does(replayed, tmp_path, capsys, which):
    d, log, out, rc = replayed
    bad, piece = _bad_logs(tmp_path, log)[which]
    lines = {}
    for sub, extra in (("replay", ["--out", str(tmp_path / "o"), "--record-every", "0"]),
                       ("sweep", ["--threshold", "0.6", "--sigma-r", "0.04"])):
        assert cli.main([sub, str(bad), "--chunk-s", "1.5", *extra]) == cli.EXIT_INPUT, sub
        lines[sub] = _errors(capsys)
    assert lines["sweep"] == lines["replay"]
    (line,) = lines["replay"]
    assert line.startswith("error: ") and piece in line


def test_sweep_names_a_bad_log_exits_1_and_prints_each_good_logs_occupied_cells_as_sweep_json_holds_them(
        replayed, tmp_path, capsys):
    import re
    import shutil

    d, log, out, rc = replayed
    other = tmp_path / "copy.jflog"
    shutil.copytree(log, other)
    bad = _log_without_poses(tmp_path / "still.jflog")
    assert cli.main(["sweep", str(log), str(bad), str(other), "--chunk-s", "1.5", "--threshold", "0.6,0.7",
                     "--sigma-r", "0.04", "--out", str(tmp_path / "o")]) == cli.EXIT_FAILED
    cap = capsys.readouterr()
    assert f"error: {bad}: the log has no robot poses" in cap.err and "1 of 3 logs failed" in cap.err
    assert "Traceback" not in cap.err
    lines = cap.out.splitlines()
    rows = json.loads((tmp_path / "o" / "sweep.json").read_text())["rows"]
    assert len(lines) == len(rows) == 2
    for line, row in zip(lines, rows):
        a, b = row["occupied_cells"]
        assert a > 0 and a == b  # a copy of the log maps the same
        assert re.fullmatch(rf"threshold +{row['threshold']:.2f}  sigma_r +0\.040  "
                            rf"occupied s2\.jflog {a}, copy\.jflog {b}  gate C {row['gate_C']} beams", line), line


def test_replay_summary_counts_each_reading_of_the_log_once_and_prints_the_ignored_ones(tmp_path, capsys):
    from jaxfusion.io.log import LogWriter

    # 7 readings (3 hits, a NaN, a no-echo, one too close, one out of range), up to 3 a step
    t = [0.01, 0.02, 0.03, 0.15, 0.25, 0.26, 0.45]
    r = [1.0, 1.2, np.nan, np.inf, -np.inf, 5.0, 2.0]
    log = tmp_path / "seven.jflog"
    with LogWriter(log) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges(t, "us0", r, min_range=0.05, max_range=4.0, fov=0.5)
        w.write_poses([0.0, 0.5], [0.0, 0.1], [0.0, 0.0], 0.0)
    assert cli.main(["replay", str(log), "--out", str(tmp_path / "o"), "--record-every", "0"]) == cli.EXIT_OK
    readings = json.loads((tmp_path / "o" / "replay_summary.json").read_text())["logs"][str(log)]["readings"]
    assert {k: readings[k] for k in ("hit", "no_echo", "too_close", "ignored")} == \
        {"hit": 3, "no_echo": 1, "too_close": 1, "ignored": 2}
    # the line a user reads says so too: the NaN and the 5 m reading (beyond max_range 4) ignored
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("seven.jflog: ")]
    assert "3 echoes, 1 no-echo, 1 too close, 2 ignored (NaN or out of range), gate A/B/C " in line


def test_replay_recording_is_stamped_with_the_logs_own_times_and_carries_the_path_and_cones(tmp_path):
    from jaxfusion.io.log import LogWriter, open_log

    # 2.05 s of log, replayed in one 5 s chunk: the recording must end with the log, not the chunk
    t = np.linspace(0.0, 2.0, 21)
    log = tmp_path / "walk.jflog"
    with LogWriter(log) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges(t, "us0", np.where(np.arange(21) % 3 == 0, np.inf, 1.5), min_range=0.05, max_range=3.0,
                       fov=0.5)
        w.write_poses([0.0, 2.05], [0.0, 1.0], [0.0, 0.0], 0.0)
    t0, t1 = open_log(log).time_range()
    span, dt = t1 - t0, 0.1
    out = tmp_path / "o"
    assert cli.main(["replay", str(log), "--out", str(out), "--chunk-s", "5", "--dt", str(dt)]) == cli.EXIT_OK
    rrd = out / "walk.jflog.rrd"
    info = inspect_recording(rrd)
    first, last = info["time_range_s"]
    assert first <= dt + 1e-6 and abs(last - span) <= dt + 1e-6
    assert {"/map/path", "/map/cones", "/map/robot", "/map/robot/heading"} <= set(info["entities"])
    series = read_recording(rrd)
    assert abs(series["map/fused"].times[-1] - span) <= dt + 1e-6  # the map at the log's end, not at 5 s
    # one cone per reading: the gate cases of the steps add up to the log's readings
    assert sum(sum(series[f"gate/{g}"].values) for g in ("none", "A", "B", "C")) == len(t)
    # the path holds the robot's pose at every step recorded
    from rerun.chunk import RrdReader

    paths = [s for c in RrdReader(str(rrd)).stream() if str(c.entity_path) == "/map/path"
             for s in c.to_record_batch().column("LineStrips2D:strips").to_pylist()]
    assert len(paths[-1][0]) == len(series["gate/A"].steps) == round(span / dt) + 1


def test_bad_config_json_names_the_file_and_place(replayed, tmp_path, capsys):
    d, log, out, rc = replayed
    cfg = tmp_path / "cfg.json"
    cfg.write_text('{"threshold": 0.7,\n "gate": tru}')
    assert cli.main(["replay", str(log), "--config", str(cfg)]) == cli.EXIT_INPUT
    assert f"{cfg}: line 2 column" in capsys.readouterr().err
    cfg.write_text('{"thresh": 0.7}')
    assert cli.main(["replay", str(log), "--config", str(cfg)]) == cli.EXIT_INPUT
    assert "unknown setting 'thresh'; known: " in capsys.readouterr().err


def test_calibrate_ultrasound_writes_params_that_replay_maps_with(replayed, tmp_path):
    import calib
    import jaxfusion as jf
    d, log, out, rc = replayed
    params = tmp_path / "params.json"
    assert cli.main(["calibrate", "ultrasound", "--simulated", "--quick", "--out", str(params)]) == cli.EXIT_OK
    doc = calib.load_params(params)
    assert isinstance(calib.model_from_params(doc), jf.ForouherGaussian)
    assert abs(doc["fov"] - np.radians(35.0)) < 0.05 * np.radians(35.0)
    assert doc["fits"]["inverse_model"]["message"] == ["successful"]
    rc = cli.main(["replay", str(log), "--params", str(params), "--out", str(tmp_path / "o"), "--chunk-s", "1.5",
                   "--record-every", "0"])
    assert rc == cli.EXIT_OK
    entry = json.loads((tmp_path / "o" / "replay_summary.json").read_text())["logs"][str(log)]
    assert entry["occupied_cells"] > 20


def test_export_occupancy_grid_is_what_map_server_reads(tmp_path):
    cm = np.full((4, 5), 255, np.uint8)
    cm[0, :] = 0
    cm[3, 4] = 254
    src = save_map(tmp_path / "m.map.npz", costmap=cm, origin=(1.5, -2.0), resolution=0.05)
    assert cli.main(["export", str(src), "--format", "occupancy-grid", "-o", str(tmp_path / "m")]) == 0
    y = (tmp_path / "m.yaml").read_text().splitlines()
    assert "image: m.pgm" in y and "resolution: 0.05" in y and "origin: [1.5, -2.0, 0.0]" in y
    assert "negate: 0" in y and "occupied_thresh: 0.65" in y and "free_thresh: 0.196" in y
    raw = (tmp_path / "m.pgm").read_bytes()
    assert raw.startswith(b"P5\n")
    img = np.frombuffer(raw[-20:], np.uint8).reshape(4, 5)
    assert img[3].tolist() == [254] * 5  # map row 0 (lowest y) is the image's bottom row, free = 254
    assert img[0, 4] == 0 and img[1, 1] == 205  # occupied black, unknown 205


def test_export_costmap_and_geotiff_refusal(tmp_path, capsys):
    src = save_map(tmp_path / "m.map.npz", costmap=np.zeros((3, 3), np.uint8), origin=(0, 0), resolution=0.1)
    assert cli.main(["export", str(src), "--format", "costmap", "-o", str(tmp_path / "c")]) == 0
    assert np.load(tmp_path / "c.npy").shape == (3, 3)
    assert json.loads((tmp_path / "c.json").read_text())["resolution"] == 0.1
    assert cli.main(["export", str(src), "--format", "geotiff"]) == cli.EXIT_FAILED
    assert "geotiff export needs a terrain map" in capsys.readouterr().err


def test_export_is_the_librarys_export_map(tmp_path):
    from jaxfusion.io.maps import EXPORT_FORMATS, default_export_path, export_map

    assert default_export_path(tmp_path / "run.jflog.map.npz") == str(tmp_path / "run.jflog")
    assert list(EXPORT_FORMATS) == ["costmap", "occupancy-grid", "geotiff"]  # as --format lists them
    m = load_map(save_map(tmp_path / "m.map.npz", costmap=np.zeros((2, 2), np.uint8), origin=(0, 0), resolution=0.1))
    assert export_map(m, "costmap", tmp_path / "c") == [tmp_path / "c.npy", tmp_path / "c.json"]
    with pytest.raises(ValueError, match=r"format must be one of \['costmap', 'occupancy-grid', 'geotiff'\]"):
        export_map(m, "png", tmp_path / "c")


def test_export_of_a_missing_or_broken_map_is_an_input_error(tmp_path, capsys):
    assert cli.main(["export", str(tmp_path / "x.npz"), "--format", "costmap"]) == cli.EXIT_INPUT
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert cli.main(["export", str(bad), "--format", "costmap"]) == cli.EXIT_INPUT
    assert "bad.npz: not a readable map" in capsys.readouterr().err


def test_inspect_refuses_a_file_that_is_not_a_recording(tmp_path, capsys):
    bad = tmp_path / "x.rrd"
    bad.write_bytes(b"garbage" * 10)
    assert cli.main(["inspect", str(bad)]) == cli.EXIT_INPUT
    assert "x.rrd: does not load" in capsys.readouterr().err
    assert cli.main(["inspect", str(tmp_path / "none.rrd")]) == cli.EXIT_INPUT
    assert "none.rrd: no such recording" in capsys.readouterr().err
    for read in (inspect_recording, read_recording):  # one reader, one error, for both
        with pytest.raises(RecordingError, match=r"x\.rrd: does not load as a rerun recording"):
            read(bad)
        with pytest.raises(RecordingError, match=r"none\.rrd: no such recording"):
            read(tmp_path / "none.rrd")


def test_terrain_then_geotiff_export(shared_data, tmp_path):
    src = shared_data / "nmea-depth-signalk" / "plaka.log"
    assert cli.main(["terrain", str(src), "-o", str(tmp_path / "t.map.npz")]) == 0
    assert cli.main(["export", str(tmp_path / "t.map.npz"), "--format", "geotiff", "-o", str(tmp_path / "t")]) == 0
    assert (tmp_path / "t.tif").stat().st_size > 1000 and (tmp_path / "t.prj").exists()


def test_python_dash_m_runs_the_cli():
    out = subprocess.run([sys.executable, "-m", "jaxfusion", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "replay" in out.stdout
