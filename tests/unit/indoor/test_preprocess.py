"""Tests of the depth camera's pre-processing (jaxfusion.indoor.preprocess) against the NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfusion.indoor import preprocess as C
from jaxfusion.reference import camera_numpy as R
from jaxfusion.reference.camera_numpy import random_cloud as _cloud

# ------------------------------------------------------------------------------ depth images, temporal down-sampling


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


@pytest.mark.parametrize("spread", [(1.0, 1.0), (1e3, 1.0), (1e3, 1e3)],
                         ids=["small", "long-along-x", "too-many-voxels"])
def test_voxel_downsample_matches_reference_on_small_long_and_too_wide_clouds(spread):
    # PCL's linear voxel index in one int32 key: a cloud 2 km long in x still has its voxels
    # (2**10 leaves per axis would not hold it); one whose bounding box holds 2**31 voxels or
    # more comes back unfiltered, as PCL returns it; duplicates and negatives included
    pts, mask = _cloud(7, n=300)
    pts[:, 0] *= np.float32(spread[0])
    pts[:, 1:] *= np.float32(spread[1])
    pts[::7] = pts[1::7][: len(pts[::7])]  # points sharing a voxel
    cent, out_mask, n_vox, _ = C.voxel_downsample(pts, mask, 0.05, 300)
    ref = R.voxel_downsample_ref(pts, mask, 0.05)
    assert int(n_vox) == len(ref) == int(out_mask.sum()) and bool(np.all(np.asarray(out_mask)[:len(ref)]))
    np.testing.assert_allclose(np.asarray(cent)[:len(ref)], ref, rtol=1e-5, atol=1e-6)
    ok = mask & np.all(np.isfinite(pts), axis=1)
    assert (len(ref) == int(ok.sum())) == (spread == (1e3, 1e3))  # only the last is refused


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
    f = jax.jit(jax.vmap(C.statistical_outlier_removal_kernel, in_axes=(0, 0, None, None, None)), static_argnums=(2, 4))
    keep, md, _ = f(pts, mask, 5, jnp.float32(1.5), 128)
    for b, (p, m) in enumerate(clouds):
        rk, rmd, _ = R.sor_ref(p, m, 5, 1.5)
        np.testing.assert_allclose(np.asarray(md[b]), rmd, rtol=1e-4, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(keep[b]), rk)


# ------------------------------------------------------------------------------ the exact grid k-NN


def _mixed_cloud(seed, n, scale):
    """A jittered plane lattice (at most one point per 0.1 m cell, as after a voxel grid), a
    uniform blob and a few far outliers, all times ``scale``: a large scale leaves the cells
    sparse for the grid's 0.2 m cell (wide stencil, brute force), a small one crowds them
    (candidate overflow)."""
    rng = np.random.default_rng(seed)
    m = n // 2
    lat = np.stack(np.meshgrid(np.arange(12), np.arange(12), np.arange(1), indexing="ij"), -1).reshape(-1, 3)
    lat = lat[rng.permutation(len(lat))[:m]] * 0.1 + rng.uniform(0.0, 0.1, (m, 3))
    blob = rng.uniform(-0.3, 0.3, (n - m - 3, 3)) + np.array([1.5, 0.5, 0.2])
    far = rng.uniform(-40.0, 40.0, (3, 3))
    pts = (np.concatenate([lat, blob, far]) * scale).astype(np.float32)
    mask = rng.random(n) < 0.95
    return pts, mask


_knn = jax.jit(lambda p, m: C.grid_knn_mean_distance_kernel(p, m, 8, 0.2, cap=48))


@pytest.mark.slow  # over 5 s on 2 cores (the grid search compiles in ~5 s): out of the fast subset
@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.25, 4.0))
def test_grid_knn_equals_the_bruteforce_reference_on_mixed_clouds(seed, scale):
    pts, mask = _mixed_cloud(seed, 240, scale)
    md, counts = _knn(pts, mask)
    _, rmd, _ = R.sor_ref(pts, mask, 8, 1.0)
    np.testing.assert_allclose(np.asarray(md), rmd, rtol=2e-5, atol=1e-6)
    assert int(counts.n_stencil) + int(counts.n_wide) + int(counts.n_bruteforce) == int(mask.sum())


@pytest.mark.slow  # over 5 s on 2 cores (the grid search compiles in ~5 s): out of the fast subset
def test_grid_knn_uses_each_tier_and_stays_exact_when_the_stencil_is_not_enough():
    # scale 1: lattice points settle in the 3x3x3 cells, the blob's crowded cells overflow the
    # 48 slots and take the 4x4x4 pass or the brute force, the far outliers the brute force
    pts, mask = _mixed_cloud(3, 240, 1.0)
    md, counts = _knn(pts, mask)
    _, rmd, _ = R.sor_ref(pts, mask, 8, 1.0)
    np.testing.assert_allclose(np.asarray(md), rmd, rtol=2e-5, atol=1e-6)
    assert int(counts.n_stencil) > 0 and int(counts.n_wide) > 0 and int(counts.n_bruteforce) > 0
    # a cell far below the spacing: no stencil can guarantee anything and every point is
    # searched by brute force (several blocks of the brute force's loop)
    tiny = jax.jit(lambda p, m: C.grid_knn_mean_distance_kernel(p, m, 8, 0.001, cap=48))
    md2, c2 = tiny(pts, mask)
    assert int(c2.n_bruteforce) == int(mask.sum()) > 64
    np.testing.assert_allclose(np.asarray(md2), rmd, rtol=2e-5, atol=1e-6)


@pytest.mark.slow  # over 5 s on 2 cores (the grid search compiles in ~5 s): out of the fast subset
def test_grid_knn_under_vmap_matches_reference_with_each_cloud_its_own_tiers():
    # replay's step_many vmaps the chain: each tier's loop runs to the batch's longest, and
    # a cloud that needs no brute force still gets its own exact result
    clouds = [_mixed_cloud(1, 240, 1.0), _mixed_cloud(2, 240, 3.0)]
    f = jax.jit(jax.vmap(lambda p, m: C.grid_knn_mean_distance_kernel(p, m, 8, 0.2, cap=48)))
    md, counts = f(jnp.stack([c[0] for c in clouds]), jnp.stack([c[1] for c in clouds]))
    for b, (p, m) in enumerate(clouds):
        _, rmd, _ = R.sor_ref(p, m, 8, 1.0)
        np.testing.assert_allclose(np.asarray(md[b]), rmd, rtol=2e-5, atol=1e-6)
        got = int(counts.n_stencil[b]) + int(counts.n_wide[b]) + int(counts.n_bruteforce[b])
        assert got == int(m.sum())
    assert int(counts.n_stencil[0]) > 0 and int(counts.n_stencil[1]) == 0  # the sparse cloud: brute force


@pytest.mark.slow  # over 5 s on 2 cores (the grid search compiles in ~5 s): out of the fast subset
def test_grid_outlier_removal_equals_bruteforce_on_a_voxelised_depth_frame():
    # a camera 0.5 m above the floor looking at a wall 2 m away, 0.05 m voxel grid
    v, u = np.mgrid[0:40, 0:60].astype(np.float32)
    ry = (v - 19.5) / 50.0
    d = np.minimum(np.where(ry > 1e-6, 0.5 / np.maximum(ry, 1e-6), np.inf), 2.0).astype(np.float32)
    d[5, 7] = 0.6  # a stray return
    pts, m = C.depth_to_points(d, 50.0, 50.0, 29.5, 19.5)
    cent, vmask, _, _ = C.voxel_downsample(pts, m, 0.05, 1200)
    keep_g, md_g, thr_g = C.statistical_outlier_removal(cent, vmask, mean_k=50, std_mul=1.0,
                                                        cell=C.KNN_CELL_LEAVES * 0.05)
    rkeep, rmd, rthr = R.sor_ref(np.asarray(cent), np.asarray(vmask), 50, 1.0)
    np.testing.assert_allclose(np.asarray(md_g), rmd, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(float(thr_g), rthr, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(keep_g), rkeep)
    assert not rkeep[np.argmin(np.abs(np.asarray(cent)[:, 0] - 0.6) + (~np.asarray(vmask)) * 9)]  # the stray return


# ------------------------------------------------------------------------------ errors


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
    with pytest.raises(ValueError, match="cell must be > 0"):
        C.statistical_outlier_removal(pts, mask, cell=0.0)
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


# ------------------------------------------------------------------------------ the Fig. 6 chain in the pipeline


def _pp(**kw):
    return C.preprocess_params(**kw)


def test_chain_with_every_stage_off_is_the_identity():
    pts, mask = _cloud(31, n=300)
    out, m, counts = jax.jit(lambda p, k: C.preprocess_kernel(p, k, _pp(voxel_grid=False, outlier_removal=False)))(
        jnp.asarray(pts), jnp.asarray(mask))
    np.testing.assert_array_equal(np.asarray(out), pts)
    np.testing.assert_array_equal(np.asarray(m), mask)
    assert int(counts.n_in) == int(mask.sum()) == int(counts.n_voxels)
    assert int(counts.n_overflow) == 0 and int(counts.n_outliers) == 0


@pytest.mark.slow  # over 5 s on 2 cores since the chain compiles the grid k-NN search
def test_chain_runs_voxel_grid_then_outlier_removal_each_switchable():
    pts, mask = _cloud(32, n=400)
    p, m = jnp.asarray(pts), jnp.asarray(mask)
    cent, vmask, n_vox, _ = C.voxel_downsample(p, m, 0.3, 400)
    only_vox = C.preprocess_kernel(p, m, _pp(leaf_size=0.3, max_voxels=400, outlier_removal=False))
    np.testing.assert_array_equal(np.asarray(only_vox[0]), np.asarray(cent))
    np.testing.assert_array_equal(np.asarray(only_vox[1]), np.asarray(vmask))
    assert int(only_vox[2].n_voxels) == int(n_vox)
    keep, _, _ = C.statistical_outlier_removal(p, m, mean_k=8, std_mul=0.5)
    only_sor = C.preprocess_kernel(p, m, _pp(voxel_grid=False, outlier_removal=True, mean_k=8, std_mul=0.5))
    np.testing.assert_array_equal(np.asarray(only_sor[1]), np.asarray(keep))
    assert int(only_sor[2].n_outliers) == int(mask.sum()) - int(np.asarray(keep).sum())
    both = C.preprocess_kernel(p, m, _pp(leaf_size=0.3, max_voxels=400, outlier_removal=True, mean_k=8,
                                         std_mul=0.5))
    keep2, _, _ = C.statistical_outlier_removal(cent, vmask, mean_k=8, std_mul=0.5)
    np.testing.assert_array_equal(np.asarray(both[1]), np.asarray(keep2))


def test_voxel_slots_are_capped_and_the_overflow_counted():
    pts, mask = _cloud(33, n=400)
    out, m, counts = C.preprocess_kernel(jnp.asarray(pts), jnp.asarray(mask),
                                         _pp(leaf_size=0.01, max_voxels=50, outlier_removal=False))
    assert out.shape == (50, 3) and int(np.asarray(m).sum()) == 50
    assert int(counts.n_overflow) == int(counts.n_voxels) - 50 > 0
    out, _, _ = C.preprocess_kernel(jnp.asarray(pts), jnp.asarray(mask), _pp(max_voxels=10_000))
    assert out.shape == (400, 3)  # never more slots than points


@pytest.mark.parametrize("key, value, match", [
    ("frame_every", 0, "frame_every must be an int >= 1"),
    ("frame_every", 1.5, "frame_every must be an int >= 1"),
    ("leaf_size", 0.0, "leaf_size must be > 0"),
    ("leaf_size", float("nan"), "leaf_size must be > 0"),
    ("max_voxels", 0, "max_voxels must be an int >= 1"),
    ("mean_k", 0, "mean_k must be an int >= 1"),
    ("mean_k", True, "mean_k must be an int >= 1"),
    ("std_mul", -1.0, "std_mul must be a finite number >= 0"),
    ("std_mul", "x", "std_mul must be a finite number >= 0"),
    ("voxel_grid", 1, "voxel_grid must be true or false"),
    ("outlier_removal", "yes", "outlier_removal must be true or false"),
])
def test_preprocess_params_reject_bad_values_naming_the_key_and_range(key, value, match):
    with pytest.raises(ValueError, match=match):
        C.preprocess_params(**{key: value})


def test_frame_ordinals_count_each_camera_on_its_own():
    assert C.frame_ordinals(["a", "b", "a", "a", "b"]).tolist() == [0, 0, 1, 2, 1]
    assert C.frame_ordinals(np.zeros(0, np.int32)).tolist() == []
