"""The simulated lake survey's error sources (heave, roll, GNSS, sound speed) and its crossing
lines: each off by default, each with the size it is documented to have."""

import math

import numpy as np
import pytest

from jaxfusion.sim import lake as L
from jaxfusion.underwater.scan import MechanicalScan

LAKE = L.make_lake(0, 16, 16)


def test_without_errors_the_route_carries_no_motion_and_numbers_its_lines():
    r = L.lawnmower(LAKE, spacing_m=3.0)
    assert r.heave_m is None and r.roll_rad is None
    assert set(np.unique(r.line)) == {-1, 0, 1, 2, 3, 4}  # lines at y = 2, 5, 8, 11, 14
    assert np.array_equal(r.line >= 0, r.straight)


def test_crossing_lines_run_along_y_after_the_lines_along_x():
    r = L.lawnmower(LAKE, spacing_m=3.0, crossing=True)
    first = r.line[(r.line >= 0)].min()
    n1 = int(L.lawnmower(LAKE, spacing_m=3.0).line.max()) + 1
    along_x = (r.line >= first) & (r.line < n1)
    along_y = r.line >= n1
    assert along_x.any() and along_y.any()
    np.testing.assert_allclose(np.abs(np.cos(r.heading[along_x])), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sin(r.heading[along_y])), 1.0, atol=1e-9)
    assert np.all(np.diff(r.t) > 0)
    assert np.all(np.diff(np.nonzero(along_y)[0][[0, -1]]) > 0) and np.nonzero(along_y)[0][0] > np.nonzero(along_x)[0][-1]


def test_realistic_errors_have_their_documented_sizes():
    e = L.SurveyErrors.realistic()
    r = L.lawnmower(L.make_lake(0, 30, 30), spacing_m=3.0, errors=e, seed=2)
    assert 0.09 < np.max(np.abs(r.heave_m)) <= 0.1
    assert math.radians(2.7) < np.max(np.abs(r.roll_rad)) <= math.radians(3.0) + 1e-12
    err = np.hypot(r.x_gps - r.x, r.y_gps - r.y)
    assert 0.5 < np.sqrt(np.mean(err**2)) / math.sqrt(2) < 2.0  # per axis, about 1 m


def test_sound_speed_error_scales_every_reported_range():
    r = L.lawnmower(LAKE, spacing_m=3.0)
    scan = MechanicalScan()
    a = L.simulate_pings(LAKE, r, scan, seed=1)
    b = L.simulate_pings(LAKE, r, scan, seed=1, sound_speed_error=0.02)
    ok = np.isfinite(a.range_m) & np.isfinite(b.range_m)
    np.testing.assert_allclose(b.range_m[ok], a.range_m[ok] * 1.02, rtol=1e-12)
    assert b.spacing_m == pytest.approx(a.spacing_m * 1.02)


def test_heave_and_roll_move_the_true_echoes_but_not_the_beams_the_mapper_sees():
    e = L.SurveyErrors(heave_m=0.2, roll_deg=5.0)
    r0 = L.lawnmower(LAKE, spacing_m=3.0, seed=1)
    r1 = L.lawnmower(LAKE, spacing_m=3.0, seed=1, errors=e)
    scan = MechanicalScan()
    a, b = L.simulate_pings(LAKE, r0, scan, seed=1), L.simulate_pings(LAKE, r1, scan, seed=1)
    for f in ("bx", "by", "bz", "yaw", "pitch"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    ok = np.isfinite(a.true_range_m) & np.isfinite(b.true_range_m)
    assert np.median(np.abs(a.true_range_m[ok] - b.true_range_m[ok])) > 0.02


@pytest.mark.parametrize("kw, match", [(dict(heave_m=-0.1), "heave_m must be finite and >= 0"),
                                       (dict(gnss_tau_s=0.0), "gnss_tau_s must be finite and > 0"),
                                       (dict(sound_speed=0.5), "sound_speed must be a fraction")])
def test_survey_errors_reject_bad_sizes(kw, match):
    with pytest.raises(ValueError, match=match):
        L.SurveyErrors(**kw)
