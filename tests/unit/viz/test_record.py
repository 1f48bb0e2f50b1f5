"""Tests of the rerun recordings (jaxfusion.viz.record): MapRecorder writes, read_recording reads back."""

import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion import viz


def test_recorder_round_trip_small(tmp_path):
    grid = jf.make_grid((0.0, 0.0), 0.1, (3, 4))
    cost = np.array([[0, 254, 255, 0], [0, 0, 254, 255], [255, 255, 0, 0]], np.uint8)
    prob = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    with viz.MapRecorder(tmp_path / "r.rrd", grid, truth=cost == 254) as rec:
        for k in range(2):
            rec.set_time(k, 0.1 * k)
            rec.log_pose([0.1, 0.1, 0.0])
            rec.log_beams([0.1], [0.1], [0.0], [0.6], [0.2], [3])
            rec.log_maps(cost, cost, prob + k)
            rec.log_metrics({"a": {"b": float(k)}, "skip": float("nan")})
    got = viz.read_recording(tmp_path / "r.rrd")
    np.testing.assert_array_equal(got["map/fused"].at(1), cost)
    np.testing.assert_allclose(got["map/ultrasound"].at(0), prob, atol=0.5 / viz.record.PROB_LEVELS)  # quantised
    np.testing.assert_array_equal(got["map/ultrasound"].at(1), np.ones_like(prob))  # clipped to 1
    assert got["map/ultrasound"].times[1] == pytest.approx(0.1)
    assert got["metrics/a/b"].values == (0.0, 1.0)
    assert "metrics/skip" not in got
    assert got["gate/C"].values == (1.0, 1.0)
    with pytest.raises(TypeError, match="costmap must have dtype uint8"):
        with viz.MapRecorder(tmp_path / "x.rrd", grid) as bad:
            bad.log_maps(cost.astype(np.int32), cost, prob)
    assert not (tmp_path / "x.rrd").exists() and not list(tmp_path.glob(".tmp-*"))


GRID = jf.make_grid((1.0, -2.0), 0.5, (3, 4))
COST = np.array([[0, 254, 255, 0], [0, 0, 254, 255], [255, 255, 0, 254]], np.uint8)  # no row equals another


def _files(folder):
    return sorted(p.name for p in folder.iterdir())


def test_recording_keeps_the_maps_in_grid_order_and_the_truth_static(tmp_path):
    truth = np.zeros((3, 4), bool)
    truth[0, 1] = truth[2, 3] = True
    with viz.MapRecorder(tmp_path / "r.rrd", GRID, truth=truth) as rec:
        rec.set_time(5, 2.5)
        rec.log_maps(COST, COST[::-1].copy(), np.zeros((3, 4), np.float32))
    got = viz.read_recording(tmp_path / "r.rrd")
    np.testing.assert_array_equal(got["map/fused"].last, COST)  # read back [iy, ix], as logged
    np.testing.assert_array_equal(got["map/camera"].last, COST[::-1])
    assert got["map/fused"].last.dtype == np.uint8 and got["map/ultrasound"].last.dtype == np.float32
    np.testing.assert_array_equal(got["map/fused"].steps, [5])
    np.testing.assert_array_equal(got["map/fused"].times, [2.5])
    np.testing.assert_array_equal(got["map/truth"].last, truth.astype(np.uint8))
    np.testing.assert_array_equal(got["map/truth"].steps, [-1])  # static: on no timeline
    assert np.isnan(got["map/truth"].times[0])


def test_to_pixels_puts_the_top_left_corner_at_pixel_zero(tmp_path):
    with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
        px = rec.to_pixels([[1.0, -0.5], [1.0, -2.0], [3.0, -2.0], [1.25, -1.75]])
    assert px.dtype == np.float32
    np.testing.assert_allclose(px, [[0.0, 0.0], [0.0, 3.0], [4.0, 3.0], [0.5, 2.5]])  # (u, v) = (ix, H - iy)


