"""Tests for the Nav2-exact range layer (``jaxfusion.indoor.nav2``) against Nav2's own range-layer tests
(``nav2_costmap_2d/test/integration/range_tests.cpp``) and the plain-Python port."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.core.grid import Grid, make_grid
from jaxfusion.indoor.nav2 import Nav2RangeParams, _tanh_glibc, nav2_range_costmap
from jaxfusion.reference import nav2_numpy as R

FOV_10_DEG = 0.174533  # as in range_tests.cpp


def nav2_test_grid():
    """``layers.resizeMap(10, 10, 1, 0, 0)``: 10 x 10 cells of 1 m at the origin."""
    return make_grid((0.0, 0.0), 1.0, (10, 10))


def nav2_test_params():
    """``range.clear_on_max_reading: true``, ``phi: 1.2``, ``LayeredCostmap(.., false, false)``."""
    return Nav2RangeParams(phi=1.2, clear_on_max_reading=True, track_unknown_space=False)


def poses_at(xy):
    return np.array([[x, y, 0.0] for x, y in xy])


def cost(costmap, mx, my):
    """``Costmap2D::getCost(mx, my)`` on an array indexed ``[iy, ix]``."""
    return int(costmap[my, mx])


# ---------------------------------------------------------------- Nav2's range_tests.cpp


def test_nav2_clearing_at_max_range():
    """testClearingAtMaxRange: a 2 m reading marks (4, 5); a 7 m (= max) reading clears it."""
    grid, params = nav2_test_grid(), nav2_test_params()
    master, prob = nav2_range_costmap(poses_at([(2, 5)]), [2.0], 1.0, 7.0, FOV_10_DEG, grid, params)
    assert cost(master, 4, 5) == 254
    assert cost(prob, 4, 5) == 233
    master, prob = nav2_range_costmap(poses_at([(2, 5), (2, 5)]), [2.0, 7.0], 1.0, 7.0,
                                      FOV_10_DEG, grid, params)
    assert cost(master, 4, 5) == 0
    assert cost(prob, 4, 5) == 0


def test_nav2_probabilistic_model_forward():
    """testProbabilisticModelForward: 3 m readings from x = 2, 4, 6 mark 5, 7, 9 and free 6, 8."""
    poses = poses_at([(2, 5), (4, 5), (6, 5)])
    master, _ = nav2_range_costmap(poses, [3.0] * 3, 1.0, 10.0, FOV_10_DEG, nav2_test_grid(),
                                   nav2_test_params())
    assert [cost(master, x, 5) for x in (5, 6, 7, 8, 9)] == [254, 0, 254, 0, 254]


def test_nav2_probabilistic_model_downward():
    """testProbabilisticModelDownward: 1 m readings from y = 3, 5, 7 mark rows 3, 5, 7 at x = 3."""
    poses = poses_at([(2, 3), (2, 5), (2, 7)])
    master, _ = nav2_range_costmap(poses, [1.0] * 3, 1.0, 10.0, FOV_10_DEG, nav2_test_grid(),
                                   nav2_test_params())
    assert [cost(master, 3, y) for y in (3, 4, 5, 6, 7)] == [254, 0, 254, 0, 254]


def test_nav2_cases_match_reference_including_unknown_space():
    """The three Nav2 setups give the reference's maps, with and without tracking unknown space."""
    setups = [([(2, 5), (2, 5)], [2.0, 7.0], 7.0), ([(2, 5), (4, 5), (6, 5)], [3.0] * 3, 10.0),
              ([(2, 3), (2, 5), (2, 7)], [1.0] * 3, 10.0)]
    for track in (False, True):
        params = Nav2RangeParams(clear_on_max_reading=True, track_unknown_space=track)
        for xy, ranges, max_range in setups:
            got = nav2_range_costmap(poses_at(xy), ranges, 1.0, max_range, FOV_10_DEG,
                                     nav2_test_grid(), params)
            want = R.nav2_range_costmap_reference(
                poses_at(xy), ranges, [1.0] * len(xy), [max_range] * len(xy),
                [FOV_10_DEG] * len(xy), (0.0, 0.0), 1.0, (10, 10), clear_on_max_reading=True,
                track_unknown_space=track)
            np.testing.assert_array_equal(np.asarray(got[0]), want[0])
            np.testing.assert_array_equal(np.asarray(got[1]), want[1])
    # with unknown space tracked, the marks stay and untouched cells stay unknown
    params = Nav2RangeParams(clear_on_max_reading=True, track_unknown_space=True)
    master, _ = nav2_range_costmap(poses_at([(2, 3), (2, 5), (2, 7)]), [1.0] * 3, 1.0, 10.0,
                                   FOV_10_DEG, nav2_test_grid(), params)
    assert [cost(master, 3, y) for y in (3, 5, 7)] == [254, 254, 254]
    assert cost(master, 9, 0) == 255


