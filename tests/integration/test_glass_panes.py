"""The glass-pane experiment (Forouher et al., section IV): the issue's expected results on the
seeded scenarios 1-3, the figures, the JSON, and the rerun recording read back against the maps."""

import json

import numpy as np
import pytest
from PIL import Image

import jaxfusion as jf
from jaxfusion.eval import glass_panes as G
from jaxfusion.eval import metrics as M
from jaxfusion.viz import png as _viz
from jaxfusion.viz import record as _record

SCENARIOS = ("scenario1", "scenario2", "scenario3", "side_approach")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """Scenarios 1-3 and the side approach with seed 0, figures and recordings (one compiled scan per map kind is
    shared by the three: same grid, same step shapes)."""
    out = tmp_path_factory.mktemp("glass_panes")
    res = G.run_experiment(out, scenarios=SCENARIOS, seed=0, record=True, figures=True)
    return out, res


def _summary(res, name, kind):
    return res["results"][name]["summary"][kind]


@pytest.mark.parametrize("name", ["scenario1", "scenario2"])
def test_pane_invisible_to_the_camera(experiment, name):
    _, res = experiment
    assert _summary(res, name, "camera")["pane_detection"] <= 0.1


@pytest.mark.parametrize("name", ["scenario1", "scenario2"])
def test_pane_detected_when_fused(experiment, name):
    _, res = experiment
    assert _summary(res, name, "fused")["pane_detection"] >= 0.9


@pytest.mark.parametrize("name", ["scenario1", "scenario2"])
def test_fusion_keeps_everything_the_camera_detects(experiment, name):
    _, res = experiment
    r = res["results"][name]
    cam, fused = r["metrics"]["camera"]["detection"], r["metrics"]["fused"]["detection"]
    for obj, d in cam.items():
        if np.isfinite(d):
            assert fused[obj] >= d, obj
    cam_occ, fused_occ = r["maps"]["camera"]["occupied"], r["maps"]["fused"]["occupied"]
    assert cam_occ.any()
    assert not np.any(cam_occ & ~fused_occ)


@pytest.mark.parametrize("name", ["scenario1", "scenario2"])
def test_fusion_adds_few_false_positives(experiment, name):
    _, res = experiment
    m = res["results"][name]["metrics"]
    bound = m["camera"]["false_positive_cells"] + 0.01 * m["fused"]["observed_cells"]
    assert m["fused"]["false_positive_cells"] <= bound


@pytest.mark.parametrize("kind", ["ultrasound", "fused"])
def test_blinded_camera_pane_and_wall_ahead_from_ultrasound(experiment, kind):
    # Scenario 3: the robot drives west along the bottom wall (y = 0) at y = 0.5 and ends at
    # (3.8, 0.5) facing the pane (x = 3, y 0-1) with the wall on its left, where the sensors
    # point (-15 ... 75 deg).  "The wall in front of the robot" is the wall between the
    # robot's x and the pane, x in [3.0, 3.8], which the cones of the left sensors meet at
    # less than the wall's 60 deg specular limit.  Both must be seen from ultrasound alone;
    # the camera layer is empty (blinded), so the fused map is the ultrasound one.
    _, res = experiment
    r = res["results"]["scenario3"]
    grid, truth = r["grid"], r["truth"]
    occ = r["maps"][kind]["occupied"]
    assert not r["maps"]["camera"]["occupied"].any()
    det = M.detection(occ, truth)
    assert det["pane"] >= 0.9
    xs = np.asarray(grid.origin)[0] + (np.arange(grid.shape[1]) + 0.5) * grid.resolution
    ahead = np.broadcast_to((xs >= 3.0) & (xs <= 3.8), grid.shape)
    assert M.detection(occ, truth, within=ahead)["wall"] >= 0.9


def test_side_approach_fused_map_misses_the_pane_foot_that_ultrasound_sees(experiment):
    # The failure case found here: approaching at right angles to the wall, beams that graze
    # the pane clear its foot, and the later echoes that cover the foot are at the range of
    # the camera-seen wall (case A), so the fused map never marks it again.
    _, res = experiment
    r = res["results"]["side_approach"]
    grid, truth = r["grid"], r["truth"]
    assert _summary(res, "side_approach", "ultrasound")["pane_detection"] >= 0.9
    assert _summary(res, "side_approach", "fused")["pane_detection"] < 0.9
    near = M.dilate(r["maps"]["fused"]["occupied"], 1)
    missed = truth.outlines[truth.names.index("pane")] & ~near
    iy, _ = np.nonzero(missed)
    y = np.asarray(grid.origin)[1] + (iy + 0.5) * grid.resolution
    assert missed.sum() > 0 and np.all(y < 0.25)  # the foot: the cells next to the wall


def test_figures_written_at_the_map_size(experiment):
    out, res = experiment
    grid = res["results"]["scenario1"]["grid"]
    for name in SCENARIOS:
        for kind in G.KINDS:
            path = out / f"glass_panes_{name}_{kind}.png"
            with Image.open(path) as img:
                assert img.format == "PNG"
                assert img.size == _viz.figure_size(grid) and img.size[0] >= 1200
    assert not list(out.glob(".tmp-*"))


