"""Tests of the voxel layer and the camera layer (jaxfusion.indoor.voxel_layer) against the NumPy reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION, VOXEL_FREE, VOXEL_MARKED, VOXEL_UNKNOWN
from jaxfusion.core.grid import make_grid
from jaxfusion.frames import as_pose_matrix
from jaxfusion.indoor import voxel_layer as C
from jaxfusion.reference import camera_numpy as R
from jaxfusion.reference.camera_numpy import random_cloud as _cloud

GRID = make_grid((-0.6, -0.6), 0.05, (24, 28))  # H=24, W=28
PARAMS = C.voxel_layer_params(z_voxels=6, z_resolution=0.1, origin_z=0.0, min_obstacle_height=0.05,
                              max_obstacle_height=0.5, obstacle_range=1.2, raytrace_range=1.5)


def _pose(seed):
    rng = np.random.default_rng(seed)
    return np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.5),
                     rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3)], np.float32)


def _random_voxels(seed, params=PARAMS, grid=GRID):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 3, (params.z_voxels,) + grid.shape).astype(np.uint8)


# ------------------------------------------------------------------------------ ray tracing


def test_bresenham_matches_voxel_grid_loop_on_random_rays():
    rng = np.random.default_rng(9)
    n = 400
    start = rng.uniform(0, [28, 24, 6]).astype(np.float32)
    ends = rng.uniform(0, [28, 24, 6], (n, 3)).astype(np.float32)
    max_len = 12
    n_visits = 14
    (ix, iy, iz), visit = jax.jit(C.bresenham_cells, static_argnums=(2, 3, 4))(
        jnp.asarray(start), jnp.asarray(ends), max_len, n_visits, 28)
    for i in range(n):
        ref = R.bresenham_ref(*start, *ends[i], max_len)
        v = np.asarray(visit[i])
        got = list(zip(np.asarray(ix[i])[v], np.asarray(iy[i])[v], np.asarray(iz[i])[v]))
        assert got == ref, i


def test_bresenham_integer_path_equals_float_path():
    rng = np.random.default_rng(10)
    start = rng.uniform(0, 50, 3).astype(np.float32)
    ends = rng.uniform(0, 50, (300, 3)).astype(np.float32)
    fast = C.bresenham_cells(jnp.asarray(start), jnp.asarray(ends), 60, 52, 50)
    slow = C.bresenham_cells(jnp.asarray(start), jnp.asarray(ends), 60, 52, 10**7)
    for a, b in zip(fast[0], slow[0]):
        np.testing.assert_array_equal(np.asarray(a)[np.asarray(fast[1])], np.asarray(b)[np.asarray(slow[1])])


def test_clearing_kernel_on_its_integer_and_two_scatter_paths_visits_the_cells_of_the_voxel_grid_loop():
    # the integer index path and the two-scatter choice of one ray per end cell (large grids take
    # them; the update tests above cover the float32 path with one scatter), against the union of
    # voxel_grid's loop over the rays; many rays share end cells, some are cut by the range, some
    # are no ray (steps -1)
    rng = np.random.default_rng(23)
    shape, n, max_len, n_visits = (6, 24, 28), 300, 12, 14  # n_visits: max_ray_visits at 12 cells
    start = np.array([13.4, 11.7, 2.2], np.float32)
    cells = rng.integers(0, [28, 24, 6], (40, 3))
    ends = (cells[rng.integers(0, 40, n)] + rng.uniform(0, 1, (n, 3))).astype(np.float32)
    i0, ad, sg, steps = C.bresenham_setup(jnp.asarray(start), jnp.asarray(ends), max_len)
    no_ray = rng.random(n) < 0.1
    steps = jnp.where(jnp.asarray(no_ray), -1, steps)
    f = jax.jit(lambda st: C._clear_scatter(jnp.zeros((6 * 24 * 28 + 1,), jnp.uint8), i0, ad, sg, st, shape, n_visits,
                                            float_path=False, one_scatter=False))
    hit = np.asarray(f(steps))[:-1].reshape(shape)
    want = np.zeros(shape, np.uint8)
    for i in np.flatnonzero(~no_ray):
        for x, y, z in R.bresenham_ref(*start, *ends[i], max_len):
            want[z, y, x] = 1
    np.testing.assert_array_equal(hit, want)
    assert want.sum() > 100


def _assert_update_matches(seed, params=PARAMS, nan_frac=0.0):
    pts, mask = _cloud(seed, nan_frac=nan_frac)
    pose = _pose(seed)
    vox = _random_voxels(seed, params)
    new, counts = C.update(jnp.asarray(vox), GRID, pts, mask, pose, params)
    ref, rc = R.update_ref(vox, np.asarray(GRID.origin), GRID.resolution, pts, mask,
                           np.asarray(as_pose_matrix(pose)), params)
    np.testing.assert_array_equal(np.asarray(new), ref)
    assert {k: int(getattr(counts, k)) for k in rc} == rc
    return counts


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_update_clears_and_marks_cell_for_cell_like_reference(seed):
    counts = _assert_update_matches(seed)
    assert int(counts.n_clearing) > 50 and int(counts.n_marking) > 10


def test_update_clearing_with_all_heights_matches_reference():
    params = C.voxel_layer_params(z_voxels=6, z_resolution=0.1, min_obstacle_height=0.05,
                                  max_obstacle_height=0.5, obstacle_range=1.2, raytrace_range=0.8,
                                  clear_all_heights=True)
    _assert_update_matches(14, params)


@pytest.mark.slow  # about 5 s on 2 cores: out of the fast subset
def test_rays_sharing_end_cells_clear_like_reference_also_when_cut_by_raytrace_range():
    # 800 points crowded into a few end cells, at ranges either side of the 0.5 m raytrace
    # range: rays to one cell differ only in their step count, and only the longest is traced
    rng = np.random.default_rng(21)
    n = 800
    r = np.concatenate([rng.uniform(0.3, 0.5, n // 2), rng.uniform(0.5, 1.6, n - n // 2)])
    az = rng.choice(np.linspace(-0.4, 0.4, 5), n) + rng.uniform(-0.01, 0.01, n)
    el = rng.uniform(-0.1, 0.1, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1).astype(np.float32)
    mask = rng.random(n) < 0.95
    params = C.voxel_layer_params(z_voxels=6, z_resolution=0.1, min_obstacle_height=0.05,
                                  max_obstacle_height=0.5, obstacle_range=1.2, raytrace_range=0.5)
    pose = np.array([-0.3, 0.0, 0.25, 0.2, 0.0], np.float32)
    vox = _random_voxels(22, params)
    new, counts = C.update(jnp.asarray(vox), GRID, pts, mask, pose, params)
    ref, rc = R.update_ref(vox, np.asarray(GRID.origin), GRID.resolution, pts, mask,
                           np.asarray(as_pose_matrix(pose)), params)
    np.testing.assert_array_equal(np.asarray(new), ref)
    assert int(counts.n_clearing) == rc["n_clearing"] > 500
    assert int(np.sum((np.asarray(vox) != VOXEL_FREE) & (ref == VOXEL_FREE))) > 20  # it did clear


def test_update_under_jit_and_vmap_matches_reference():
    seeds = (15, 16, 17)
    clouds = [_cloud(s) for s in seeds]
    vox = jnp.stack([_random_voxels(s) for s in seeds])
    poses = jnp.stack([as_pose_matrix(_pose(s)) for s in seeds])
    f = jax.jit(jax.vmap(C.update_kernel, in_axes=(0, None, 0, 0, 0, None)), static_argnums=5)
    new, counts = f(vox, GRID, jnp.stack([c[0] for c in clouds]), jnp.stack([c[1] for c in clouds]),
                    poses, PARAMS)
    for b in range(len(seeds)):
        ref, rc = R.update_ref(np.asarray(vox[b]), np.asarray(GRID.origin), GRID.resolution,
                               clouds[b][0], clouds[b][1], np.asarray(poses[b]), PARAMS)
        np.testing.assert_array_equal(np.asarray(new[b]), ref)
        assert int(counts.n_clearing[b]) == rc["n_clearing"]


def test_marking_wins_over_clearing_within_one_frame():
    vox = C.init_voxels(GRID, PARAMS)
    # camera at (-0.5, 0.025, 0.25) looking along +x; the far point's ray passes the near one
    pose = [-0.5, 0.025, 0.25, 0.0, 0.0]
    cloud = np.array([[0.4, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32)
    new, counts = C.update(vox, GRID, cloud, np.ones(2, bool), pose, PARAMS)
    new = np.asarray(new)
    ix = int(math.floor((-0.1 + 0.6) / 0.05))
    iy = int(math.floor((0.025 + 0.6) / 0.05))
    assert new[2, iy, ix] == VOXEL_MARKED
    assert new[2, iy, ix - 2] == VOXEL_FREE and new[2, iy, ix + 2] == VOXEL_FREE
    assert int(counts.n_clearing) == 2
    # a clearing ray alone would have freed that voxel
    new2, _ = C.update(vox, GRID, cloud[1:], np.ones(1, bool), pose, PARAMS)
    assert np.asarray(new2)[2, iy, ix] == VOXEL_FREE


def test_blind_frame_leaves_layer_exactly_unchanged():
    vox = jnp.asarray(_random_voxels(18))
    pts, _ = _cloud(18)
    new, counts = C.update(vox, GRID, pts, np.zeros(len(pts), bool), _pose(18), PARAMS)
    np.testing.assert_array_equal(np.asarray(new), np.asarray(vox))
    nan_cloud = np.full_like(pts, np.nan)
    new, counts = C.update(vox, GRID, nan_cloud, np.ones(len(pts), bool), _pose(18), PARAMS)
    np.testing.assert_array_equal(np.asarray(new), np.asarray(vox))
    assert int(counts.n_valid) == 0 and int(counts.n_nonfinite) == len(pts)


def test_nonfinite_points_are_dropped_and_counted():
    pts, mask = _cloud(19)
    bad = np.arange(0, len(pts), 7)
    pts[bad, 1] = np.nan
    pts[bad[::2], 2] = np.inf
    vox = jnp.asarray(_random_voxels(19))
    new, counts = C.update(vox, GRID, pts, mask, _pose(19), PARAMS)
    assert int(counts.n_nonfinite) == int(mask[bad].sum())
    assert int(counts.n_valid) == int(mask.sum() - mask[bad].sum())
    clean = np.where(np.isfinite(pts).all(1, keepdims=True), pts, 0.0).astype(np.float32)
    new2, _ = C.update(vox, GRID, clean, mask & np.isfinite(pts).all(1), _pose(19), PARAMS)
    np.testing.assert_array_equal(np.asarray(new), np.asarray(new2))


def test_marking_respects_heights_and_obstacle_range_and_raytrace_range():
    vox = C.init_voxels(GRID, PARAMS)
    pose = [-0.55, 0.025, 0.25, 0.0, 0.0]
    cloud = np.array([[0.5, 0.0, 0.0],     # marks
                      [0.6, 0.0, 0.3],     # z = 0.55 > max_obstacle_height: ignored
                      [1.25, 0.2, 0.0]],   # beyond obstacle_range 1.2: clears but does not mark
                     np.float32)
    new, counts = C.update(vox, GRID, cloud, np.ones(3, bool), pose, PARAMS)
    assert int(counts.n_marking) == 1 and int(counts.n_clearing) == 2
    new = np.asarray(new)
    assert (new == VOXEL_MARKED).sum() == 1
    # raytrace_range 1.5 m -> 30 cells: nothing beyond 31 visited cells from the sensor column
    free_x = np.nonzero((new == VOXEL_FREE).any(axis=(0, 1)))[0]
    assert free_x.max() - 1 <= 31


def test_camera_layer_is_binary_with_costmap_codes():
    vox = _random_voxels(20)
    vox[:, 0, 0] = VOXEL_UNKNOWN  # never observed
    vox[:, 0, 1] = VOXEL_FREE
    vox[:, 0, 2] = VOXEL_FREE
    vox[3, 0, 2] = VOXEL_MARKED
    layer = np.asarray(C.camera_layer(jnp.asarray(vox), PARAMS))
    assert layer.dtype == np.uint8 and layer[0, 0] == NO_INFORMATION and layer[0, 1] == FREE_COST
    assert layer[0, 2] == LETHAL
    np.testing.assert_array_equal(layer, R.camera_layer_ref(vox))
    p2 = C.voxel_layer_params(z_voxels=6, mark_threshold=1, unknown_threshold=2)
    np.testing.assert_array_equal(np.asarray(C.camera_layer(jnp.asarray(vox), p2)),
                                  R.camera_layer_ref(vox, 1, 2))
    assert set(np.unique(layer)) <= {FREE_COST, LETHAL, NO_INFORMATION}


# ------------------------------------------------------------------------------ errors


def test_update_rejects_bad_arguments_naming_them():
    vox = C.init_voxels(GRID, PARAMS)
    pts, mask = _cloud(21, n=10)
    pose = _pose(21)
    with pytest.raises(ValueError, match="cloud must have shape"):
        C.update(vox, GRID, pts[:, :2], mask, pose, PARAMS)
    with pytest.raises(ValueError, match="mask must have shape"):
        C.update(vox, GRID, pts, mask[:5], pose, PARAMS)
    with pytest.raises(ValueError, match="mask must be a boolean"):
        C.update(vox, GRID, pts, mask.astype(np.int32), pose, PARAMS)
    with pytest.raises(ValueError, match="cloud must be a floating"):
        C.update(vox, GRID, pts.astype(bool), mask, pose, PARAMS)
    with pytest.raises(ValueError, match="pose must have shape"):
        C.update(vox, GRID, pts, mask, pose[:4], PARAMS)
    with pytest.raises(ValueError, match="pose must be finite"):
        C.update(vox, GRID, pts, mask, np.array([0, 0, np.nan, 0, 0], np.float32), PARAMS)
    with pytest.raises(ValueError, match="voxels must have shape"):
        C.update(vox[:3], GRID, pts, mask, pose, PARAMS)
    with pytest.raises(ValueError, match="voxels must be uint8"):
        C.update(vox.astype(jnp.int32), GRID, pts, mask, pose, PARAMS)
    with pytest.raises(ValueError, match="grid must be a 2D Grid"):
        C.update(vox, make_grid((0, 0, 0), 0.1, (2, 3, 4)), pts, mask, pose, PARAMS)
    with pytest.raises(ValueError, match="params must be VoxelLayerParams"):
        C.update(vox, GRID, pts, mask, pose, {"z_voxels": 6})
    with pytest.raises(ValueError, match="voxels must have shape"):
        C.camera_layer(vox[:2], PARAMS)
    with pytest.raises(ValueError, match="voxels must be uint8"):
        C.camera_layer(vox.astype(jnp.int8), PARAMS)
    with pytest.raises(ValueError, match="grid must be 2D"):
        C.init_voxels(make_grid((0, 0, 0), 0.1, (2, 3, 4)), PARAMS)


@pytest.mark.parametrize("kwargs, match", [
    (dict(z_voxels=0), "z_voxels must be a positive int"),
    (dict(z_voxels=2.5), "z_voxels must be a positive int"),
    (dict(z_resolution=-0.1), "z_resolution must be > 0"),
    (dict(origin_z=float("nan")), "origin_z must be finite"),
    (dict(min_obstacle_height="low"), "min_obstacle_height must be a finite number"),
    (dict(min_obstacle_height=1.0, max_obstacle_height=0.5), "min_obstacle_height must be <="),
    (dict(obstacle_range=0.0), "obstacle_range must be > 0"),
    (dict(raytrace_range=-1.0), "raytrace_range must be > 0"),
    (dict(mark_threshold=-1), "mark_threshold must be a non-negative int"),
    (dict(unknown_threshold=1.5), "unknown_threshold must be a non-negative int"),
])
def test_voxel_layer_params_reject_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        C.voxel_layer_params(**kwargs)
