"""What the replay jobs and the CLI read from a source: the fixed grid around the poses, the
metrics by name, the worker count; and the refusals of the folder and sweep jobs.  (The jobs
end to end run in tests/integration/test_cli.py.)"""

import math
import pathlib

import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core.grid import grid_2d
from jaxfusion.io.log import LogWriter
from jaxfusion.replay import jobs
from jaxfusion.replay.driver import (
    METRIC_NAMES,
    FileLogSource,
    ObservationSource,
    default_workers,
    grid_around,
    metrics_by_name,
)
from jaxfusion.replay.timeline import build_timeline


def _grid_by_hand(xs, ys, res, margin):
    """The grid the CLI computed before it moved into the library (cli._fixed_grid_for)."""
    x0, y0 = float(np.min(xs)) - margin, float(np.min(ys)) - margin
    w, h = float(np.max(xs)) - x0 + margin, float(np.max(ys)) - y0 + margin
    return grid_2d(max(w, res * 8), max(h, res * 8), res, origin=(x0, y0))


def _same_grid(a, b):
    assert a.shape == b.shape and a.resolution == b.resolution
    np.testing.assert_array_equal(np.asarray(a.origin), np.asarray(b.origin))


def test_grid_around_covers_the_points_plus_the_margin():
    xs, ys = np.array([1.0, 3.0, 2.5]), np.array([-1.0, 0.5, 2.0])
    g = grid_around(xs, ys, 0.05, 4.5)
    _same_grid(g, _grid_by_hand(xs, ys, 0.05, 4.5))
    np.testing.assert_allclose(np.asarray(g.origin), [1.0 - 4.5, -1.0 - 4.5], rtol=1e-6)
    assert g.shape == (round((3.0 + 9.0) / 0.05), round((2.0 + 9.0) / 0.05))


def test_grid_around_is_at_least_8_cells_and_refuses_no_points_or_a_bad_resolution():
    g = grid_around([0.0], [0.0], 0.1, 0.0)
    assert g.shape == (8, 8)
    with pytest.raises(ValueError, match=r"x and y must hold at least one point"):
        grid_around([], [], 0.1, 1.0)
    with pytest.raises(ValueError, match="resolution"):
        grid_around([0.0], [0.0], -0.1, 1.0)


def test_an_observation_source_exposes_its_steps_and_its_grid():
    pose_t = np.arange(5) * 0.1
    poses = np.stack([np.linspace(0.0, 2.0, 5), np.linspace(1.0, 1.5, 5), np.zeros(5)], 1).astype(np.float32)
    obs, _ = build_timeline(dt=0.1, pose_time=pose_t, pose=poses, us_time=np.zeros(0), us_pose=np.zeros((0, 3)),
                            us_range=np.zeros(0), us_min_range=np.zeros(0), us_max_range=np.zeros(0),
                            us_fov=np.zeros(0), t0=0.0, t1=0.5 - 1e-9, max_beams=1, max_points=1)
    src = ObservationSource("run", obs)
    r = src.observations.robot
    assert r.shape[0] == src.n_steps
    _same_grid(src.fixed_grid(0.05, 1.0), _grid_by_hand(r[:, 0], r[:, 1], 0.05, 1.0))
    with pytest.raises(AttributeError):
        src.observations = obs  # read-only


def _tiny_log(path):
    with LogWriter(path) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges([0.05, 0.15], "us0", [1.0, 1.2], min_range=0.05, max_range=4.0, fov=math.radians(30))
        w.write_poses([0.0, 0.1, 0.2], [0.0, 0.5, 1.0], [0.0, -0.25, -0.5], 0.0)
    return path


