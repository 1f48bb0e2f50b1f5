"""Cone rasterisation against a brute-force NumPy classification of the whole grid."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core import raster2d
from jaxfusion.reference.update_numpy import classify_cells_np, classify_readings_np

TOL = 1e-4  # m: cells closer than this to a class boundary may fall either way in float32


def _grid_centres(g):
    H, W = g.shape
    o = np.asarray(g.origin, np.float64)
    cx = o[0] + (np.arange(W)[None, :] + 0.5) * g.resolution
    cy = o[1] + (np.arange(H)[:, None] + 0.5) * g.resolution
    return np.broadcast_arrays(cx, cy)


def _random_beams(rng, n, g, *, spread=1.0, max_range=1.2, fov_max=math.radians(40)):
    W_m, H_m = g.extent
    o = np.asarray(g.origin)
    x = o[0] + rng.uniform(-spread, W_m + spread, n)
    y = o[1] + rng.uniform(-spread, H_m + spread, n)
    yaw = rng.uniform(-2 * np.pi, 2 * np.pi, n)
    rng_ = rng.uniform(0.05, max_range, n)
    special = rng.integers(0, 8, n)
    rng_ = np.where(special == 0, np.inf, rng_)
    rng_ = np.where(special == 1, -np.inf, rng_)
    rng_ = np.where(special == 2, max_range, rng_)
    fov = rng.uniform(0.05, fov_max, n)
    return x, y, yaw, rng_, fov


def _check_against_brute_force(g, window, x, y, yaw, rng_, fov, band, min_range, max_range):
    kind, R = jf.classify_readings(jnp.asarray(rng_, jnp.float32), min_range, max_range)
    ras = jax.jit(jax.vmap(lambda *a: jf.rasterise(window, g, *a), in_axes=(0,) * 7 + (None,)))(
        jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(yaw, jnp.float32),
        jnp.asarray(fov / 2, jnp.float32), R, jnp.full(len(x), band, jnp.float32), kind, jnp.float32(max_range))
    cx, cy = _grid_centres(g)
    H, W = g.shape
    kind_np, R_np = classify_readings_np(rng_, min_range, max_range)
    np.testing.assert_array_equal(np.asarray(kind), kind_np)
    for b in range(len(x)):
        flat = np.asarray(ras.flat[b]).ravel()
        cls = np.asarray(ras.klass[b]).ravel()
        touched = flat < H * W
        # each grid cell at most once per beam
        assert len(np.unique(flat[touched])) == touched.sum()
        got = np.zeros(H * W, np.int32)
        got[flat[touched]] = cls[touched]
        want, r_np, th_np, margin = classify_cells_np(cx, cy, x[b], y[b], yaw[b], fov[b] / 2, R_np[b], band,
                                                      int(kind_np[b]), max_range)
        bad = (got.reshape(H, W) != want) & (margin > TOL)
        assert not bad.any(), f"beam {b}: {bad.sum()} cells differ"
        # r and theta of touched cells agree with float64
        r_got = np.asarray(ras.r[b]).ravel()[touched]
        np.testing.assert_allclose(r_got, r_np.ravel()[flat[touched]], atol=2e-5)
        th = np.asarray(ras.theta[b]).ravel()[touched]
        np.testing.assert_allclose(th, th_np.ravel()[flat[touched]], atol=2e-4)
        # the run layout addresses the same cells: slice-scatter of the class mask
        ones = (np.asarray(ras.cone[b]) > 0).astype(np.float32)
        via_runs = np.asarray(raster2d.scatter_runs(g, window, ras.row[b], ras.start[b],
                                              jnp.asarray(ones)))
        np.testing.assert_array_equal(via_runs.ravel() > 0, got > 0)
        assert via_runs.max() <= 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterise_equals_brute_force_classification_in_every_orientation(seed):
    rng = np.random.default_rng(seed)
    g = jf.make_grid((-0.4, 0.7), 0.05, (37, 45))
    window = raster2d.cone_window(0.05, 1.2, math.radians(40), 0.1)
    x, y, yaw, r, fov = _random_beams(rng, 24, g)
    _check_against_brute_force(g, window, x, y, yaw, r, fov, 0.08, 0.02, 1.2)


def test_rasterise_handles_wide_cones_past_ninety_degrees():
    rng = np.random.default_rng(7)
    g = jf.make_grid((0.0, 0.0), 0.05, (30, 30))
    window = raster2d.cone_window(0.05, 1.0, math.radians(170), 0.05)
    x, y, yaw, r, fov = _random_beams(rng, 12, g, max_range=1.0, fov_max=math.radians(170))
    _check_against_brute_force(g, window, x, y, yaw, r, fov, 0.05, 0.0, 1.0)


def test_rasterise_at_exact_axis_and_diagonal_headings_and_outside_the_grid():
    g = jf.make_grid((0.0, 0.0), 0.03, (40, 40))
    window = raster2d.cone_window(0.03, 1.5, math.radians(35), 0.05)
    yaws = np.array([0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi, -np.pi / 4, -np.pi / 2, -3 * np.pi / 4])
    x = np.array([0.6, 0.6, 0.0, 1.2, 1.3, -0.2, 0.6, 1.5])  # some sensors on or past the edge
    y = np.array([0.6, -0.3, 0.6, 0.0, 0.6, 1.4, 1.5, 1.5])
    r = np.array([0.9, 1.2, 0.5, 1.4, 1.0, 1.1, 0.7, 1.3])
    fov = np.full(8, math.radians(35))
    _check_against_brute_force(g, window, x, y, yaw=yaws, rng_=r, fov=fov, band=0.045, min_range=0.02, max_range=1.5)


def test_cone_window_hugs_the_cone():
    w = raster2d.cone_window(0.03, 3.0, math.radians(35), 0.1)
    square = (2 * math.ceil(3.1 / 0.03) + 1) ** 2
    assert w.size < square / 5
    cone_cells = math.pi * (3.1 / 0.03) ** 2 * 35 / 360
    # runs are whole blocks of 16 cells (the vector loop's width): 107 x 80, of which 70 needed
    assert w.n_v % 16 == 0 and w.n_u * (w.n_v - 16) < 2.3 * cone_cells and w.size < 2.7 * cone_cells


def _bearing_inputs(seed):
    """Random (across, along) pairs with some zeros in each."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=100_000).astype(np.float32)
    b = rng.normal(size=100_000).astype(np.float32)
    b[:10] = 0.0
    a[10:20] = 0.0
    return a, b