def test_log_beams_counts_each_gate_case(tmp_path):
    with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
        for step, gate in enumerate(([0, 1, 1, 3, 2, 1], [3, 3])):
            rec.set_time(step, 0.2 * step)
            n = len(gate)
            radius = np.full(n, 0.5)
            radius[0] = np.inf  # not drawn, still counted
            rec.log_beams(np.full(n, 2.0), np.full(n, -1.0), np.zeros(n), np.full(n, 0.6), radius, gate)
    got = viz.read_recording(tmp_path / "r.rrd")
    assert got["gate/none"].values == (1.0, 0.0)
    assert got["gate/A"].values == (3.0, 0.0)
    assert got["gate/B"].values == (1.0, 0.0)
    assert got["gate/C"].values == (1.0, 2.0)
    np.testing.assert_array_equal(got["gate/C"].steps, [0, 1])
    np.testing.assert_allclose(got["gate/C"].times, [0.0, 0.2])


def test_log_metrics_logs_every_finite_number_under_its_nested_name(tmp_path):
    metrics = {"fused": {"pane": {"detection": 0.75}, "cells": 12, "fraction": np.float32(0.5)},
               "flag": True, "label": "x", "bad": float("inf"), "none": float("nan")}
    with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
        rec.set_time(0, 0.0)
        rec.log_metrics(metrics)
        rec.log_metrics({"a": 1.0}, prefix="other")
    got = viz.read_recording(tmp_path / "r.rrd")
    scalars = {k: v.values for k, v in got.items() if k.startswith(("metrics", "other"))}
    assert scalars == {"metrics/fused/pane/detection": (0.75,), "metrics/fused/cells": (12.0,),
                       "metrics/fused/fraction": (0.5,), "other/a": (1.0,)}


def test_series_at_returns_the_last_value_logged_at_a_step(tmp_path):
    with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
        for step, v in ((0, 1.0), (1, 2.0), (1, 3.0)):
            rec.set_time(step, float(step))
            rec.log_metrics({"v": v})
    s = viz.read_recording(tmp_path / "r.rrd")["metrics/v"]
    assert s.at(0) == 1.0 and s.at(1) == 3.0 and s.last == 3.0
    with pytest.raises(KeyError, match="nothing logged at step 7"):
        s.at(7)


def test_close_moves_the_file_into_place_once(tmp_path):
    rec = viz.MapRecorder(tmp_path / "sub" / "r.rrd", GRID)
    assert not (tmp_path / "sub" / "r.rrd").exists()  # only a temporary while recording
    path = rec.close()
    assert path == str(tmp_path / "sub" / "r.rrd") and rec.close() == path
    assert _files(tmp_path / "sub") == ["r.rrd"]
    assert (tmp_path / "sub" / "r.rrd").stat().st_mode & 0o777 == 0o644
    assert viz.read_recording(path) == {}  # nothing but the annotation context and the blueprint


def test_an_error_inside_the_recorder_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
            rec.set_time(0, 0.0)
            raise RuntimeError("boom")
    assert _files(tmp_path) == []


def test_default_blueprint_is_a_rerun_blueprint():
    import rerun.blueprint as rrb

    assert isinstance(viz.default_blueprint(), rrb.Blueprint)
    assert isinstance(viz.default_blueprint((3, 4), [viz.record.PlotPanel("x", ("metrics/x",), (0.0, 1.0))]),
                      rrb.Blueprint)


@pytest.mark.parametrize("grid", [jf.make_grid((0.0, 0.0, 0.0), 0.1, (2, 3, 4)), (3, 4)])
def test_recorder_rejects_a_grid_that_is_not_2d(tmp_path, grid):
    with pytest.raises(ValueError, match="grid must be a 2D Grid"):
        viz.MapRecorder(tmp_path / "r.rrd", grid)
    assert _files(tmp_path) == []


@pytest.mark.parametrize("truth, error, match", [
    (np.zeros((3, 4), np.uint8), TypeError, "truth must have dtype bool, got uint8"),
    (np.zeros((4, 3), bool), ValueError, r"truth must have shape \(3, 4\), got \(4, 3\)"),
])
def test_recorder_rejects_a_bad_truth_mask(tmp_path, truth, error, match):
    with pytest.raises(error, match=match):
        viz.MapRecorder(tmp_path / "r.rrd", GRID, truth=truth)