def test_a_file_log_source_exposes_its_poses_and_its_grid(tmp_path):
    src = FileLogSource(_tiny_log(tmp_path / "run.jflog"), dt=0.1, chunk_s=1.0)
    np.testing.assert_array_equal(src.poses.x, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(src.poses.y, [0.0, -0.25, -0.5])
    p = jf.fusion_params()
    margin = p.update.max_range + 0.5
    _same_grid(src.fixed_grid(p.update.window.resolution, margin),
               _grid_by_hand(src.poses.x, src.poses.y, p.update.window.resolution, margin))
    with pytest.raises(AttributeError):
        src.poses = None  # read-only


def test_metrics_by_name_follows_metric_names():
    m = np.arange(2 * 1 * 3 * len(METRIC_NAMES), dtype=np.int32).reshape(2, 1, 3, len(METRIC_NAMES))
    named = metrics_by_name(m)
    assert list(named) == list(METRIC_NAMES)
    np.testing.assert_array_equal(named["gate_C"], m[..., 6])
    np.testing.assert_array_equal(named["gate_A"], m[..., 4])
    with pytest.raises(ValueError, match=r"m must have a last axis of 9 metrics"):
        metrics_by_name(m[..., :4])


def test_default_workers_is_the_usable_cores_on_the_cpu():
    import os

    assert default_workers() == len(os.sched_getaffinity(0))


def test_a_log_that_does_not_open_is_reported_not_raised(tmp_path):
    run = jobs.replay_to_folder(tmp_path / "missing.jflog", jf.fusion_params(), tmp_path)
    assert not run.ok and "missing.jflog" in run.error and run.name == "missing.jflog"
    assert run.map is None and run.recording is None


def test_the_folder_job_writes_a_summary_that_names_failed_logs(tmp_path):
    out = tmp_path / "out"
    res = jobs.replay_logs_to_folder([tmp_path / "a.jflog", tmp_path / "b.jflog"], jf.fusion_params(), out,
                                     workers=2)
    assert res.summary_path == out / jobs.SUMMARY_FILE
    assert [r.name for r in res.failed] == ["a.jflog", "b.jflog"]
    assert list(res.summary["failed"]) == [str(tmp_path / "a.jflog"), str(tmp_path / "b.jflog")]
    assert res.summary["logs"] == {}
    assert pathlib.Path(res.summary_path).read_text().startswith("{\n  \"logs\": {}")


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_the_folder_job_refuses_workers_that_are_not_a_positive_int(bad, tmp_path):
    with pytest.raises(ValueError, match="workers must be a positive int"):
        jobs.replay_logs_to_folder([], jf.fusion_params(), tmp_path, workers=bad)


def test_a_summary_entry_has_the_fields_the_cli_always_wrote():
    run = jobs.LogReplay(path=pathlib.Path("r.jflog"), name="r.jflog", map=pathlib.Path("o/r.jflog.map.npz"),
                         occupied_cells=3, known_cells=7, readings={"hit": 1}, points_cut=0)
    assert run.summary_entry() == {"map": "o/r.jflog.map.npz", "occupied_cells": 3, "known_cells": 7,
                                   "readings": {"hit": 1}, "points_cut": 0, "recording": None}


def test_sweep_table_refuses_two_paths_ending_in_the_same_field():
    with pytest.raises(ValueError, match="swept fields must end in different names"):
        jobs.sweep_table([], jf.fusion_params(), threshold=[0.6], model__threshold=[0.5])


def test_sweep_table_json_layout(tmp_path):
    t = jobs.SweepTable(names=["a"], rows=[{"threshold": 0.6, "sigma_r": 0.03, "occupied_cells": [4], "gate_C": 2}],
                        failed=[("b", "broken")])
    assert t.to_json() == {"logs": ["a"], "rows": t.rows, "failed": {"b": "broken"}}
    path = t.save(tmp_path / "o")
    assert path == tmp_path / "o" / jobs.SWEEP_FILE
    import json

    assert json.loads(path.read_text()) == t.to_json()


def test_a_log_without_poses_is_refused_with_the_convert_line_that_adds_them(tmp_path):
    meta = {"source": "/data/run.bag", "converter": "jaxfusion.io.rosbag.convert", "base_frame": "base_footprint"}
    with LogWriter(tmp_path / "still.jflog", metadata=meta) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges([0.05], "us0", [1.0], min_range=0.05, max_range=4.0, fov=0.5)
    with pytest.raises(ValueError, match=r"still\.jflog: the log has no robot poses; .*`jaxfusion convert "
                                         r"/data/run\.bag -o LOG --static-pose X,Y,YAW`.*'base_footprint'"):
        FileLogSource(tmp_path / "still.jflog", dt=0.1, chunk_s=1.0)
    run = jobs.replay_to_folder(tmp_path / "still.jflog", jf.fusion_params(), tmp_path)
    assert not run.ok and run.bad_input and "no robot poses" in run.error


def test_a_log_with_a_stamp_far_from_the_rest_is_refused_not_walked_for_hours(tmp_path):
    # found by fuzzing: one row at t = 1e30 made replay walk empty chunks forever; stamps are now
    # bounded on load, and a span of more chunks than any real run needs is refused by name
    with LogWriter(tmp_path / "far.jflog") as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges([0.05, 9e9], "us0", [1.0, 1.0], min_range=0.05, max_range=4.0, fov=0.5)
        w.write_poses([0.0, 9e9], 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"far\.jflog: the log spans 9e\+09 s \(300000000 chunks of 30 s, more than "
                                         r"1000000\); a timestamp far from the others is likely damage"):
        FileLogSource(tmp_path / "far.jflog", dt=0.1, chunk_s=30.0)
    run = jobs.replay_to_folder(tmp_path / "far.jflog", jf.fusion_params(), tmp_path)
    assert not run.ok and run.bad_input
