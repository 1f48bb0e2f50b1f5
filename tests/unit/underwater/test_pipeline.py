"""The terrain pipeline's grid options (issue 15 item 11): the ``auto`` cell size, the grid-too-large
advice, the course over ground for the straight-segment filter; none builds a grid."""

import math

import numpy as np
import pytest

from jaxfusion.underwater import pipeline as T


def lawnmower(depth0, depth1, *, lines=12, per=80, width=24.0, height=22.0, seed=0):
    rng = np.random.default_rng(seed)
    x = np.concatenate([np.linspace(0, width, per)[:: 1 if i % 2 == 0 else -1] for i in range(lines)])
    y = np.repeat(np.linspace(0, height, lines), per)
    return x, y, depth0 + (depth1 - depth0) * x / width + rng.normal(0, 0.02, len(x))


def test_auto_resolution_follows_the_footprint_of_the_shallow_soundings():
    x, y, d = lawnmower(0.6, 1.8)
    r, why = T.auto_resolution(x, y, d, fov_deg=20.0)
    d10 = np.percentile(d, 10)
    r_foot = math.sqrt(2) * d10 * math.tan(math.radians(10))
    assert r == 0.15 and r <= r_foot < r + 0.05  # the round value at or below sqrt(2) d10 tan(fov/2)
    assert f"10th-percentile depth {d10:.2f} m" in why and "footprint" in why and "along-track step 0.30 m" in why
    # a wider cone lights more bottom: coarser cells
    assert T.auto_resolution(x, y, d, fov_deg=60.0)[0] > r
    # deep water: the footprint allows coarse cells
    assert T.auto_resolution(x, y, d + 20, fov_deg=20.0)[0] >= 2.5


def test_auto_resolution_never_finer_than_half_the_along_track_step_and_coarsened_to_fit():
    x, y, d = lawnmower(0.6, 1.8, per=8)  # 3.4 m between soundings
    r, why = T.auto_resolution(x, y, d)
    assert r == 1.5 and "along-track step 3.43 m" in why
    x, y, d = lawnmower(0.6, 1.8)
    r, why = T.auto_resolution(x, y, d, max_cells=20_000)
    assert r > 0.15 and "0.15 m would exceed max_cells 20000" in why
    D, H, W, *_ = T._grid_shape(x, y, d, r, 20.0, 0.0, 3.0)
    assert D * H * W <= 20_000


def test_a_grid_too_large_says_which_way_to_change_each_setting():
    x, y, d = lawnmower(0.6, 1.8)
    with pytest.raises(T.GridTooLargeError) as e:
        T.soundings_terrain(x, y, d, resolution=0.1, max_cells=1_000_000)
    err = e.value
    assert isinstance(err, ValueError) and err.cells > 1_000_000 and err.coarser_m > 0.1
    msg = str(err)
    assert f"the grid would hold {err.cells} cells" in msg and "over the limit of 1000000" in msg
    assert f"coarser cells (resolution={err.coarser_m:g} m or more)" in msg
    assert f"a smaller window (window_m={err.window_m:g} m or less)" in msg
    assert f"a larger limit (max_cells={err.cells} or more)" in msg
    # each suggestion fits
    D, H, W, *_ = T._grid_shape(x, y, d, err.coarser_m, 20.0, 0.0, 3.0)
    assert D * H * W <= 1_000_000
    D, H, W, *_ = T._grid_shape(x, y, d, 0.1, 20.0, 0.0, 3.0, extent=(err.window_m, err.window_m))
    assert D * H * W <= 1_000_000
    cli = err.advice(resolution="--resolution ", window="--window ", max_cells="--max-cells ", unit="")
    assert f"coarser cells (--resolution {err.coarser_m:g} or more)" in cli and "--window" in cli


@pytest.mark.parametrize("kw, match", [
    ({"fov_deg": 0}, "fov_deg must be > 0"), ({"fov_deg": 180}, r"fov_deg must be a full cone angle in \(0, 180\)"),
    ({"max_cells": 0}, "max_cells must be a positive integer"),
    ({"resolution": "fine"}, "resolution must be a cell size in metres or 'auto', got 'fine'"),
])
def test_soundings_terrain_refuses_bad_grid_options(kw, match):
    with pytest.raises(ValueError, match=match):
        T.soundings_terrain([0.0, 1.0], [0.0, 0.0], [2.0, 2.0], **kw)


def test_course_over_ground_sees_a_turn_and_ignores_jitter_at_a_standstill():
    rng = np.random.default_rng(3)
    s = np.arange(0, 60.0, 0.5)  # 0.5 m a second: east 30 m, then a 90 deg turn to the north
    x = np.where(s < 30, s, 30.0) + rng.normal(0, 0.3, len(s))
    y = np.where(s < 30, 0.0, s - 30) + rng.normal(0, 0.3, len(s))
    h = T.course_over_ground(x, y)
    assert abs(h[10]) < 0.3 and abs(h[-10] - math.pi / 2) < 0.3
    keep = T.straight_segments(h, s * 2.0, window_s=8.0)
    assert keep[:30].all() and keep[-30:].all() and not keep[55:65].all()
    still = T.course_over_ground(rng.normal(0, 0.5, 100), rng.normal(0, 0.5, 100))
    assert np.all(still == 0.0) or np.ptp(still) < 1e-12
    with pytest.raises(ValueError, match="x and y must be 1D of the same shape"):
        T.course_over_ground(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="min_step_m must be > 0"):
        T.course_over_ground(np.zeros(3), np.zeros(3), min_step_m=0)