def test_recording_holds_the_computed_maps(experiment):
    out, res = experiment
    r = res["results"]["scenario1"]
    path = out / "glass_panes_scenario1.rrd"
    rec = _record.read_recording(path)
    assert _record.recording_problems(path) == []  # a time of its own per step, no view of nothing
    info = _record.inspect_recording(path, isolate=False)
    n_steps = info["frames"]
    fused = rec["map/fused"]
    assert fused.steps[0] == 0 and np.all(fused.values[0] == jf.NO_INFORMATION)  # the empty map first
    assert fused.steps[-1] == n_steps - 1
    assert len(fused.steps) == 1 + -(-n_steps // G.SETTINGS["every"])
    # the recording spans the run: from step 0 to the end of the bin of the last reading or frame
    dt = G.SETTINGS["dt"]
    end = max(r["log"].us_time.max(), r["log"].cam_time.max())
    assert info["time_range_s"] == pytest.approx((fused.times[0], fused.times[-1]))
    assert 0 < fused.times[0] <= dt and end <= fused.times[-1] <= end + dt + 1e-9
    np.testing.assert_array_equal(fused.last, r["maps"]["fused"]["costmap"])
    assert fused.last.dtype == np.uint8
    np.testing.assert_array_equal(rec["map/camera"].last, r["maps"]["fused"]["camera_layer"])
    np.testing.assert_allclose(rec["map/ultrasound"].last, r["maps"]["fused"]["us_prob"],
                               atol=0.5 / _record.PROB_LEVELS)
    truth = rec["map/truth"]
    np.testing.assert_array_equal(truth.last.astype(bool), r["truth"].any)
    # the maps evolve: fewer unknown cells at the end than after the first chunk
    assert np.sum(fused.values[0] == jf.NO_INFORMATION) > np.sum(fused.last == jf.NO_INFORMATION)
    # gate cases: one count per step with readings and case, summing to the marking beams
    counts = sum(np.asarray(rec[f"gate/{c}"].values) for c in ("A", "B", "C"))
    assert counts.sum() > 0 and np.all(np.diff(rec["gate/A"].steps) >= 1)
    last = rec["metrics/pane_detection/fused"]
    assert last.last == pytest.approx(r["summary"]["fused"]["pane_detection"])
    for kind in G.KINDS:
        assert f"metrics/false_positive_cells/{kind}" in rec


def test_json_has_every_scenario_kind_and_metric(experiment):
    out, res = experiment
    data = json.loads((out / "glass_panes.json").read_text())
    assert set(data["scenarios"]) == set(SCENARIOS)
    for name in SCENARIOS:
        objects = set(res["results"][name]["truth"].names)
        for kind in G.KINDS:
            m = data["scenarios"][name]["metrics"][kind]
            assert set(m["detection"]) == objects
            for key in ("false_positive_cells", "false_positive_fraction", "observed_cells", "pane_width",
                        "pane_real_width", "pane_overestimation"):
                assert key in m
            assert set(data["scenarios"][name]["summary"][kind]) >= {"pane_detection", "other_detection"}


def test_table_has_a_row_per_scenario_and_kind(experiment):
    _, res = experiment
    rows = res["table"].splitlines()[2:]
    assert len(rows) == len(SCENARIOS) * len(G.KINDS)


def test_unknown_scenario_and_kind_rejected(tmp_path):
    with pytest.raises(ValueError, match="scenarios must be among"):
        G.run_experiment(tmp_path, scenarios=("nope",))
    with pytest.raises(ValueError, match="kind must be one of"):
        G.kind_params("lidar")


def test_the_prior_reaches_the_glass_pane_maps():
    # the harness starts its fixed grid from the prior as every path does (jaxfusion.init_state):
    # cells the ultrasound layer never observed read the prior, not 0.5
    assert G.SETTINGS["prior"] == 0.5 and float(G.kind_params("fused").update.prior) == 0.5
    res = G.run_scenario_maps("scenario2", 0, settings={"prior": 0.3}, kinds=("ultrasound",))
    m = res["maps"]["ultrasound"]
    unobserved = ~m["known"]  # ultrasound only: known = observed by the ultrasound layer
    assert 0 < unobserved.sum() < unobserved.size
    np.testing.assert_allclose(m["us_prob"][unobserved], 0.3, rtol=1e-5)
    assert np.all(m["costmap"][unobserved] == jf.NO_INFORMATION)



@pytest.fixture(scope="module")
def office_fit():
    """The glass-pane robot's inverse model fitted on one loop of the office run, as the
    calibration experiment fits it (its quick setting), at the opening angle the range fit
    recovers (35 degrees)."""
    import math

    import calib

    inv, _ = calib.calibrate_inverse(math.radians(35.0), quick=True)
    assert inv.fit.messages() == ["successful"]
    return inv


def test_calibrated_inverse_model_is_no_worse_in_the_fused_glass_pane_maps(experiment, office_fit):
    # The calibration experiment's claim: fitted on the office run, the model maps the glass-pane
    # scenarios 1 and 2 of Forouher et al. through the fused pipeline no worse than the default
    # (every condition of no_worse), and it cuts the ultrasound-only maps' false positives by more
    # than 40 %.  The default model's maps are the experiment's own (same seed and settings).
    import calib

    _, res = experiment
    for name in ("scenario1", "scenario2"):
        d = res["results"][name]["summary"]
        c = G.run_scenario_maps(name, 0, model=office_fit.model, kinds=("ultrasound", "fused"))["summary"]
        assert calib.no_worse(d["fused"], c["fused"]) == [], name
        assert c["fused"]["false_positive_cells"] < d["fused"]["false_positive_cells"], name
        assert c["ultrasound"]["false_positive_cells"] < 0.6 * d["ultrasound"]["false_positive_cells"], name
        assert c["ultrasound"]["pane_detection"] >= d["ultrasound"]["pane_detection"], name