def test_bearing_matches_arctan2():
    a, b = _bearing_inputs(0)
    got = np.asarray(jax.jit(raster2d.bearing)(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(got, np.arctan2(np.abs(a.astype(np.float64)), b), atol=3e-7)


def test_narrow_bearing_equals_the_folded_one_within_pi_over_8_and_stays_finite():
    from jaxfusion.core.raster2d import bearing_narrow
    a, b = _bearing_inputs(1)
    got = np.asarray(jax.jit(bearing_narrow)(jnp.asarray(a), jnp.asarray(b)))
    folded = np.asarray(jax.jit(raster2d.bearing)(jnp.asarray(a), jnp.asarray(b)))
    near = np.abs(a) <= np.float32(np.tan(np.pi / 8)) * b
    assert near.sum() > 10_000 and np.isfinite(got).all()
    np.testing.assert_array_equal(got[near], folded[near])
    np.testing.assert_allclose(got[near], np.arctan2(np.abs(a[near].astype(np.float64)), b[near]), atol=3e-7)


def test_gather_runs_reads_the_cells_the_raster_names():
    g = jf.make_grid((0.0, 0.0), 0.05, (30, 41))
    window = raster2d.cone_window(0.05, 1.0, math.radians(30), 0.05)
    field = jnp.asarray(np.random.default_rng(1).normal(size=g.shape).astype(np.float32))
    buf = raster2d.run_buffer(g, window, field, 0.0)
    for yaw in np.linspace(-3, 3, 9):
        ras = jf.rasterise(window, g, 1.0, 0.7, float(yaw), 0.26, 0.8, 0.05, jnp.int32(jf.HIT), 1.0)
        got = np.asarray(raster2d.gather_runs(buf, window, ras.row, ras.start))
        flat = np.asarray(ras.flat)
        m = flat < g.shape[0] * g.shape[1]
        np.testing.assert_array_equal(got[m], np.asarray(field).ravel()[flat[m]])


def test_scatter_runs_adds_each_cell_value_where_the_raster_names_it():
    # several beams (some partly off the grid) at once, values only where a cell is in the grid,
    # against a per-cell np.add.at on the flat indices
    g = jf.make_grid((0.0, 0.0), 0.05, (30, 41))
    window = raster2d.cone_window(0.05, 1.0, math.radians(30), 0.05)
    rng = np.random.default_rng(2)
    xs, ys, yaws = rng.uniform(-0.3, 2.3, 6), rng.uniform(-0.3, 1.8, 6), rng.uniform(-np.pi, np.pi, 6)
    ras = jax.vmap(lambda x, y, yaw: jf.rasterise(window, g, x, y, yaw, 0.26, 0.8, 0.05, jnp.int32(jf.HIT), 1.0))(
        jnp.asarray(xs, jnp.float32), jnp.asarray(ys, jnp.float32), jnp.asarray(yaws, jnp.float32))
    flat = np.asarray(ras.flat)
    inside = flat < g.shape[0] * g.shape[1]
    vals = np.where(inside, rng.normal(size=flat.shape), 0.0).astype(np.float32)
    got = np.asarray(jax.jit(lambda r, s, v: raster2d.scatter_runs(g, window, r, s, v))(ras.row, ras.start, vals))
    want = np.zeros(g.shape[0] * g.shape[1], np.float64)
    np.add.at(want, flat[inside], vals[inside])
    assert inside.sum() > 100  # the beams touch cells at all
    np.testing.assert_allclose(got.ravel(), want, atol=1e-5)


@pytest.mark.parametrize("args, match", [
    ((0.0, 1.0, 0.5), "resolution must be > 0"),
    ((0.03, -1.0, 0.5), "max_range must be > 0"),
    ((0.03, 1.0, 0.0), r"max_fov must lie in \(0, pi\)"),
    ((0.03, 1.0, 3.2), r"max_fov must lie in \(0, pi\)"),
])
def test_cone_window_rejects_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        raster2d.cone_window(*args)


def test_cone_window_rejects_negative_band():
    with pytest.raises(ValueError, match="max_band must be >= 0"):
        raster2d.cone_window(0.03, 1.0, 0.5, -0.1)


@pytest.mark.parametrize("quadrant", [0, 1, 2, 3])
def test_rasterise_covers_the_widest_column_span_at_diagonal_headings(quadrant):
    # the window's run length is tight: at 45 degrees with the widest cone and the full reach
    # a run one cell shorter per side loses cells, so this case guards the sizing
    rng = np.random.default_rng(quadrant)
    g = jf.make_grid((-0.4, 0.7), 0.05, (37, 45))
    window = raster2d.cone_window(0.05, 1.2, math.radians(40), 0.1)
    n = 16
    yaw = quadrant * np.pi / 2 + np.pi / 4 + rng.uniform(-0.01, 0.01, n)
    x = rng.uniform(-0.4, 1.8, n)
    y = rng.uniform(0.7, 2.55, n)
    _check_against_brute_force(g, window, x, y, yaw, np.full(n, 1.199), np.full(n, math.radians(40)),
                               0.1, 0.02, 1.2)


@jax.jit
def _window_cells(x, y, yaw, R):
    """Each window of a set on the same beams, prepared with the largest one, jitted and
    vmapped over the beams: ``(reach, flat, klass, via)`` per window."""
    g = jf.make_grid((-0.4, 0.7), 0.05, (37, 45))
    windows = raster2d.cone_windows(0.05, 1.2, math.radians(40), 0.1, buckets=4)

    def one(w, x, y, yaw, R):
        pp = raster2d.prepare(windows[-1], g, x, y, yaw, math.radians(20), R, 0.1, jnp.int32(jf.HIT), 1.2)
        ras = raster2d.cells(w, g, pp)
        via = raster2d.scatter_runs(g, w, ras.row, ras.start, (ras.cone > 0).astype(jnp.float32))
        return pp.reach, ras.flat, ras.klass, via

    return [jax.vmap(lambda *a, w=w: one(w, *a))(x[k], y[k], yaw[k], R[k]) for k, w in enumerate(windows)]


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_each_window_of_a_set_covers_the_beams_it_is_chosen_for():
    g = jf.make_grid((-0.4, 0.7), 0.05, (37, 45))
    windows = raster2d.cone_windows(0.05, 1.2, math.radians(40), 0.1, buckets=4)
    assert [w.n_u for w in windows] == sorted(w.n_u for w in windows) and len(windows) == 4
    assert windows[-1].size == raster2d.cone_window(0.05, 1.2, math.radians(40), 0.1).size
    assert windows[0].size < windows[-1].size / 4
    cx, cy = _grid_centres(g)
    H, W = g.shape
    rng = np.random.default_rng(5)
    n = 36  # per window: a third at the diagonals (the widest column spans), the rest at any heading
    beams = []
    for w in windows:
        yaw = np.concatenate([rng.integers(0, 4, 12) * np.pi / 2 + np.pi / 4 + rng.uniform(-0.05, 0.05, 12),
                              rng.uniform(-np.pi, np.pi, n - 12)])
        x, y = rng.uniform(-0.4, 1.8, n), rng.uniform(0.7, 2.55, n)
        R = np.concatenate([np.full(24, w.reach - 0.1 - 1e-3), rng.uniform(0.05, w.reach - 0.1 - 1e-3, n - 24)])
        beams.append((x, y, yaw, R))
    x, y, yaw, R = (np.stack([b[i] for b in beams]).astype(np.float32) for i in range(4))
    for (x_, y_, yaw_, R_), w, (reach, flat_, cls_, via_) in zip(beams, windows, _window_cells(x, y, yaw, R)):
        assert float(np.max(reach)) <= w.reach
        for b in range(n):
            flat, cls = np.asarray(flat_[b]).ravel(), np.asarray(cls_[b]).ravel()
            got = np.zeros(H * W, np.int32)
            got[flat[flat < H * W]] = cls[flat < H * W]
            want, *_, margin = classify_cells_np(cx, cy, x_[b], y_[b], yaw_[b], math.radians(20), R_[b], 0.1,
                                                 jf.HIT, 1.2)
            assert not ((got.reshape(H, W) != want) & (margin > TOL)).any()
            np.testing.assert_array_equal(np.asarray(via_[b]).ravel() > 0, got > 0)


_BLOCK = 8  # segments a block (smaller than the update's SEG_BLOCK, so these beams span several)


def _segments_and_window(g, window, x, y, yaw, rng_, fov, band, min_range, max_range):
    kind, R = jf.classify_readings(jnp.asarray(rng_, jnp.float32), min_range, max_range)
    G = _BLOCK
    n_blocks = -(-raster2d.segment_bound(window) // G)

    def one(*a):
        # the segments block by block, as the batched update walks them, laid end to end
        pp = raster2d.prepare(window, g, *a)
        blocks = jax.vmap(lambda f: raster2d.segment_cells(window, g, pp, G, f))(jnp.arange(n_blocks) * G)
        seg = jax.tree_util.tree_map(lambda f: f[0] if f.ndim == 1 else f.reshape((-1,) + f.shape[2:]), blocks)
        return raster2d.cells(window, g, pp), seg, jnp.sum(pp.seg_n)

    f = jax.jit(jax.vmap(one, in_axes=(0,) * 7 + (None,)))
    return f(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(yaw, jnp.float32),
             jnp.asarray(fov / 2, jnp.float32), R, jnp.full(len(x), band, jnp.float32), kind,
             jnp.float32(max_range))


@pytest.mark.parametrize("fov_max", [math.radians(40), math.radians(150)])
def test_segments_hold_each_cone_cell_once_with_the_windows_geometry(fov_max):
    """The batched update's segments (:func:`segment_cells`) hold exactly the cells the whole
    window classifies as in the cone, each once, with the same class, range and bearing, and
    their runs scatter onto exactly those cells, when walked block by block as the batched
    update walks them; a beam never needs more segments than :func:`segment_bound`."""
    g = jf.make_grid((-0.4, 0.7), 0.05, (37, 45))
    window = raster2d.cone_window(0.05, 1.2, fov_max, 0.1)
    rng = np.random.default_rng(3)
    n = 24
    x, y, yaw, rng_, fov = _random_beams(rng, n, g, fov_max=fov_max)
    yaw[:8] = rng.integers(0, 4, 8) * np.pi / 2 + np.pi / 4 + rng.uniform(-0.05, 0.05, 8)  # widest spans
    ras, seg, need = _segments_and_window(g, window, x, y, yaw, rng_, fov, 0.1, 0.02, 1.2)
    assert int(np.max(np.asarray(need))) <= raster2d.segment_bound(window)
    assert int(np.max(np.asarray(need))) > 2 * _BLOCK  # the beams span several blocks
    # cells outside the grid too: the runs of each beam's cone cells land on the same cells
    via = jax.jit(jax.vmap(lambda r: raster2d.scatter_runs(g, window, r.row, r.start, (r.cone > 0).astype(jnp.float32))))
    np.testing.assert_array_equal(np.asarray(via(seg)), np.asarray(via(ras)))
    np.testing.assert_array_equal(np.sum(np.asarray(seg.cone) > 0, axis=(1, 2)), np.sum(np.asarray(ras.cone) > 0, axis=(1, 2)))
    H, W = g.shape
    for b in range(n):
        wf, sf = np.asarray(ras.flat[b]).ravel(), np.asarray(seg.flat[b]).ravel()
        wt, st = wf < H * W, sf < H * W
        assert len(np.unique(sf[st])) == st.sum()  # each cell once
        np.testing.assert_array_equal(np.sort(sf[st]), np.sort(wf[wt]))
        order_w, order_s = np.argsort(wf[wt]), np.argsort(sf[st])
        for field in ("klass", "r", "a2", "theta"):  # to float32 rounding (XLA may fuse differently)
            a = np.asarray(getattr(ras, field)[b]).ravel()[wt][order_w]
            c = np.asarray(getattr(seg, field)[b]).ravel()[st][order_s]
            np.testing.assert_allclose(c, a, rtol=1e-5, atol=1e-6)


def test_segments_evaluate_far_fewer_cells_than_the_window():
    """For the benchmark's beams (35 deg, up to 3 m at 0.03 m) the segments of a beam hold
    under a third of the window's cells on average (measured: 1,620 of 8,480)."""
    g = jf.make_grid((0.0, 0.0), 0.03, (200, 200))
    window = raster2d.cone_window(0.03, 3.0, math.radians(35), 0.09)
    rng = np.random.default_rng(0)
    n = 64
    x, y = rng.uniform(0.5, 5.5, n), rng.uniform(0.5, 5.5, n)
    yaw, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.2, 3.0, n)
    kind, R = jf.classify_readings(jnp.asarray(r, jnp.float32), 0.02, 3.0)
    need = jax.jit(jax.vmap(lambda *a: jnp.sum(raster2d.prepare(window, g, *a).seg_n), in_axes=(0,) * 7 + (None,)))(
        jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(yaw, jnp.float32),
        jnp.full(n, math.radians(17.5), jnp.float32), R, 0.03 * R, kind, jnp.float32(3.0))
    assert float(np.mean(np.asarray(need))) * raster2d.SEG_CELLS < window.size / 3


def test_segment_count_is_the_prepared_columns_segment_total():
    """The batched update sorts beams by :func:`segment_count` of their :func:`prepare_beam`
    scalars (computed apart from the columns) and prepares each chunk's columns with
    :func:`prepare_columns`: the count equals those columns' ``sum(seg_n)``, beam by beam."""
    g = jf.make_grid((0.0, 0.0), 0.03, (200, 200))
    window = raster2d.cone_window(0.03, 3.0, math.radians(35), 0.09)
    rng = np.random.default_rng(5)
    n = 256
    x, y = rng.uniform(0.5, 5.5, n), rng.uniform(0.5, 5.5, n)
    yaw, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.2, 3.0, n)
    yaw[:32] = rng.integers(0, 4, 32) * np.pi / 2 + np.pi / 4  # the widest column spans
    r[:8] = np.inf
    kind, R = jf.classify_readings(jnp.asarray(r, jnp.float32), 0.02, 3.0)

    def both(*a):
        bs = raster2d.prepare_beam(window, g, *a, jnp.float32(3.0))
        return raster2d.segment_count(window, g, bs), jnp.sum(raster2d.prepare_columns(window, g, bs).seg_n)

    count, total = jax.jit(jax.vmap(both))(
        jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(yaw, jnp.float32),
        jnp.full(n, math.radians(17.5), jnp.float32), R, 0.03 * R, kind)
    assert int(np.min(np.asarray(count))) > 0
    np.testing.assert_array_equal(np.asarray(count), np.asarray(total))