# ---------------------------------------------------------------- layer semantics


def test_dropped_readings_leave_maps_untouched():
    """Out-of-[min, max] variable readings, finite fixed readings and +inf without clearing."""
    grid = nav2_test_grid()
    poses = poses_at([(2, 5)] * 4)
    master, prob = nav2_range_costmap(poses, [0.5, 11.0, 3.0, np.inf], [1.0, 1.0, 2.0, 2.0],
                                      [10.0, 10.0, 2.0, 2.0], FOV_10_DEG, grid,
                                      Nav2RangeParams(clear_on_max_reading=False))
    assert np.all(np.asarray(prob) == 127)
    assert np.all(np.asarray(master) == 255)


def test_fixed_ranger_marks_at_min_range_on_minus_inf():
    """A fixed ranger's ``-inf`` marks the cell at ``min_range``; ``+inf`` clears with the flag."""
    grid, params = nav2_test_grid(), nav2_test_params()
    master, prob = nav2_range_costmap(poses_at([(2, 5)]), [-np.inf], 2.0, 2.0, FOV_10_DEG, grid,
                                      params)
    assert cost(prob, 4, 5) == 233 and cost(master, 4, 5) == 254
    _, prob = nav2_range_costmap(poses_at([(2, 5), (2, 5)]), [-np.inf, np.inf], 2.0, 2.0,
                                 FOV_10_DEG, grid, params)
    assert cost(prob, 4, 5) == 0


def test_glibc_tanh_is_bit_exact_with_reference_and_close_to_libm():
    """The written-out glibc tanh equals the reference bit for bit and libm within 3 ulp."""
    rng = np.random.default_rng(7)
    xs = np.concatenate([rng.uniform(-2, 2, 3000), rng.uniform(-45, 45, 3000),
                         rng.uniform(17, 23, 3000), rng.uniform(-1e-3, 1e-3, 500),
                         np.array([0.0, -0.0, 1e-300, -1e-17, 22.0, 1.0, -1.0, 0.5])])
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(_tanh_glibc)(jnp.asarray(xs), jnp.asarray(0, jnp.int64)))
    want = np.array([R.tanh(float(v)) for v in xs])
    np.testing.assert_array_equal(got, want)
    libm = np.array([math.tanh(float(v)) for v in xs])
    assert np.max(np.abs(want - libm) / np.spacing(np.abs(libm) + 1e-300)) <= 3


def _random_case(seed):
    rng = np.random.default_rng(seed)
    res = float(rng.choice([0.05, 0.1, 0.25, 1.0]))
    h, w = int(rng.integers(5, 40)), int(rng.integers(5, 40))
    origin = ((float(np.float32(rng.uniform(-3, 3))), float(np.float32(rng.uniform(-3, 3))))
              if seed % 2 else (0.0, 0.0))
    n = int(rng.integers(3, 25))
    extent = np.array([w * res, h * res])
    xy = np.array(origin) + rng.uniform(-0.2, 1.2, (n, 2)) * extent  # some outside the grid
    snap = rng.random(n) < 0.3  # some exactly on cell corners
    xy[snap] = np.array(origin) + np.round((xy[snap] - np.array(origin)) / res) * res
    yaw = rng.uniform(-math.pi, math.pi, n)
    axis = rng.random(n) < 0.3  # some along the grid axes
    yaw[axis] = rng.integers(-2, 3, int(axis.sum())) * (math.pi / 2)
    min_range = np.full(n, 0.02 * rng.uniform(0.5, 2))
    max_range = np.full(n, float(rng.uniform(0.5, 4)) * max(res * 4, 1.0))
    ranges = rng.uniform(min_range * 0.5, max_range * 1.1)  # some out of range
    at_max = rng.random(n) < 0.15
    ranges[at_max] = max_range[at_max]
    fixed = rng.random(n) < 0.15
    min_range[fixed] = max_range[fixed]
    ranges[fixed] = np.where(rng.random(int(fixed.sum())) < 0.5, np.inf, -np.inf)
    ranges[fixed & (rng.random(n) < 0.2)] = 1.0
    fov = rng.uniform(0.05, 3.0, n)
    params = dict(phi=float(rng.choice([1.2, 0.5, 3.0])),
                  inflate_cone=float(rng.choice([1.0, 0.0, 0.3, 0.8])),
                  clear_threshold=float(rng.choice([0.2, 0.45])),
                  mark_threshold=float(rng.choice([0.8, 0.55])),
                  clear_on_max_reading=bool(rng.random() < 0.5),
                  track_unknown_space=bool(rng.random() < 0.5))
    return np.column_stack([xy, yaw]), ranges, min_range, max_range, fov, origin, res, (h, w), params