@pytest.mark.parametrize("which, value, error, match", [
    (0, COST[:2], ValueError, r"costmap must have shape \(3, 4\), got \(2, 4\)"),
    (1, COST.astype(np.int16), TypeError, "camera_layer must have dtype uint8, got int16"),
    (1, COST.T.copy(), ValueError, r"camera_layer must have shape \(3, 4\), got \(4, 3\)"),
    (2, np.zeros((3, 4)), TypeError, "us_prob must have dtype float32, got float64"),
    (2, np.zeros((3, 3), np.float32), ValueError, r"us_prob must have shape \(3, 4\), got \(3, 3\)"),
])
def test_log_maps_rejects_bad_layers_naming_them(tmp_path, which, value, error, match):
    layers = [COST, COST, np.zeros((3, 4), np.float32)]
    layers[which] = value
    with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
        with pytest.raises(error, match=match):
            rec.log_maps(*layers)


def test_a_pose_can_join_the_path_without_logging_it_and_the_path_is_logged_on_demand(tmp_path):
    with viz.MapRecorder(tmp_path / "r.rrd", GRID) as rec:
        rec.set_time(0, 0.1)
        rec.log_pose([0.5, 0.5, 0.0], path=False)
        rec.extend_path([[0.6, 0.5], [0.7, 0.6]])
    assert "/map/path" not in viz.inspect_recording(tmp_path / "r.rrd")["entities"]
    with viz.MapRecorder(tmp_path / "p.rrd", GRID) as rec:
        rec.set_time(0, 0.1)
        rec.log_pose([0.5, 0.5, 0.0], path=False)
        rec.extend_path([[0.6, 0.5], [0.7, 0.6]])
        rec.log_path()
    from rerun.chunk import RrdReader

    strips = [s for c in RrdReader(str(tmp_path / "p.rrd")).stream() if str(c.entity_path) == "/map/path"
              for s in c.to_record_batch().column("LineStrips2D:strips").to_pylist()]
    assert len(strips) == 1 and len(strips[0][0]) == 3


def test_cone_radius_draws_no_echo_at_max_range_and_too_close_at_min_range():
    r = viz.cone_radius([1.5, np.inf, -np.inf, np.nan], 0.05, [3.0, 4.0, 4.0, 4.0])
    np.testing.assert_array_equal(r[:3], [1.5, 4.0, 0.05])
    assert np.isnan(r[3])


def _small_recording(path):
    import rerun as rr

    rec = rr.RecordingStream("jaxfusion_test")
    rec.save(str(path))
    for i in range(4):
        rec.set_time("step", sequence=i)
        rec.set_time("time", duration=0.25 * i)
        rec.set_time("batch", sequence=10 + 2 * i)
        rec.log("metrics/x", rr.Scalars([float(i)]))
    rec.flush()
    rec.disconnect()
    return path


def test_inspect_reports_every_timeline_with_its_frames_and_range(tmp_path):
    # the lake recording logs on a 'batch' timeline, which inspect used to report as 0 frames
    info = viz.inspect_recording(_small_recording(tmp_path / "r.rrd"))
    tl = info["timelines"]
    assert tl["step"] == {"kind": "sequence", "frames": 4, "range": [0, 3]}
    assert tl["batch"] == {"kind": "sequence", "frames": 4, "range": [10, 16]}
    assert tl["time"]["kind"] == "duration" and tl["time"]["frames"] == 4
    assert tl["time"]["range"] == pytest.approx([0.0, 0.75])
    assert info["frames"] == 4 and info["time_range_s"] == pytest.approx((0.0, 0.75))
    alone = viz.inspect_recording(tmp_path / "r.rrd", isolate=False)
    assert {k: v for k, v in info.items() if k != "footer"} == alone | {"time_range_s": info["time_range_s"]}


def test_inspect_refuses_a_truncated_recording_that_the_reader_only_warns_about(tmp_path):
    data = _small_recording(tmp_path / "r.rrd").read_bytes()
    (tmp_path / "cut.rrd").write_bytes(data[: int(len(data) * 0.3)])  # into a chunk
    with pytest.raises(viz.RecordingError, match=r"cut\.rrd: is a truncated rerun recording: \d+ bytes at byte "
                                                 r"offset \d+ were cut off"):
        viz.inspect_recording(tmp_path / "cut.rrd")
    (tmp_path / "end.rrd").write_bytes(data[: int(len(data) * 0.9)])  # the chunks whole, the footer lost
    info = viz.inspect_recording(tmp_path / "end.rrd")
    assert info["footer"] is False and info["timelines"]["step"]["frames"] == 4
    assert viz.inspect_recording(tmp_path / "r.rrd")["footer"] is True


