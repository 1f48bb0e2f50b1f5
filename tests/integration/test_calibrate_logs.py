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
    # the default holdout, as the test above: the same shapes, so the fits compiled there serve
    # (the step limit is an array, not a static int)
    rc = cli.main(["calibrate", "ultrasound", str(log), "--reference", str(ref), "--out", str(tmp_path / "p.json"),
                   "--max-steps", "1"])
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


def _two_cone_log(path, duration=20.0, narrow=math.radians(20.0), wide=math.radians(50.0)):
    """One log of the 8-sensor ring whose sensors us0-us3 have a ``narrow`` cone and us4-us7 a
    ``wide`` one: two seeded runs of the same route (true poses: the same in both) with their
    readings merged by sensor."""
    from jaxfusion.io.log import LogWriter

    a = calib.srf08_calibration_log(fov=narrow, range_noise=TRUE_SIGMA, duration=duration, seed=4)
    b = calib.srf08_calibration_log(fov=wide, range_noise=TRUE_SIGMA, duration=duration, seed=4)
    assert np.array_equal(a.pose_true, b.pose_true)
    us = a.ultrasound
    keep_a, keep_b = a.us_sensor < 4, b.us_sensor >= 4
    t = np.concatenate([a.us_time[keep_a], b.us_time[keep_b]])
    order = np.argsort(t, kind="stable")
    ids = np.array([f"us{int(s)}" for s in np.concatenate([a.us_sensor[keep_a], b.us_sensor[keep_b]])], object)
    fov = np.concatenate([np.full(keep_a.sum(), narrow), np.full(keep_b.sum(), wide)])
    rng = np.concatenate([a.us_range[keep_a], b.us_range[keep_b]])
    with LogWriter(path, metadata={"source": "test", "scenario": "two cones"}) as w:
        for i, (x, y, yaw) in enumerate(np.asarray(us.mounts, np.float64)):
            w.add_sensor(f"us{i}", "ultrasound", x=float(x), y=float(y), z=float(us.z), yaw=float(yaw))
        w.write_poses(a.pose_time, a.pose_true[:, 0], a.pose_true[:, 1], a.pose_true[:, 2])
        w.write_ranges(t[order], ids[order], rng[order], min_range=us.min_range, max_range=us.max_range,
                       fov=fov[order])
    # the simulator's true map at 0.01 m, as for the simulated log above: the same map and, with
    # 20 s against 70 % of 30 s, the same padded readings per sensor, so the fits compiled there serve
    g = jf.make_grid((-0.2, -0.2), 0.01, (440, 640))
    occ = M.ground_truth(a.world, g).any
    ref = save_map(path.parent / "truth.map.npz", costmap=np.where(occ, 254, 0).astype(np.uint8), origin=(-0.2, -0.2),
                   resolution=0.01)
    return path, ref


def test_two_cones_get_two_inverse_models_and_replay_maps_each_sensor_with_its_own(tmp_path, capsys):
    log, ref = _two_cone_log(tmp_path / "two.jflog")
    out = tmp_path / "p.json"
    assert cli.main(["calibrate", "ultrasound", str(log), "--reference", str(ref), "--holdout", "0",
                     "--out", str(out)]) == cli.EXIT_OK
    text = capsys.readouterr().out
    assert "== sensor us0: inverse model ForouherGaussian (Levenberg-Marquardt" in text
    doc = calib.load_params(out)
    s = doc["sensors"]
    assert sorted(s) == [f"us{i}" for i in range(8)]
    narrow = np.degrees([s[f"us{i}"]["fov"] for i in range(4)])
    wide = np.degrees([s[f"us{i}"]["fov"] for i in range(4, 8)])
    # two groups of fitted cones (20 s of a 50 deg cone pins each sensor's angle only to +-10 deg)
    assert narrow.max() + 10.0 < wide.min(), (narrow, wide)
    assert abs(np.median(narrow) - 20.0) < 2.0 and abs(np.median(wide) - 50.0) < 6.0, (narrow, wide)
    fits = doc["fits"]["inverse_model_per_sensor"]
    th = lambda i: fits[f"us{i}"]["params"]["sigma_theta"]  # noqa: E731
    assert all(th(i)["stderr"] is None or th(i)["stderr"] > 0 for i in range(8))
    assert th(0)["bounds"][1] < th(4)["bounds"][1]  # each sensor's widths bounded by its own cone
    # replay: each sensor with its own model and opening angle, against the file's one model for all
    shared = tmp_path / "shared.json"
    calib.save_params(shared, {k: v for k, v in doc.items() if k != "sensors"})
    for name, p in (("own", out), ("one", shared)):
        assert cli.main(["replay", str(log), "--params", str(p), "--out", str(tmp_path / name),
                         "--record-every", "0", "--dt", "0.5"]) == cli.EXIT_OK
    capsys.readouterr()
    with np.load(tmp_path / "own" / "two.jflog.map.npz") as a, np.load(tmp_path / "one" / "two.jflog.map.npz") as b:
        assert a["costmap"].shape == b["costmap"].shape
        differ = int(np.sum(a["costmap"] != b["costmap"]))
    assert differ > 100, differ
    # a params file naming a sensor the log lacks: exit 3, one line naming it
    bad = dict(doc, sensors=dict(s, us9=s["us0"]))
    calib.save_params(tmp_path / "bad.json", bad)
    rc = cli.main(["replay", str(log), "--params", str(tmp_path / "bad.json"), "--out", str(tmp_path / "bad"),
                   "--record-every", "0"])
    err = capsys.readouterr().err
    assert rc == cli.EXIT_INPUT
    assert "the params name sensor 'us9', which the log lacks" in err and "two.jflog" in err
