"""``jaxfusion convert`` as a user types it, on small ROS 1 bags built here: a bag without /tf and a
mounts file (JSON or YAML), several sonars on one topic, a bag that converts nothing, bad mounts
files, and a robot that stands still (``--static-pose``)."""

import importlib.util
import json
import pathlib
import re

import numpy as np
import pytest

from jaxfusion import cli
from jaxfusion.io.log import open_log


def _load_bag_helpers():
    """The bag builders of ``tests/unit/io/test_rosbag.py`` (one copy of them)."""
    path = pathlib.Path(__file__).resolve().parents[1] / "unit" / "io" / "test_rosbag.py"
    spec = importlib.util.spec_from_file_location("_rosbag_bag_helpers", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


RB = _load_bag_helpers()
FRAMES = ("sonar_0", "sonar_1", "sonar_2")
MOUNTS = {"sonar_0": {"x": 0.2, "y": 0.0, "z": 0.1, "roll": 0.0, "pitch": 0.0, "yaw": 0.0},
          "sonar_1": {"x": 0.1, "y": 0.15, "z": 0.1, "roll": 0.0, "pitch": 0.0, "yaw": 1.5708, "fov": 0.5},
          "sonar_2": {"x": 0.1, "y": -0.15, "z": 0.1, "roll": 0.0, "pitch": 0.0, "yaw": -1.5708, "max_range": 3.0}}


def _ring(tmp_path, *, tf=False):
    """3 s of three sonars on one topic ``/sonars`` at stamps near 1.7e9 s, without /tf unless ``tf``."""
    return RB._ring_bag(tmp_path, tf=tf, frames=FRAMES, n=30, name="ring_tf" if tf else "ring")


def _write_mounts(tmp_path, fmt, mounts=MOUNTS):
    if fmt == "json":
        f = tmp_path / "mounts.json"
        f.write_text(json.dumps(mounts, indent=1))
    else:
        f = tmp_path / "mounts.yaml"
        f.write_text("# frame_id: pose on base_link, metres and radians\n" + "".join(
            f"{k}: {{{', '.join(f'{kk}: {vv}' for kk, vv in v.items())}}}\n" for k, v in mounts.items()))
    return f


def _convert(capsys, *argv):
    rc = cli.main(["convert", *map(str, argv)])
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    return rc, out.out, out.err


@pytest.mark.parametrize("fmt", ["json", "yaml"])
def test_bag_without_tf_converts_with_a_mounts_file(tmp_path, capsys, fmt):
    bag, log = _ring(tmp_path), tmp_path / "ring.jflog"
    rc, out, err = _convert(capsys, bag, "-o", log, "--mounts", _write_mounts(tmp_path, fmt),
                            "--static-pose", "1.0,2.0,0.5")
    assert rc == cli.EXIT_OK, err
    assert "sensors: /sonars:sonar_0 (frame 'sonar_0'), /sonars:sonar_1" in out and "failed:" not in out
    assert "/sonars (sensor_msgs/msg/Range): 90 read, 90 rows, 0 failed" in out
    lg = open_log(log)
    s = lg.sensors
    assert sorted(s.sensor_id) == [f"/sonars:{f}" for f in FRAMES]
    for f, m in MOUNTS.items():
        assert s.pose(f"/sonars:{f}") == (m["x"], m["y"], m["z"], m["yaw"], m["pitch"], m["roll"])
    r = lg.read("ranges")
    assert len(r) == 90
    assert np.all(r.fov[r.sensor_id == "/sonars:sonar_1"] == np.float32(0.5))
    assert np.all(r.max_range[r.sensor_id == "/sonars:sonar_2"] == np.float32(3.0))
    p = lg.read("poses")
    assert len(p) == 2 and np.all(p.x == 1.0) and np.all(p.yaw == 0.5) and p.t[0] > 1.6e9


def test_converted_bag_replays(tmp_path, capsys):
    bag, log, out = _ring(tmp_path), tmp_path / "ring.jflog", tmp_path / "replay"
    rc, _, err = _convert(capsys, bag, "-o", log, "--mounts", _write_mounts(tmp_path, "yaml"), "--static-pose=0,0,0")
    assert rc == cli.EXIT_OK, err
    assert cli.main(["replay", str(log), "--out", str(out), "--chunk-s", "1.5", "--record-every", "0"]) == cli.EXIT_OK
    entry = json.loads((out / "replay_summary.json").read_text())["logs"][str(log)]
    # sonar_2 reads 3.0 m and its mounts entry sets max_range 3.0: those readings are no-echo
    assert (entry["readings"]["hit"], entry["readings"]["no_echo"]) == (60, 30)


def test_several_frames_on_one_topic_give_one_sensor_each(tmp_path, capsys):
    bag, log = _ring(tmp_path, tf=True), tmp_path / "ring.jflog"
    rc, out, err = _convert(capsys, bag, "-o", log)
    assert rc == cli.EXIT_OK and "frame_id changed" not in out + err
    s = open_log(log).sensors
    assert sorted(s.sensor_id) == [f"/sonars:{f}" for f in FRAMES]
    np.testing.assert_allclose(s.pose("/sonars:sonar_2")[:4], (0.2, 0.0, 0.2, 1.0), atol=1e-9)
    assert "warning: the log has no robot poses" in err and "pass --static-pose X,Y,YAW" in err


def test_bag_without_tf_or_mounts_exits_1_with_one_line_per_cause(tmp_path, capsys):
    bag, log = _ring(tmp_path), tmp_path / "ring.jflog"
    rc, out, err = _convert(capsys, bag, "-o", log)
    assert rc == cli.EXIT_FAILED
    failed = [ln for ln in err.splitlines() if "failed:" in ln]
    assert failed == [f"  failed: 30 messages on /sonars: no transform from 'base_link' to frame {f!r} in /tf or "
                      f"/tf_static, and no mounting pose given for it; pass --mounts FILE with an entry for frame "
                      f"{f!r}" for f in FRAMES]
    assert err.splitlines()[-1] == (f"error: no sensor reading of {bag} converted (90 messages failed, causes "
                                    f"above); no log written")
    assert "mounts=" not in err and not log.exists()
    # the same command with the fix then works (no empty log stands in the way)
    partial = {"sonar_0": MOUNTS["sonar_0"], "sonar_1": MOUNTS["sonar_1"]}
    mounts = _write_mounts(tmp_path, "yaml", partial)
    rc, out, err = _convert(capsys, bag, "-o", log, "--mounts", mounts, "--static-pose", "0,0,0")
    assert rc == cli.EXIT_OK
    assert "failed: 30 messages on /sonars: no transform from 'base_link' to frame 'sonar_2'" in out
    assert f"add an entry for frame 'sonar_2' to {mounts}" in out
    assert sorted(open_log(log).sensors.sensor_id) == ["/sonars:sonar_0", "/sonars:sonar_1"]


def test_bag_without_sensor_topics_exits_1_saying_so(tmp_path, capsys):
    bag = RB._ring_bag(tmp_path, tf=True, n=0, name="empty")  # /tf_static only
    rc, _, err = _convert(capsys, bag, "-o", tmp_path / "log")
    assert rc == cli.EXIT_FAILED and not (tmp_path / "log").exists()
    assert err.splitlines()[-1] == (f"error: {bag} has no Range, PointCloud2 or depth Image topic to convert; "
                                    f"no log written")


@pytest.mark.parametrize(("fmt", "mounts", "match"), [
    ("yaml", {"sonar_0": {"x": 0, "y": 0, "z": 0}}, r"mounts\.yaml: frame 'sonar_0': field 'yaw': missing"),
    ("json", {"sonar_0": {"x": 0, "y": "left", "z": 0, "yaw": 0}},
     r"mounts\.json: frame 'sonar_0': field 'y': must be a number, got 'left'"),
    ("json", {"sonar_9": {"x": 0, "y": 0, "z": 0, "yaw": 0}},
     r"mounts\.json: frame 'sonar_9': no converted sensor has this frame_id"),
    ("yaml", "sonar_0: {x: 0, y: 0\n", r"mounts\.yaml: line 2 column 1: "),
    ("json", "{\"sonar_0\": {\"x\": 0,}}", r"mounts\.json: line 1 column 21: Expecting property name"),
])
def test_bad_mounts_file_exits_3_naming_the_file_and_field(tmp_path, capsys, fmt, mounts, match):
    if isinstance(mounts, str):
        f = tmp_path / f"mounts.{fmt}"
        f.write_text(mounts)
    else:
        f = _write_mounts(tmp_path, fmt, mounts)
    rc, _, err = _convert(capsys, _ring(tmp_path), "-o", tmp_path / "log", "--mounts", f)
    assert rc == cli.EXIT_INPUT
    (line,) = err.strip().splitlines()
    assert line.startswith(f"error: {f}") and re.search(match, line), line
    assert not (tmp_path / "log").exists()


def test_missing_mounts_file_and_existing_output_exit_3(tmp_path, capsys):
    bag = _ring(tmp_path)
    rc, _, err = _convert(capsys, bag, "-o", tmp_path / "log", "--mounts", tmp_path / "nope.yaml")
    assert rc == cli.EXIT_INPUT and f"error: {tmp_path / 'nope.yaml'}: no such mounts file" in err
    mounts = _write_mounts(tmp_path, "json")
    assert _convert(capsys, bag, "-o", tmp_path / "log", "--mounts", mounts)[0] == cli.EXIT_OK
    rc, _, err = _convert(capsys, bag, "-o", tmp_path / "log", "--mounts", mounts)
    assert rc == cli.EXIT_INPUT and err.startswith("error: ") and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("value", ["1,2", "a,b,c", "1,2,3,4"])
def test_bad_static_pose_is_a_usage_error(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as e:
        cli.main(["convert", str(_ring(tmp_path)), "-o", str(tmp_path / "log"), f"--static-pose={value}"])
    assert e.value.code == cli.EXIT_USAGE
    assert "--static-pose" in capsys.readouterr().err


def test_convert_help_names_the_units_and_the_new_flags(capsys):
    with pytest.raises(SystemExit):
        cli.main(["convert", "--help"])
    out = capsys.readouterr().out
    assert "--mounts FILE" in out and "--static-pose X,Y,YAW" in out and "metres and radians" in out
