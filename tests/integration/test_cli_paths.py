"""The CLI's path cases as a user meets them: an output that is a directory or an existing log,
an input that is empty or a folder.  Each is exit 3 with one ``error:`` line naming the path,
checked before any work is done (found by the fuzz campaign of issue 21)."""

import importlib.util
import pathlib

import numpy as np
import pytest

from jaxfusion import cli


def _run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    return rc, out.err.strip()


def test_calibrate_refuses_an_output_that_is_a_directory_before_fitting(tmp_path, capsys):
    rc, err = _run(capsys, "calibrate", "ultrasound", "--simulated", "--quick", "--out", tmp_path)
    assert rc == 3
    assert err == f"error: {tmp_path}: is a directory; --out takes a file path (for example {tmp_path / 'params.json'})"


def test_calibrate_refuses_an_output_below_a_plain_file(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    rc, err = _run(capsys, "calibrate", "underwater", "--simulated", "--quick", "--out",
                   tmp_path / "f" / "p.json")
    assert rc == 3 and err.endswith(f"cannot be written, {tmp_path / 'f'} is a file, not a folder")


@pytest.fixture
def bag(tmp_path):
    path = pathlib.Path(__file__).resolve().parents[1] / "unit" / "io" / "test_rosbag.py"
    spec = importlib.util.spec_from_file_location("_rosbag_bag_helpers", path)
    rb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rb)
    return rb._ring_bag(tmp_path, tf=True, frames=("sonar_0",), n=10, name="b")


def test_convert_refuses_to_write_over_an_existing_log_or_file(tmp_path, capsys, bag):
    assert _run(capsys, "convert", bag, "-o", tmp_path / "log", "--static-pose", "0,0,0")[0] == 0
    rc, err = _run(capsys, "convert", bag, "-o", tmp_path / "log")
    assert rc == 3 and err == f"error: {tmp_path / 'log'}: a log exists here already; choose another -o or remove it first"
    (tmp_path / "plain").write_text("x")
    rc, err = _run(capsys, "convert", bag, "-o", tmp_path / "plain")
    assert rc == 3 and err == f"error: {tmp_path / 'plain'}: a file exists here already; choose another -o or remove it first"


def test_convert_writes_into_an_empty_folder(tmp_path, capsys, bag):
    (tmp_path / "empty").mkdir()
    assert _run(capsys, "convert", bag, "-o", tmp_path / "empty", "--static-pose", "0,0,0")[0] == 0
    assert (tmp_path / "empty" / "manifest.json").exists()


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated"])
def test_export_of_an_empty_or_damaged_map_is_bad_input(tmp_path, capsys, content):
    (tmp_path / "m.map.npz").write_bytes(content)
    rc, err = _run(capsys, "export", tmp_path / "m.map.npz", "--format", "costmap")
    assert rc == 3 and err.startswith(f"error: {tmp_path / 'm.map.npz'}: not a readable map .npz")


@pytest.mark.parametrize("command", ["replay", "sweep"])
def test_replay_and_sweep_refuse_an_output_folder_that_is_a_file(tmp_path, capsys, command):
    # found by fuzzing: replay --out FILE raised FileExistsError after opening the logs
    (tmp_path / "out").write_text("x")
    (tmp_path / "log").mkdir()
    rc, err = _run(capsys, command, tmp_path / "log", "--out", tmp_path / "out")
    assert rc == 3 and err == f"error: {tmp_path / 'out'}: is a file; --out takes a folder (it is created if missing)"


def test_export_refuses_an_output_below_a_plain_file(tmp_path, capsys):
    from jaxfusion.io.maps import save_map

    save_map(tmp_path / "m.map.npz", costmap=np.zeros((4, 4), np.uint8), origin=(0.0, 0.0), resolution=0.1)
    (tmp_path / "f").write_text("x")
    rc, err = _run(capsys, "export", tmp_path / "m.map.npz", "--format", "costmap", "-o", tmp_path / "f" / "m")
    assert rc == 3 and err == f"error: {tmp_path / 'f' / 'm'}: cannot be written, {tmp_path / 'f'} is a file, not a folder"


def test_terrain_refuses_an_output_that_is_a_folder_or_below_a_plain_file_before_the_work(tmp_path, capsys):
    # a missing source would fail first: the output check must come before it
    (tmp_path / "f").write_text("x")
    (tmp_path / "d").mkdir()
    rc, err = _run(capsys, "terrain", tmp_path / "missing.log", "-o", tmp_path / "d")
    assert rc == 3 and err == f"error: {tmp_path / 'd'}: is a directory; -o takes a file path (for example {tmp_path / 'd' / 'terrain.npz'})"
    rc, err = _run(capsys, "terrain", tmp_path / "missing.log", "-o", tmp_path / "f" / "t.npz")
    assert rc == 3 and err.endswith(f"cannot be written, {tmp_path / 'f'} is a file, not a folder")
