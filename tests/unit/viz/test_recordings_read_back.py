"""The recordings a person opens, read back: the glass-pane recording (through the experiment's own
recording calls, on a small synthetic run) and the lake survey's (its recorder, on a 6 x 6 m lake
with a synthetic map): every step at a time of its own, every blueprint view naming entities
that exist, the recording spanning the run."""

import collections

import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.eval import glass_panes as G
from jaxfusion.viz import record as R

Beams = collections.namedtuple("Beams", "x y yaw fov range min_range max_range")


def _glass_pane_run(tmp_path):
    """12 steps on a 3 x 2 m grid; steps 2, 5 and 6 repeat the time before them (the sub-steps of
    one bin); steps 3 and 7 have no readings (NaN ranges only)."""
    grid = jf.make_grid((0.0, 0.0), 0.05, (40, 60))
    step_time = np.array([0.1, 0.2, 0.2, 0.3, 0.4, 0.4, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9])
    T, B = len(step_time), 3
    rng = np.random.default_rng(0)
    rngs = np.where(rng.random((T, B)) < 0.2, np.inf, rng.uniform(0.3, 1.5, (T, B)))
    rngs[[3, 7]] = np.nan
    rngs[:, 2] = np.nan  # a padding slot
    beams = Beams(x=np.full((T, B), 1.0), y=np.full((T, B), 1.0), yaw=np.tile([0.0, 0.5, -0.5], (T, 1)),
                  fov=np.full((T, B), 0.5), range=rngs, min_range=np.full((T, B), 0.05), max_range=np.full((T, B), 3.0))
    robot = np.stack([np.linspace(0.5, 2.5, T), np.full(T, 1.0), np.zeros(T)], -1)
    gate = rng.integers(0, 4, (T, B))
    truth = np.zeros((40, 60), bool)
    truth[20, 30:40] = True
    path = tmp_path / "gp.rrd"
    rec, times = G.open_recording(path, grid, truth, step_time, dt=0.1, kinds=G.KINDS, pane=True, recording_id="t")
    every = 4
    for kind in G.KINDS:
        for end in range(every, T + 1, every):
            summary = {"pane_detection": end / T, "other_detection": 0.5, "false_positive_cells": end,
                       "false_positive_fraction": 0.01, "pane_width": 1.0, "pane_real_width": 2.0}
            maps = None
            if kind == "fused":
                cost = np.where(truth, 254, 0).astype(np.uint8)
                maps = (cost, cost, np.full((40, 60), 0.25, np.float32))
            G.record_chunk(rec, kind, summary, end, times, robot=robot, beams=beams,
                           gate=gate[end - every:end] if kind == "fused" else None, maps=maps)
    rec.close()
    return path, step_time, times, rngs


def test_glass_pane_recording_gives_each_step_its_own_time_and_spans_the_run(tmp_path):
    path, step_time, times, rngs = _glass_pane_run(tmp_path)
    assert R.recording_problems(path) == []
    st = R.step_times(path)
    assert sorted(st) == list(range(len(step_time)))  # every step, from the empty map at step 0
    got = np.array([st[k].pop() for k in sorted(st)])
    assert np.all(np.diff(got) > 0)
    np.testing.assert_allclose(got, times, atol=1e-9)
    info = R.inspect_recording(path, isolate=False)
    assert info["time_range_s"] == pytest.approx((0.1, step_time[-1]))  # the run's span
    assert info["frames"] == len(step_time)


def test_glass_pane_recording_logs_cones_and_gates_only_for_steps_with_readings(tmp_path):
    path, step_time, _, rngs = _glass_pane_run(tmp_path)
    got = R.read_recording(path)
    with_readings = [k for k in range(len(step_time)) if np.any(~np.isnan(rngs[k]))]
    np.testing.assert_array_equal(got["gate/A"].steps, with_readings)
    per_step = sum(np.asarray(got[f"gate/{g}"].values) for g in R.GATE_LABELS)
    np.testing.assert_array_equal(per_step, [np.sum(~np.isnan(rngs[k])) for k in with_readings])  # padding not counted
    fused = got["map/fused"]
    assert fused.steps[0] == 0 and np.all(fused.values[0] == jf.NO_INFORMATION)  # the empty map first
    np.testing.assert_allclose(got["map/ultrasound"].values[0], 0.5)
    np.testing.assert_allclose(got["map/ultrasound"].last, 0.25)
    for kind in G.KINDS:  # one entity per metric and kind, so one panel per unit can show them
        assert f"metrics/pane_detection/{kind}" in got and f"metrics/false_positive_cells/{kind}" in got
    assert got["metrics/pane_width/real"].last == 2.0


