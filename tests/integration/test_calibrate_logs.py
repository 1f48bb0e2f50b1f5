"""`jaxfusion calibrate ultrasound LOG... --reference REF` as a user types it: a simulated log with
known sensor parameters against the simulator's true map, the real Pioneer log against its
reference map, and the exit codes of bad input and of a failed fit."""

import json
import math

import numpy as np
import pytest

import calib
import jaxfusion as jf
from jaxfusion import cli
from jaxfusion.eval import metrics as M
from jaxfusion.io.maps import save_map
from jaxfusion.sim.to_log import write_simlog

TRUE_FOV = math.radians(35.0)
TRUE_SIGMA = 0.02


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A 30 s run of the 8-sensor SRF08 ring (35 deg, 2 cm noise) written as a log with its true
    poses, and the simulator's true map at 0.01 m as a .map.npz."""
    d = tmp_path_factory.mktemp("sim")
    log = calib.srf08_calibration_log(fov=TRUE_FOV, range_noise=TRUE_SIGMA, duration=30.0, seed=4)
    write_simlog(log, d / "run.jflog", true_poses=True)
    g = jf.make_grid((-0.2, -0.2), 0.01, (440, 640))
    occ = M.ground_truth(log.world, g).any
    ref = save_map(d / "truth.map.npz", costmap=np.where(occ, 254, 0).astype(np.uint8), origin=(-0.2, -0.2),
                   resolution=0.01)
    return d / "run.jflog", ref


def test_simulated_log_recovers_the_true_opening_angle_and_range_noise(simulated, tmp_path, capsys):
    log, ref = simulated
    out = tmp_path / "p.json"
    rc = cli.main(["calibrate", "ultrasound", str(log), "--reference", str(ref), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == cli.EXIT_OK
    assert "== sensor us0: beam-mixture range model (BFGS)" in text and "optimistix: successful" in text
    assert "== held out (" in text
    doc = calib.load_params(out)
    rows = doc["range_model"]["sensors"]
    fov = np.median([r["fov"] for r in rows])
    sigma = np.median([r["sigma"] for r in rows])
    assert abs(math.degrees(fov - TRUE_FOV)) < 1.0, math.degrees(fov)
    assert abs(sigma - TRUE_SIGMA) < 0.1 * TRUE_SIGMA, sigma
    rec = doc["calibration"]
    assert rec["logs"] == [str(log)] and rec["reference"]["source"] == str(ref)
    ho = rec["held_out"]
    assert ho["log_likelihood_per_reading"]["calibrated"] > ho["log_likelihood_per_reading"]["default"]
    assert set(ho["map"]) == {"default", "calibrated"}
    assert {"occupied_iou", "free_iou", "false_positive_cells"} <= set(ho["map"]["calibrated"])


def test_a_fit_that_fails_exits_1_with_the_solver_message_and_the_parameters(simulated, tmp_path, capsys):
    log, ref = simulated
    rc = cli.main(["calibrate", "ultrasound", str(log), "--reference", str(ref), "--out", str(tmp_path / "p.json"),
                   "--max-steps", "1", "--holdout", "0"])
    err = capsys.readouterr().err
    assert rc == cli.EXIT_FAILED
    assert "fit failed (range model, sensor us0): nonlinear_max_steps_reached: The maximum number of steps" in err
    assert "parameters at failure: fov " in err


def test_a_log_outside_the_reference_exits_3_with_one_line_naming_it(simulated, tmp_path, capsys):
    log, _ = simulated
    far = save_map(tmp_path / "far.map.npz", costmap=np.full((10, 10), 254, np.uint8), origin=(100.0, 100.0),
                   resolution=0.1)
    rc = cli.main(["calibrate", "ultrasound", str(log), "--reference", str(far), "--out", str(tmp_path / "p.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == cli.EXIT_INPUT
    assert len(err) == 1 and "run.jflog: none of its" in err[0] and "inside the reference's extent" in err[0]


def test_logs_without_a_reference_are_a_usage_error(simulated, tmp_path, capsys):
    log, _ = simulated
    rc = cli.main(["calibrate", "ultrasound", str(log), "--out", str(tmp_path / "p.json")])
    assert rc == cli.EXIT_USAGE
    assert "needs --reference" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


@pytest.mark.parametrize("what", ["ultrasound", "underwater"])
def test_calibrate_without_inputs_or_simulated_is_a_usage_error(what, tmp_path, capsys):
    rc = cli.main(["calibrate", what, "--out", str(tmp_path / "p.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == cli.EXIT_USAGE
    assert len(err) == 1 and f"calibrate {what} needs" in err[0] and "--simulated" in err[0]
    assert not (tmp_path / "p.json").exists()


def test_pioneer_log_converts_and_calibrates_against_its_reference(shared_data, tmp_path, capsys):
    log = tmp_path / "pioneer.jflog"
    assert cli.main(["convert", str(shared_data / "pioneer-8-sonar"), "-o", str(log)]) == cli.EXIT_OK
    ref = tmp_path / "pioneer.jflog.reference.map.npz"
    assert ref.is_file()
    out = tmp_path / "p.json"
    rc = cli.main(["calibrate", "ultrasound", str(log), "--reference", str(ref), "--model", "TextbookModel",
                   "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == cli.EXIT_OK, text
    doc = json.loads(out.read_text())
    rec = doc["calibration"]
    assert rec["readings"]["read"] == 3304
    assert rec["readings"]["held_out"] > 0.25 * 3304
    assert doc["inverse_model"]["type"] == "TextbookModel"
    assert doc["range_model"]["sensor_ids"] == list(calib.SONAR_IDS)
    assert "== sensor sonar1:" in text
