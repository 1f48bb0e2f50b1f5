"""The hydrographers' gridding baselines (per-cell mean and median, a CUBE-style estimator) against
slow per-cell loops and hand-made surveys."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfusion.reference.gridding import cube_grid, mean_grid, median_grid


def _loop(points, cell_m, shape, reduce):
    H, W = shape
    out = np.full(shape, np.nan)
    cells = {}
    for x, y, z in points:
        i, j = int(np.floor(y / cell_m)), int(np.floor(x / cell_m))
        if 0 <= i < H and 0 <= j < W:
            cells.setdefault((i, j), []).append(-z)
    for (i, j), v in cells.items():
        out[i, j] = reduce(v)
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 300))
def test_mean_and_median_grids_equal_a_per_cell_loop(seed, n):
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(-1, 6, n), rng.uniform(-1, 5, n), -rng.uniform(1, 10, n)], 1)
    for f, red in ((mean_grid, np.mean), (median_grid, np.median)):
        np.testing.assert_allclose(f(pts, cell_m=0.7, shape=(7, 8)), _loop(pts, 0.7, (7, 8), red), rtol=1e-12)


def test_grids_skip_non_finite_soundings_and_leave_empty_cells_nan():
    pts = np.array([[0.5, 0.5, -2.0], [0.5, 0.5, np.nan], [np.inf, 0.5, -9.0], [1.5, 0.5, -4.0]])
    np.testing.assert_array_equal(median_grid(pts, cell_m=1.0, shape=(2, 2)), [[2.0, 4.0], [np.nan, np.nan]])


def test_cube_keeps_the_bed_where_a_third_of_the_soundings_are_spurious_returns_below_it():
    rng = np.random.default_rng(1)
    n = 600
    x, y = rng.uniform(0, 4, n), rng.uniform(0, 4, n)
    d = 5.0 + rng.normal(0, 0.05, n)
    spur = rng.random(n) < 0.33
    d[spur] += rng.uniform(1.5, 3.0, spur.sum())
    pts = np.stack([x, y, -d], 1)
    c = cube_grid(pts, cell_m=1.0, shape=(4, 4), sigma_h_m=0.2)
    assert np.all(np.abs(c.depth - 5.0) < 0.1), c.depth
    assert np.all(c.n_hypotheses >= 2)  # the spurious returns formed hypotheses of their own
    assert np.all(np.abs(mean_grid(pts, cell_m=1.0, shape=(4, 4)) - 5.0) > 0.3)  # the mean is pulled down


def test_cube_of_one_sounding_is_that_depth_with_its_propagated_uncertainty():
    c = cube_grid(np.array([[0.5, 0.5, -3.0]]), cell_m=1.0, shape=(1, 1), sigma_v=0.1, sigma_h_m=0.0,
                  capture_m=1.0)
    assert c.depth[0, 0] == 3.0 and c.n_samples[0, 0] == 1 and c.n_dropped == 0
    assert c.uncertainty[0, 0] == pytest.approx(0.1)  # at the node itself: no growth


def test_cube_reaches_nodes_within_the_capture_radius_only():
    c = cube_grid(np.array([[2.5, 2.5, -3.0]]), cell_m=1.0, shape=(5, 5), sigma_h_m=0.0, capture_m=1.0)
    reached = np.isfinite(c.depth)
    assert reached.sum() == 5 and reached[2, 2] and reached[1, 2] and reached[2, 3] and not reached[1, 1]


def test_cube_with_equal_soundings_averages_them_as_a_kalman_filter():
    pts = np.array([[0.5, 0.5, -2.0], [0.5, 0.5, -2.2]])
    c = cube_grid(pts, cell_m=1.0, shape=(1, 1), sigma_v=0.2, sigma_h_m=0.0, capture_m=1.0)
    assert c.depth[0, 0] == pytest.approx(2.1) and c.n_samples[0, 0] == 2
    assert c.uncertainty[0, 0] == pytest.approx(0.2 / np.sqrt(2))


@pytest.mark.parametrize("kw, match", [
    (dict(points=np.zeros((3, 2))), r"points must have shape \(K, 3\)"),
    (dict(cell_m=0.0), "cell_m"),
    (dict(sigma_h_m=-1.0), "sigma_h_m must be finite and >= 0"),
    (dict(gate=0.0), "gate"),
    (dict(max_hypotheses=0), "max_hypotheses must be >= 1"),
    (dict(sigma_v=-0.1), "sigma_v must be finite and > 0"),
    (dict(order=np.zeros(5)), r"order must have shape \(1,\)"),
])
def test_cube_rejects_bad_settings_naming_them(kw, match):
    args = dict(points=np.array([[0.5, 0.5, -3.0]]), cell_m=1.0, shape=(2, 2))
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        cube_grid(args.pop("points"), **args)