def test_glass_pane_blueprint_fixes_the_map_views_to_the_map_and_splits_plots_by_unit(tmp_path):
    path, *_ = _glass_pane_run(tmp_path)
    views = R.blueprint_views(path)
    names = [v["name"] for v in views]
    assert {"pane found (fraction)", "other objects found (fraction)", "false positives (cells)", "pane width (m)",
            "gate cases per step (beams)"} <= set(names)
    assert sum(v["class"] == "2D" for v in views) == 3


def test_distinct_times_spreads_the_sub_steps_of_a_bin_and_keeps_the_span():
    t = np.array([0.1, 0.1, 0.2, 0.3, 0.3, 0.3])
    np.testing.assert_allclose(R.distinct_times(t, 0.1), [0.05, 0.1, 0.2, 0.3 - 0.2 / 3, 0.3 - 0.1 / 3, 0.3])
    np.testing.assert_array_equal(R.distinct_times([0.5, 0.7], 0.1), [0.5, 0.7])
    with pytest.raises(ValueError, match="dt must be > 0"):
        R.distinct_times(t, 0.0)
    with pytest.raises(ValueError, match="step_time must not go back"):
        R.distinct_times([0.2, 0.1], 0.1)


def test_recording_problems_names_a_view_of_nothing_and_a_shared_time(tmp_path):
    import rerun as rr
    import rerun.blueprint as rrb

    rec = rr.RecordingStream("t")
    rec.save(str(tmp_path / "bad.rrd"))
    rec.send_blueprint(rrb.Blueprint(rrb.TimeSeriesView(name="plot", contents=["missing/**"])))
    for step in (0, 1):
        rec.set_time("step", sequence=step)
        rec.set_time("time", duration=1.0)
        rec.log("x", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    problems = R.recording_problems(tmp_path / "bad.rrd")
    assert any("time 1 s is shared by steps [0, 1]" in p for p in problems)
    assert any("'plot' shows 'missing/**'" in p for p in problems)


def test_lake_recording_grows_per_batch_and_spans_the_survey(tmp_path):
    from jaxfusion.eval.lake_survey import SurveyRecorder
    from jaxfusion.sim import lake as L
    from jaxfusion.underwater.scan import MechanicalScan

    lake = L.make_lake(2, 6, 6)
    route = L.lawnmower(lake, spacing_m=2.0, margin_m=1.0, seed=2)
    pings = L.simulate_pings(lake, route, MechanicalScan(), seed=2)
    res = 0.25
    D, H, W = int(np.ceil((lake.d_max + 1) / res)), int(np.ceil(lake.height / res)), int(np.ceil(lake.width / res))
    grid = jf.make_grid((0.0, 0.0, -D * res), res, (D, H, W))
    sr = SurveyRecorder(tmp_path / "lake.rrd", lake, route, pings, shape=(H, W), resolution=res, threshold=0.7)
    batches = np.array_split(np.arange(len(route.t)), 3)
    Lo = np.full((D, H, W), -2.0, np.float32)
    for i, sl in enumerate(batches):
        Lo[D // 2, :, : (i + 1) * W // 3] = 3.0  # the bed found so far: a third more of it each batch
        sr.log_batch(i, grid, Lo, sl)
    sr.close()
    path = tmp_path / "lake.rrd"
    assert R.recording_problems(path, sequence="ping") == []
    info = R.inspect_recording(path, isolate=False)
    t0 = route.t[0]
    assert info["timelines"]["batch"]["frames"] == 3
    first = np.array_split(batches[0], -(-len(batches[0]) // SurveyRecorder.PING_STEP))[0][-1]
    assert info["timelines"]["time"]["range"] == pytest.approx([route.t[first] - t0, route.t[batches[-1][-1]] - t0])
    assert info["timelines"]["ping"]["frames"] == sum(-(-len(b) // SurveyRecorder.PING_STEP) for b in batches)
    assert info["timelines"]["time"]["range"][1] == pytest.approx(route.t[-1] - t0)  # the survey's span
    views = {v["name"]: v for v in R.blueprint_views(path)}
    assert {v["class"] for v in views.values()} == {"3D", "2D", "TimeSeries"}
    # the terrain and the depth map grow: logged once per batch, not once as static data
    from rerun.chunk import RrdReader

    rows = collections.Counter()
    for c in RrdReader(str(path)).stream():
        if str(c.entity_path) in ("/world/terrain", "/depth_map/image") and not c.is_static:
            rows[str(c.entity_path)] += c.num_rows
    assert rows == {"/world/terrain": 3, "/depth_map/image": 3}
    got = R.read_recording(path)
    cov = got["metrics/coverage/grid"].values
    assert len(cov) == 3 and cov[0] < cov[1] < cov[2]


def test_glass_pane_recording_shows_each_forward_map_in_a_view_of_its_own(tmp_path):
    grid = jf.make_grid((0.0, 0.0), 0.05, (40, 60))
    truth = np.zeros((40, 60), bool)
    truth[20, 30:40] = True
    step_time = np.array([0.1, 0.2, 0.3])
    path = tmp_path / "fw.rrd"
    rec, times = G.open_recording(path, grid, truth, step_time, dt=0.1, kinds=G.ALL_KINDS, pane=True,
                                  recording_id="t")
    summary = {"pane_detection": 0.5, "other_detection": 0.5, "false_positive_cells": 3,
               "false_positive_fraction": 0.01, "pane_width": 1.0, "pane_real_width": 2.0}
    for kind in G.KINDS:
        G.record_chunk(rec, kind, summary, 3, times)
    for kind in G.FORWARD_KINDS:
        G.record_chunk(rec, kind, summary, 3, times)
        rec.log_layer(f"map/{kind}", np.where(truth, 254, 0).astype(np.uint8))
    with pytest.raises(ValueError, match="entity must lie under map/"):
        rec.log_layer("forward", np.zeros((40, 60), np.uint8))
    rec.close()
    assert R.recording_problems(path) == []
    views = R.blueprint_views(path)
    assert sum(v["class"] == "2D" for v in views) == 5
    got = R.read_recording(path)
    for kind in G.FORWARD_KINDS:
        assert np.array_equal(got[f"map/{kind}"].last, np.where(truth, 254, 0))
        assert f"metrics/pane_detection/{kind}" in got


def test_forward_checkpoints_split_the_log_at_chunk_ends_before_its_end():
    assert G.forward_checkpoints(200, 10, 4) == (50, 100, 150)
    assert G.forward_checkpoints(95, 10, 4) == (30, 50, 80)  # rounded up to a chunk's end
    assert G.forward_checkpoints(5, 10, 4) == () and G.forward_checkpoints(200, 10, 1) == ()
    with pytest.raises(ValueError, match="every"):
        G.forward_checkpoints(200, 0, 4)


def test_forward_metrics_fitted_at_checkpoints_read_back_as_time_series(tmp_path):
    grid = jf.make_grid((0.0, 0.0), 0.05, (40, 60))
    truth = np.zeros((40, 60), bool)
    truth[20, 30:40] = True
    step_time = np.arange(1, 41) * 0.1
    path = tmp_path / "fw.rrd"
    rec, times = G.open_recording(path, grid, truth, step_time, dt=0.1, kinds=G.ALL_KINDS, pane=True,
                                  recording_id="t")
    ends = G.forward_checkpoints(40, 10, 4) + (40,)
    for i, end in enumerate(ends):  # what run_scenario_maps logs per checkpoint fit
        summary = {"pane_detection": 0.2 * (i + 1), "other_detection": 0.5, "false_positive_cells": 3,
                   "false_positive_fraction": 0.01, "pane_width": 1.0, "pane_real_width": 2.0}
        G.record_chunk(rec, "forward", summary, end, times)
        rec.log_layer("map/forward", np.where(truth, 254, 0).astype(np.uint8))
    rec.close()
    got = R.read_recording(path)
    series = got["metrics/pane_detection/forward"]
    np.testing.assert_array_equal(series.steps, np.array(ends) - 1)
    np.testing.assert_allclose(series.values, [0.2, 0.4, 0.6, 0.8])
    assert len(got["map/forward"].steps) == 4
