"""Tests of the depth-camera layer (jaxfusion.indoor.camera) against the NumPy reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.indoor import camera as C
from jaxfusion.core.grid import make_grid
from jaxfusion.reference import camera_numpy as R

GRID = make_grid((-0.6, -0.6), 0.05, (24, 28))  # H=24, W=28
PARAMS = C.voxel_layer_params(z_voxels=6, z_resolution=0.1, origin_z=0.0, min_obstacle_height=0.05,
                              max_obstacle_height=0.5, obstacle_range=1.2, raytrace_range=1.5)


def _cloud(seed, n=300, nan_frac=0.0):
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.1, 1.8, n)
    az = rng.uniform(-0.6, 0.6, n)
    el = rng.uniform(-0.5, 0.4, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)
    pts = pts.astype(np.float32)
    if nan_frac:
        bad = rng.random(n) < nan_frac
        pts[bad, rng.integers(0, 3, bad.sum())] = rng.choice([np.nan, np.inf, -np.inf], bad.sum())
    mask = rng.random(n) < 0.9
    return pts, mask


def _pose(seed):
    rng = np.random.default_rng(seed)
    return np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.5),
                     rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3)], np.float32)


def _random_voxels(seed, params=PARAMS, grid=GRID):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 3, (params.z_voxels,) + grid.shape).astype(np.uint8)


# ------------------------------------------------------------------------------ frames


def test_keep_frame_keeps_every_kth_frame():
    got = np.asarray(C.keep_frame(jnp.arange(10), 3))
    assert got.tolist() == [i % 3 == 0 for i in range(10)]
    assert bool(jax.jit(C.keep_frame, static_argnums=1)(jnp.int32(6), 3))


def test_depth_to_points_maps_optical_to_forward_left_up():
    depth = np.zeros((4, 6), np.float32)
    depth[2, 3] = 2.0  # at the principal point
    depth[2, 5] = 1.0  # right of it -> negative y (left is +y)
    depth[3, 3] = 1.0  # below it -> negative z
    depth[0, 0] = np.nan
    pts, mask = C.depth_to_points(depth, fx=2.0, fy=4.0, cx=3.0, cy=2.0)
    pts, mask = np.asarray(pts).reshape(4, 6, 3), np.asarray(mask).reshape(4, 6)
    np.testing.assert_allclose(pts[2, 3], [2.0, 0.0, 0.0])
    np.testing.assert_allclose(pts[2, 5], [1.0, -1.0, 0.0])
    np.testing.assert_allclose(pts[3, 3], [1.0, 0.0, -0.25])
    assert mask[2, 3] and not mask[1, 1] and mask[0, 0]  # zero depth masked, NaN kept to be counted
    p2, m2 = C.depth_to_points(depth, 2.0, 4.0, 3.0, 2.0, stride=2)
    assert p2.shape == (6, 3) and m2.shape == (6,)


def test_pose_vector_equals_matrix_with_yaw_then_pitch():
    m = np.asarray(C.as_pose_matrix([1.0, 2.0, 0.5, np.pi / 2, 0.0]))
    np.testing.assert_allclose(m[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-6)
    m = np.asarray(C.as_pose_matrix([0.0, 0.0, 0.0, 0.0, 0.3]))  # positive pitch looks down
    fwd = m[:3, :3] @ [1.0, 0.0, 0.0]
    assert fwd[2] < 0 and abs(fwd[1]) < 1e-6
    np.testing.assert_allclose(np.asarray(C.as_pose_matrix(m)), m)


# ------------------------------------------------------------------------------ down-sampling


def test_voxel_downsample_matches_pcl_reference():
    pts, mask = _cloud(1, n=500, nan_frac=0.05)
    cent, out_mask, n_vox, n_over = C.voxel_downsample(pts, mask, 0.1, 400)
    ref = R.voxel_downsample_ref(pts, mask, 0.1)
    assert int(n_vox) == len(ref) and int(n_over) == 0
    assert int(out_mask.sum()) == len(ref) and bool(np.all(np.asarray(out_mask)[:len(ref)]))
    np.testing.assert_allclose(np.asarray(cent)[:len(ref)], ref, rtol=1e-5, atol=1e-6)


def test_voxel_downsample_reports_overflow_and_keeps_first_voxels():
    pts, mask = _cloud(2, n=400)
    ref = R.voxel_downsample_ref(pts, mask, (0.05, 0.05, 0.1))
    cent, out_mask, n_vox, n_over = C.voxel_downsample(pts, mask, (0.05, 0.05, 0.1), 20)
    assert int(n_vox) == len(ref) and int(n_over) == len(ref) - 20 and bool(out_mask.all())
    np.testing.assert_allclose(np.asarray(cent), ref[:20], rtol=1e-5, atol=1e-6)


def test_voxel_downsample_under_vmap_matches_reference():
    clouds = [_cloud(s, n=200, nan_frac=0.02) for s in (3, 4, 5)]
    pts = jnp.stack([c[0] for c in clouds])
    mask = jnp.stack([c[1] for c in clouds])
    inv = jnp.full((3,), 1.0 / 0.1, jnp.float32)
    f = jax.jit(jax.vmap(C.voxel_downsample_kernel, in_axes=(0, 0, None, None)), static_argnums=3)
    cent, om, nv, _ = f(pts, mask, inv, 300)
    for b, (p, m) in enumerate(clouds):
        ref = R.voxel_downsample_ref(p, m, np.float32(1.0) / np.float32(10.0))
        assert int(nv[b]) == len(ref)
        np.testing.assert_allclose(np.asarray(cent[b])[:len(ref)], ref, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------ outlier removal


def test_sor_matches_bruteforce_reference():
    pts, mask = _cloud(6, n=600, nan_frac=0.02)
    pts[:10] += np.float32(3.0)  # a few far outliers
    keep, md, thr = C.statistical_outlier_removal(pts, mask, mean_k=8, std_mul=1.0)
    rkeep, rmd, rthr = R.sor_ref(pts, mask, 8, 1.0)
    np.testing.assert_allclose(np.asarray(md), rmd, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(thr), rthr, rtol=1e-4)
    np.testing.assert_array_equal(np.asarray(keep), rkeep)
    assert not np.asarray(keep)[:10][mask[:10]].any()


def test_sor_excludes_self_and_uses_sample_std():
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]], np.float32)
    keep, md, thr = C.statistical_outlier_removal(pts, np.ones(5, bool), mean_k=1, std_mul=0.5)
    np.testing.assert_allclose(np.asarray(md), [1, 1, 1, 1, 7])  # nearest other point
    d = np.array([1, 1, 1, 1, 7.0])
    np.testing.assert_allclose(float(thr), d.mean() + 0.5 * d.std(ddof=1), rtol=1e-6)
    assert np.asarray(keep).tolist() == [True, True, True, True, False]


def test_sor_with_fewer_points_than_k_averages_all_others():
    pts = np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [9, 9, 9]], np.float32)
    keep, md, _ = C.statistical_outlier_removal(pts, np.array([True, True, True, False]), mean_k=10)
    np.testing.assert_allclose(np.asarray(md), [2.0, 1.5, 2.5, 0.0])
    assert not bool(keep[3])


def test_sor_under_jit_and_vmap_matches_reference():
    clouds = [_cloud(s, n=300) for s in (7, 8)]
    pts = jnp.stack([c[0] for c in clouds])
    mask = jnp.stack([c[1] for c in clouds])
    f = jax.jit(jax.vmap(C.sor_kernel, in_axes=(0, 0, None, None, None)), static_argnums=(2, 4))
    keep, md, _ = f(pts, mask, 5, jnp.float32(1.5), 128)
    for b, (p, m) in enumerate(clouds):
        rk, rmd, _ = R.sor_ref(p, m, 5, 1.5)
        np.testing.assert_allclose(np.asarray(md[b]), rmd, rtol=1e-4, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(keep[b]), rk)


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


def _assert_update_matches(seed, params=PARAMS, nan_frac=0.0):
    pts, mask = _cloud(seed, nan_frac=nan_frac)
    pose = _pose(seed)
    vox = _random_voxels(seed, params)
    new, counts = C.update(jnp.asarray(vox), GRID, pts, mask, pose, params)
    ref, rc = R.update_ref(vox, np.asarray(GRID.origin), GRID.resolution, pts, mask,
                           np.asarray(C.as_pose_matrix(pose)), params)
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


def test_update_under_jit_and_vmap_matches_reference():
    seeds = (15, 16, 17)
    clouds = [_cloud(s) for s in seeds]
    vox = jnp.stack([_random_voxels(s) for s in seeds])
    poses = jnp.stack([C.as_pose_matrix(_pose(s)) for s in seeds])
    f = jax.jit(jax.vmap(C.update_kernel, in_axes=(0, None, 0, 0, 0, None)), static_argnums=5)
    new, counts = f(vox, GRID, jnp.stack([c[0] for c in clouds]), jnp.stack([c[1] for c in clouds]),
                    poses, PARAMS)
    for b, s in enumerate(seeds):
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
    assert new[2, iy, ix] == C.VOXEL_MARKED
    assert new[2, iy, ix - 2] == C.VOXEL_FREE and new[2, iy, ix + 2] == C.VOXEL_FREE
    assert int(counts.n_clearing) == 2
    # a clearing ray alone would have freed that voxel
    new2, _ = C.update(vox, GRID, cloud[1:], np.ones(1, bool), pose, PARAMS)
    assert np.asarray(new2)[2, iy, ix] == C.VOXEL_FREE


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
    assert (new == C.VOXEL_MARKED).sum() == 1
    # raytrace_range 1.5 m -> 30 cells: nothing beyond 31 visited cells from the sensor column
    free_x = np.nonzero((new == C.VOXEL_FREE).any(axis=(0, 1)))[0]
    assert free_x.max() - 1 <= 31


def test_camera_layer_is_binary_with_costmap_codes():
    vox = _random_voxels(20)
    vox[:, 0, 0] = C.VOXEL_UNKNOWN  # never observed
    vox[:, 0, 1] = C.VOXEL_FREE
    vox[:, 0, 2] = C.VOXEL_FREE
    vox[3, 0, 2] = C.VOXEL_MARKED
    layer = np.asarray(C.camera_layer(jnp.asarray(vox), PARAMS))
    assert layer.dtype == np.uint8 and layer[0, 0] == C.UNKNOWN and layer[0, 1] == C.FREE
    assert layer[0, 2] == C.OCCUPIED
    np.testing.assert_array_equal(layer, R.camera_layer_ref(vox))
    p2 = C.voxel_layer_params(z_voxels=6, mark_threshold=1, unknown_threshold=2)
    np.testing.assert_array_equal(np.asarray(C.camera_layer(jnp.asarray(vox), p2)),
                                  R.camera_layer_ref(vox, 1, 2))
    assert set(np.unique(layer)) <= {C.FREE, C.OCCUPIED, C.UNKNOWN}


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


def test_preprocessing_rejects_bad_arguments_naming_them():
    pts, mask = _cloud(22, n=10)
    with pytest.raises(ValueError, match="points must have shape"):
        C.voxel_downsample(pts[None], mask, 0.1, 10)
    with pytest.raises(ValueError, match="leaf_size must be > 0"):
        C.voxel_downsample(pts, mask, 0.0, 10)
    with pytest.raises(ValueError, match="leaf_size must be a number or 3 numbers"):
        C.voxel_downsample(pts, mask, (0.1, 0.1), 10)
    with pytest.raises(ValueError, match="max_voxels must be an int >= 1"):
        C.voxel_downsample(pts, mask, 0.1, 0)
    with pytest.raises(ValueError, match="mean_k must be an int >= 1"):
        C.statistical_outlier_removal(pts, mask, mean_k=0)
    with pytest.raises(ValueError, match="std_mul must be finite"):
        C.statistical_outlier_removal(pts, mask, std_mul=float("inf"))
    with pytest.raises(ValueError, match="std_mul must be a finite number"):
        C.statistical_outlier_removal(pts, mask, std_mul="x")
    with pytest.raises(ValueError, match="points must hold at least 2 points"):
        C.statistical_outlier_removal(pts[:1], mask[:1])
    with pytest.raises(ValueError, match="every_k must be an int >= 1"):
        C.keep_frame(3, 0)
    with pytest.raises(ValueError, match="depth must have 2 dimensions"):
        C.depth_to_points(np.zeros((2, 2, 2)), 1.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="fx must be > 0"):
        C.depth_to_points(np.zeros((2, 2)), 0.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="cy must be a finite number"):
        C.depth_to_points(np.zeros((2, 2)), 1.0, 1.0, 0.0, float("nan"))
    with pytest.raises(ValueError, match="stride must be an int >= 1"):
        C.depth_to_points(np.zeros((2, 2)), 1.0, 1.0, 0.0, 0.0, stride=0)