@pytest.mark.parametrize("seed", range(10))
def test_kernel_equals_reference_cell_for_cell(seed):
    """Random readings (max readings, fixed rangers, grid edges, cones off the grid, triangle
    test): master and probability maps equal the plain-Python port exactly."""
    poses, ranges, rmin, rmax, fov, origin, res, shape, params = _random_case(seed)
    grid = make_grid(origin, res, shape)
    master, prob = nav2_range_costmap(poses, ranges, rmin, rmax, fov, grid,
                                      Nav2RangeParams(**params))
    want_master, want_prob = R.nav2_range_costmap_reference(poses, ranges, rmin, rmax, fov,
                                                            origin, res, shape, **params)
    np.testing.assert_array_equal(np.asarray(prob), want_prob)
    np.testing.assert_array_equal(np.asarray(master), want_master)
    assert master.dtype == jnp.uint8 and master.shape == shape


def test_benchmark_geometry_runs_across_many_blocks_match_reference():
    """Readings as in bench_update (35 deg, up to 3 m at 0.03 m): long rows' runs cut into many
    segments and blocks, overlapping cones, one reading reaching off the grid and one clearing at
    max range, cell for cell as the plain-Python port."""
    poses = np.array([[0.4, 1.0, 0.2], [0.6, 1.1, 0.0], [1.2, 0.3, 1.4], [2.0, 2.0, 2.6],
                      [0.9, 1.2, -0.7]])
    ranges = [2.9, 2.4, 1.7, 3.0, 0.6]
    args = (poses, ranges, [0.02] * 5, [3.0] * 5, [math.radians(35)] * 5)
    params = dict(clear_on_max_reading=True)
    got = nav2_range_costmap(*args, make_grid((0.0, 0.0), 0.03, (80, 90)),
                             Nav2RangeParams(**params))
    want = R.nav2_range_costmap_reference(*args, (0.0, 0.0), 0.03, (80, 90), **params)
    np.testing.assert_array_equal(np.asarray(got[1]), want[1])
    np.testing.assert_array_equal(np.asarray(got[0]), want[0])
    assert np.count_nonzero(want[1] != 127) > 2000  # the cones updated a good part of the map


def test_long_ranges_where_tanh_saturates_match_reference():
    """Ranges of 12-20 m (``tanh`` near 1, where float rounding decides the cost) stay exact."""
    rng = np.random.default_rng(99)
    n = 6
    poses = np.column_stack([rng.uniform(0, 2, n), rng.uniform(8, 12, n), rng.uniform(-0.3, 0.3, n)])
    ranges = rng.uniform(12, 20, n)
    args = (poses, ranges, np.full(n, 0.1), np.full(n, 20.0), np.full(n, 0.5))
    master, prob = nav2_range_costmap(*args, make_grid((0.0, 0.0), 0.5, (40, 48)))
    want_master, want_prob = R.nav2_range_costmap_reference(*args, (0.0, 0.0), 0.5, (40, 48))
    np.testing.assert_array_equal(np.asarray(prob), want_prob)
    np.testing.assert_array_equal(np.asarray(master), want_master)


