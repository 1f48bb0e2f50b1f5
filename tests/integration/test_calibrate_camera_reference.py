"""`jaxfusion calibrate ultrasound LOG --reference camera` as a user types it: a simulated log with a
depth camera and the 8-sensor SRF08 ring (35 deg, 2 cm noise) in a room with a glass pane the camera
sees through.  The camera layer is the reference only in the cells it observed: the readings that end
on the pane (unknown to the camera) are not fitted, and the report says how many readings are left."""

import math
import re

import numpy as np
import pytest

import calib
from calib import _scenes as S
from jaxfusion import cli
from jaxfusion.sim import indoor as I
from jaxfusion.sim.to_log import write_simlog

TRUE_FOV = math.radians(35.0)
TRUE_SIGMA = 0.02
PANE = ((2.0, 2.6), (3.6, 2.6))


@pytest.fixture(scope="module")
def camera_log(tmp_path_factory):
    """A 24 s run with true poses, and the camera reference the library builds from it."""
    d = tmp_path_factory.mktemp("camref")
    world = I.make_world([
        I.wall("room", [(0.0, 0.0), (6.0, 0.0), (6.0, 4.0), (0.0, 4.0)], closed=True),
        I.pane("glass", PANE[0], PANE[1], z_max=1.0),
        I.box("box_a", (1.8, 1.0), (0.6, 0.4), yaw=0.3, z_max=1.0),
        I.box("box_b", (4.2, 3.1), (0.5, 0.5), yaw=-0.4, z_max=1.0),
    ])
    us = I.ultrasound_array(S.SRF08_RING, fov=TRUE_FOV, range_noise=TRUE_SIGMA, max_range=3.0)
    cam = I.depth_camera(stride=6, frame_every=12)
    log = I.simulate(world, S._looped(S.calibration_route(), 24.0), us, cam, duration=24.0, seed=3, name="camref")
    path = d / "run.jflog"
    write_simlog(log, path, true_poses=True)
    return path, calib.camera_reference([path])


def _end_points(r):
    end = np.where(np.isfinite(r.range) & (r.range < r.max_range), r.range, r.max_range)
    return r.x + end * np.cos(r.yaw), r.y + end * np.sin(r.yaw)


def test_camera_reference_leaves_the_glass_pane_unknown(camera_log):
    _, ref = camera_log
    xs = np.linspace(PANE[0][0] + 0.05, PANE[1][0] - 0.05, 40)
    row, col, ok = ref.cell(xs, np.full(xs.shape, PANE[0][1]))
    assert ok.all()
    assert not ref.known[row, col].any()  # the camera sees through the pane: neither occupied nor free
    assert ref.occupied.sum() > 100 and ref.free.sum() > 1000


def test_readings_that_end_on_the_pane_are_not_fitted_and_the_count_left_is_reported(camera_log, tmp_path, capsys):
    path, ref = camera_log
    out = tmp_path / "p.json"
    # --holdout 0: the held-out maps are checked against a map reference in test_calibrate_logs;
    # here the count of readings the camera leaves is the point (and the suite is over budget)
    rc = cli.main(["calibrate", "ultrasound", str(path), "--reference", "camera", "--holdout", "0",
                   "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == cli.EXIT_OK
    m = re.search(r"readings: (\d+) read, (\d+) inside the reference's extent, (\d+) ending in cells the camera "
                  r"observed; (\d+) fitted, (\d+) held out", text)
    assert m, text[:400]
    n_read, n_inside, n_cam, n_fit, n_held = (int(v) for v in m.groups())
    # the count left, recomputed here from the reference's known cells and the readings' end points
    r = calib.read_log_readings(path)
    ex, ey = _end_points(r)
    row, col, ok = ref.cell(ex, ey)
    observed = ok & ref.known[row, col] & ref.inside(r.x, r.y)
    assert n_read == len(r) and n_cam == int(observed.sum()) < n_inside
    assert n_fit == n_cam and n_held == 0
    # readings whose echo came from the pane (their end point within 3 cm of it) are all left out
    on_pane = np.isfinite(r.range) & (r.range < r.max_range) & (np.abs(ey - PANE[0][1]) < 0.03) \
        & (ex > PANE[0][0] + 0.05) & (ex < PANE[1][0] - 0.05)
    assert on_pane.sum() > 20 and not observed[on_pane].any()
    doc = calib.load_params(out)
    assert doc["calibration"]["reference"]["source"] == "camera"
    assert doc["calibration"]["readings"]["camera_observed"] == n_cam
    # what the camera reference recovers: the identified sensors' median opening angle within
    # 3 deg of the truth (the camera's wall cells lie up to a cell in front of the wall, so the
    # fit absorbs part of that in the bias and scale) and their median range noise within 15 %
    fits = doc["fits"]["range_model"]
    ident = [s for s in fits.values() if not s["identification"]["fov"]]
    assert len(ident) >= 5
    fov = np.median([s["params"]["fov"]["value"][0] for s in ident])
    sigma = np.median([s["params"]["sigma"]["value"][0] for s in ident])
    assert abs(math.degrees(fov - TRUE_FOV)) < 3.0, math.degrees(fov)
    assert abs(sigma - TRUE_SIGMA) < 0.15 * TRUE_SIGMA, sigma