def test_inspect_turns_a_native_abort_of_the_reader_into_a_recording_error(tmp_path, monkeypatch):
    # a damaged .rrd can make rerun's Rust reader panic, which aborts the process (SIGABRT);
    # inspect reads in a child process, and a child killed by a signal is reported by name
    import subprocess

    path = _small_recording(tmp_path / "r.rrd")

    def aborted(cmd, **kw):
        return subprocess.CompletedProcess(cmd, -6, "", "thread '<unnamed>' panicked at immutable.rs:298:9:\n"
                                                        "the offset of the new Buffer cannot exceed the length\n")

    monkeypatch.setattr(subprocess, "run", aborted)
    with pytest.raises(viz.RecordingError, match=r"r\.rrd: does not load as a rerun recording \(the reader aborted: "
                                                 r"signal 6; the offset of the new Buffer cannot exceed the length\)"):
        viz.inspect_recording(path)


def _segment(rec, i, value):
    rec.begin_segment(i)
    if value is not None:
        rec.set_time(i, 0.5 * i)
        rec.log_pose([0.1 * i, 0.2, 0.0], path=False)
        rec.log_maps(np.full(GRID.shape, value, np.uint8), np.zeros(GRID.shape, np.uint8),
                     np.full(GRID.shape, 0.5, np.float32))
    rec.commit_segment({"step": i})


def test_a_segmented_recording_holds_every_segment_in_order_and_skips_empty_ones(tmp_path):
    rec = viz.SegmentedRecorder(tmp_path / "r.rrd", GRID, tmp_path / "segs")
    for i, v in enumerate([0, 254, None, 255]):
        _segment(rec, i, v)
    assert not (tmp_path / "r.rrd").exists()  # nothing in place before it is assembled
    rec.assemble(4)
    fused = viz.read_recording(tmp_path / "r.rrd")["map/fused"]
    assert fused.steps.tolist() == [0, 1, 3] and fused.times.tolist() == [0.0, 0.5, 1.5]
    assert [int(v[0, 0]) for v in fused.values] == [0, 254, 255]
    assert "/map" in viz.inspect_recording(tmp_path / "r.rrd", isolate=False)["entities"]  # the static part


def test_a_resumed_segmented_recorder_carries_on_the_path_and_note_of_its_segments(tmp_path):
    rec = viz.SegmentedRecorder(tmp_path / "r.rrd", GRID, tmp_path / "segs")
    for i in range(3):
        _segment(rec, i, 0)
    again = viz.SegmentedRecorder(tmp_path / "r.rrd", GRID, tmp_path / "segs")
    assert again.restore(2) == {"step": 1}
    assert again._path_xy == [(0.0, 0.2), (0.1, 0.2)]


def test_an_uncommitted_segment_leaves_no_file_and_a_missing_one_stops_the_assembly(tmp_path):
    rec = viz.SegmentedRecorder(tmp_path / "r.rrd", GRID, tmp_path / "segs")
    _segment(rec, 0, 0)
    rec.begin_segment(1)
    rec.close()
    assert sorted(p.name for p in (tmp_path / "segs").iterdir()) == ["seg-000000.npz", "seg-000000.rrd"]
    with pytest.raises(viz.RecordingError, match=r"seg-000001\.rrd: segment of the recording missing \(1 of 2\)"):
        rec.assemble(2)
    with pytest.raises(viz.RecordingError, match=r"seg-000001\.npz: segment 1 of the recording cannot be read"):
        rec.restore(2)
    assert not (tmp_path / "r.rrd").exists()


def test_inspect_refuses_the_temporary_file_of_an_unfinished_write(tmp_path):
    tmp = tmp_path / ".tmp-run.rrd.k2j3h4.rrd"
    tmp.write_bytes(b"half")
    with pytest.raises(viz.RecordingError, match=r"temporary file of a write that did not finish.*"
                                                 r"the finished file is .*/run\.rrd"):
        viz.inspect_recording(tmp)
