"""calib._from_logs: references, log readings, frames and the input errors of a log calibration
(the fits themselves run in tests/integration/test_calibrate_logs.py)."""

import math

import numpy as np
import pytest

import calib
from jaxfusion.io.log import LogWriter
from jaxfusion.io.maps import export_occupancy_grid, load_occupancy_grid, save_map


def _room(res=0.1):
    """A 4 x 3 m room's walls as a costmap (254 wall, 0 inside, 255 outside)."""
    h, w = int(3 / res), int(4 / res)
    cm = np.full((h, w), 255, np.uint8)
    cm[1:-1, 1:-1] = 0
    cm[1, 1:-1] = cm[-2, 1:-1] = 254
    cm[1:-1, 1] = cm[1:-1, -2] = 254
    return cm


def _log(path, xs, ys, *, metadata=None, t=None):
    """A log with one forward sonar at the robot's centre, one reading per pose."""
    t = np.arange(len(xs), dtype=np.float64) if t is None else t
    with LogWriter(path, metadata=metadata or {}) as w:
        w.add_sensor("sonar:front", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_poses(t, np.asarray(xs, float), np.asarray(ys, float), np.full(len(t), math.pi / 2))
        w.write_ranges(t, np.array(["sonar:front"] * len(t), object), np.full(len(t), 1.0, np.float32),
                       min_range=0.1, max_range=3.0, fov=0.5)
    return path


def test_map_server_yaml_reads_back_as_the_exported_costmap(tmp_path):
    cm = _room()
    files = export_occupancy_grid({"costmap": cm, "origin": np.array([-1.0, 2.0]), "resolution": 0.1}, tmp_path / "m")
    d = load_occupancy_grid(files[1])
    assert np.array_equal(d["costmap"], cm)
    assert np.allclose(d["origin"], [-1.0, 2.0]) and float(d["resolution"]) == pytest.approx(0.1)
    ref = calib.read_reference(files[1])
    assert ref.occupied.sum() == (cm == 254).sum() and ref.free.sum() == (cm == 0).sum()


def test_map_server_yaml_with_a_rotated_origin_is_refused(tmp_path):
    files = export_occupancy_grid({"costmap": _room(), "origin": np.array([0.0, 0.0]), "resolution": 0.1}, tmp_path / "m")
    y = files[1]
    y.write_text(y.read_text().replace("0.0, 0.0]", "0.0, 0.3]"))
    with pytest.raises(ValueError, match=r"m\.yaml: at origin: a rotated map"):
        load_occupancy_grid(y)


def test_map_server_yaml_without_resolution_names_the_key(tmp_path):
    y = tmp_path / "m.yaml"
    y.write_text("image: m.pgm\norigin: [0, 0, 0]\n")
    with pytest.raises(ValueError, match=r"m\.yaml: at resolution: missing"):
        load_occupancy_grid(y)


def test_reference_of_another_kind_of_file_names_it(tmp_path):
    p = tmp_path / "ref.png"
    p.write_bytes(b"x")
    with pytest.raises(calib.CalibrationInputError, match=r"ref\.png: a reference is a map_server map"):
        calib.read_reference(p)


def test_reference_without_occupied_cells_is_refused(tmp_path):
    p = save_map(tmp_path / "e.map.npz", costmap=np.zeros((5, 5), np.uint8), origin=(0, 0), resolution=0.1)
    with pytest.raises(calib.CalibrationInputError, match=r"e\.map\.npz: the reference map has no occupied cell"):
        calib.read_reference(p)


def test_readings_are_put_in_the_map_frame_and_the_last_part_held_out(tmp_path):
    log = _log(tmp_path / "a.jflog", np.linspace(1, 2, 11), np.full(11, 1.0))
    r = calib.read_log_readings(log, holdout=0.3)
    # mount 0.1 m ahead of a robot facing +y: the sensor sits 0.1 m up in y, looking along +y
    assert np.allclose(r.y, 1.1) and np.allclose(r.x, np.linspace(1, 2, 11))
    assert np.allclose(r.yaw, math.pi / 2)
    assert r.held_out.tolist() == [False] * 7 + [True] * 4  # t >= 7 s of 0..10 s


def test_holdout_outside_zero_one_is_refused(tmp_path):
    log = _log(tmp_path / "a.jflog", [1.0, 1.1], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"holdout must lie in \[0, 1\), got 1\.0"):
        calib.read_log_readings(log, holdout=1.0)


def test_a_missing_log_is_named(tmp_path):
    with pytest.raises(calib.CalibrationInputError, match=r"nolog: no such log"):
        calib.read_log_readings(tmp_path / "nolog")


def test_log_with_no_reading_inside_the_reference_names_the_log_and_the_extents(tmp_path):
    ref = save_map(tmp_path / "room.map.npz", costmap=_room(), origin=(0.0, 0.0), resolution=0.1)
    log = _log(tmp_path / "far.jflog", [50.0, 50.5], [50.0, 50.0])
    with pytest.raises(calib.CalibrationInputError,
                       match=r"far\.jflog: none of its 2 readings was taken inside the reference's extent "
                             r"\(.*room\.map\.npz: x 0\.00\.\.4\.00 m"):
        calib.calibrate_logs([log], ref)


def test_geo_referenced_reference_against_a_local_log_is_another_frame(tmp_path):
    ref = tmp_path / "utm.map.npz"
    np.savez(ref, costmap=_room(), origin=np.array([0.0, 0.0]), resolution=np.asarray(0.1), epsg=np.asarray(32612))
    log = _log(tmp_path / "a.jflog", [1.0, 1.1], [1.0, 1.0])
    with pytest.raises(calib.CalibrationInputError,
                       match=r"utm\.map\.npz: the reference is in EPSG:32612 .*/a\.jflog are in a local map frame"):
        calib.calibrate_logs([log], ref)


def test_declared_frames_that_differ_are_refused(tmp_path):
    files = export_occupancy_grid({"costmap": _room(), "origin": np.array([0.0, 0.0]), "resolution": 0.1}, tmp_path / "m")
    files[1].write_text(files[1].read_text() + "frame_id: map\n")
    log = _log(tmp_path / "a.jflog", [1.0, 1.1], [1.0, 1.0], metadata={"map_frame": "odom"})
    with pytest.raises(calib.CalibrationInputError, match=r"m\.yaml: the reference is in frame 'map' but .* 'odom'"):
        calib.calibrate_logs([log], files[1])


def test_camera_reference_needs_camera_frames(tmp_path):
    log = _log(tmp_path / "a.jflog", [1.0, 1.1], [1.0, 1.0])
    with pytest.raises(calib.CalibrationInputError, match=r"a\.jflog: --reference camera needs depth-camera frames"):
        calib.calibrate_logs([log], "camera")


def test_unknown_inverse_model_is_refused(tmp_path):
    log = _log(tmp_path / "a.jflog", [1.0, 1.1], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"model must be one of .*got 'Nav2'"):
        calib.calibrate_logs([log], tmp_path / "x.map.npz", model="Nav2")


def test_convert_reads_the_pioneer_text_format_into_a_log(tmp_path, capsys):
    from jaxfusion import cli
    from jaxfusion.io.log import open_log

    d = tmp_path / "pio"
    d.mkdir()
    (d / "measurement.txt").write_text("1000 5110 800 900 1000 1100 1200 1300 100\n"
                                       "1210 5110 810 910 1010 1110 1210 1310 5000\n")
    (d / "poses.txt").write_text("1000 0 0 0\n1210 100 0 900\n")
    assert cli.main(["convert", str(d), "-o", str(tmp_path / "p.jflog")]) == cli.EXIT_OK
    assert "8-sonar Pioneer text log, 2 lines, 16 readings" in capsys.readouterr().out
    log = open_log(tmp_path / "p.jflog")
    r = log.read("ranges")
    assert len(r) == 16 and list(r.sensor_id[:8]) == list(calib.SONAR_IDS)
    assert np.isposinf(r.range[0]) and r.range[1] == pytest.approx(0.8)
    assert np.allclose(r.t[::8], [1.0, 1.21])
    p = log.read("poses")
    assert p.x[1] == pytest.approx(0.1) and p.yaw[1] == pytest.approx(math.pi / 2)
    assert log.sensors.pose("sonar1")[3] == pytest.approx(math.radians(-90.0))
    assert not (tmp_path / "p.jflog.reference.map.npz").exists()  # no Map_reference_output.png here


def test_convert_of_a_damaged_pioneer_file_exits_3_naming_the_line(tmp_path, capsys):
    from jaxfusion import cli

    d = tmp_path / "pio"
    d.mkdir()
    (d / "measurement.txt").write_text("1000 5110 800\n")
    (d / "poses.txt").write_text("1000 0 0 0\n")
    assert cli.main(["convert", str(d), "-o", str(tmp_path / "p.jflog")]) == cli.EXIT_INPUT
    assert "measurement.txt: line 1: expected 9 numbers, got 3" in capsys.readouterr().err


def _range_fit(**values):
    from calib._beam_mixture import PARAM_NAMES, PARAM_UNITS
    from calib._result import FitResult

    base = {"fov": math.radians(30), "sigma": 0.02, "scale": 1.0, "bias": 0.0, "lambda_short": 1.0,
            "w_hit": 0.8, "w_short": 0.05, "w_max": 0.1, "w_rand": 0.05}
    err = {k: 0.1 * abs(v) + 1e-3 for k, v in base.items()}
    for k, (v, e) in values.items():
        base[k], err[k] = v, e
    p = np.array([[base[k] for k in PARAM_NAMES]])
    s = np.array([[err[k] for k in PARAM_NAMES]])
    return FitResult(names=PARAM_NAMES, units=PARAM_UNITS, params=p, stderr=s, result=np.zeros(1, np.int32),
                     steps=np.zeros(1, np.int32), loss=np.zeros(1), n=np.full(1, 100, np.int32))


def test_a_bias_is_unidentified_only_when_its_error_exceeds_the_range_noise():
    from calib._from_logs import _identification

    assert _identification(_range_fit(bias=(0.001, 0.01)), 0)["bias"] == ""  # near 0, pinned within 2 cm
    assert _identification(_range_fit(bias=(0.014, 1.25)), 0)["bias"] == "not identified (stderr > range noise)"


def test_a_range_scale_near_zero_marks_the_cone_geometry_not_identified():
    from calib._from_logs import DEGENERATE_SCALE, _identification

    notes = _identification(_range_fit(scale=(0.09, 0.08), fov=(math.radians(115), 0.28)), 0)
    want = f"not identified (degenerate fit: range scale < {DEGENERATE_SCALE})"
    assert notes["fov"] == notes["scale"] == notes["bias"] == want
    assert notes["sigma"] == ""
    assert _identification(_range_fit(), 0)["fov"] == ""
