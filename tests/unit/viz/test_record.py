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
    np.testing.assert_array_equal(got["map/ultrasound"].at(0), prob)
    assert got["map/ultrasound"].times[1] == pytest.approx(0.1)
    assert got["metrics/a/b"].values == (0.0, 1.0)
    assert "metrics/skip" not in got
    assert got["gate/C"].values == (1.0, 1.0)
    with pytest.raises(TypeError, match="costmap must have dtype uint8"):
        with viz.MapRecorder(tmp_path / "x.rrd", grid) as bad:
            bad.log_maps(cost.astype(np.int32), cost, prob)
    assert not (tmp_path / "x.rrd").exists() and not list(tmp_path.glob(".tmp-*"))