def test_float64_origin_override_matches_reference():
    """An origin that float32 cannot hold is honoured through ``origin=``."""
    origin = (-10.3, 0.7)
    poses = np.array([[-9.0, 1.9, 0.4], [-8.1, 2.3, -2.0]])
    args = (poses, [1.5, 0.9], 0.05, 3.0, 0.4)
    grid = make_grid(origin, 0.1, (30, 30))
    got = nav2_range_costmap(*args, grid, origin=origin)
    want = R.nav2_range_costmap_reference(*args[:1], [1.5, 0.9], [0.05] * 2, [3.0] * 2, [0.4] * 2,
                                          origin, 0.1, (30, 30))
    np.testing.assert_array_equal(np.asarray(got[1]), want[1])
    np.testing.assert_array_equal(np.asarray(got[0]), want[0])


# ---------------------------------------------------------------- errors at the boundary


def _ok_args():
    return dict(poses=np.array([[1.0, 1.0, 0.0]]), ranges=[1.0], min_range=0.1, max_range=3.0,
                field_of_view=0.3, grid=nav2_test_grid())


@pytest.mark.parametrize("change, match", [
    (dict(max_range=0.05), r"max_range must be >= min_range"),
    (dict(field_of_view=0.0), r"field_of_view must lie in \(0, pi\)"),
    (dict(field_of_view=math.pi), r"field_of_view must lie in \(0, pi\)"),
    (dict(field_of_view=-0.2), r"field_of_view must lie in \(0, pi\)"),
    (dict(ranges=[float("nan")]), r"ranges must not be NaN"),
    (dict(min_range=float("inf")), r"min_range must be finite"),
    (dict(poses=np.array([[1.0, np.inf, 0.0]])), r"poses must be finite"),
    (dict(poses=np.array([1.0, 1.0, 0.0])), r"poses must have shape"),
    (dict(ranges=[1.0, 2.0]), r"ranges must be a scalar or have shape \(1,\)"),
    (dict(grid=Grid(origin=jnp.zeros(2), resolution=0.0, shape=(10, 10))),
     r"resolution must be > 0"),
    (dict(grid=Grid(origin=jnp.zeros(2), resolution=-0.1, shape=(10, 10))),
     r"resolution must be > 0"),
    (dict(grid=make_grid((0.0, 0.0, 0.0), 1.0, (2, 10, 10))), r"grid must be a 2D Grid"),
])
def test_bad_arguments_raise_naming_them(change, match):
    args = {**_ok_args(), **change}
    with pytest.raises(ValueError, match=match):
        nav2_range_costmap(**args)


def test_bad_origin_and_params_type_raise():
    with pytest.raises(ValueError, match=r"origin must have shape \(2,\)"):
        nav2_range_costmap(**_ok_args(), origin=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"params must be a Nav2RangeParams"):
        nav2_range_costmap(**_ok_args(), params={"phi": 1.2})


def test_resolution_error_from_make_grid():
    with pytest.raises(ValueError, match=r"resolution must be > 0"):
        make_grid((0.0, 0.0), -1.0, (10, 10))


@pytest.mark.parametrize("kwargs, match", [
    (dict(clear_threshold=0.0), r"clear_threshold must be a probability in \(0, 1\), got 0.0"),
    (dict(clear_threshold=1.2), r"clear_threshold must be a probability in \(0, 1\)"),
    (dict(mark_threshold=1.0), r"mark_threshold must be a probability in \(0, 1\), got 1.0"),
    (dict(mark_threshold=-0.5), r"mark_threshold must be a probability in \(0, 1\)"),
    (dict(clear_threshold=0.6, mark_threshold=0.6), r"clear_threshold must be < mark_threshold"),
    (dict(clear_threshold=0.7, mark_threshold=0.6), r"clear_threshold must be < mark_threshold"),
    (dict(phi=float("nan")), r"phi must be a finite number"),
    (dict(inflate_cone=float("inf")), r"inflate_cone must be a finite number"),
    (dict(input_sensor_type="SONAR"), r"input_sensor_type must be one of"),
])
def test_bad_params_raise_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Nav2RangeParams(**kwargs)


def test_sensor_one_half_leaves_every_probability_cost_as_it_is():
    """The batched kernel skips cells whose sensor value is exactly 0.5: the Bayes update keeps
    every cost 0..254 there (255 never occurs in the probability map)."""
    from jaxfusion.indoor.nav2 import _bayes

    with jax.enable_x64(True):
        costs = jnp.arange(255, dtype=jnp.uint8)
        fences = jnp.zeros((255,), jnp.int64)
        got = _bayes(jnp.full((255,), 0.5), costs, fences[0], fences)
    np.testing.assert_array_equal(np.asarray(got), np.arange(255))
