"""3D pencil-beam rasterisation against a brute-force NumPy classification of the whole grid."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core.raster2d import beam_limits
from jaxfusion.core.raster3d import (
    ALL_TILTS,
    cone_window_3d,
    crop_runs_3d,
    prepare_3d,
    raster_of_columns_3d,
    rasterise_3d,
    run_bound_3d,
    run_buffer_size_3d,
    run_columns_3d,
    scatter_runs_3d,
)
from jaxfusion.reference.sonar3d_numpy import classify_cells_3d_np
from jaxfusion.reference.update_numpy import classify_readings_np

TOL = 1e-4  # m
RES = 0.1
GRID = jf.make_grid((0.0, 0.0, 0.0), RES, (14, 16, 18))
RMAX, BAND = 1.5, 0.15


def _centres(g):
    D, H, W = g.shape
    o = np.asarray(g.origin, np.float64)
    cz, cy, cx = np.meshgrid(*[o[2 - i] + (np.arange(n) + 0.5) * g.resolution for i, n in enumerate((D, H, W))],
                             indexing="ij")
    return cx, cy, cz


def _beams(rng, n, spread):
    g = GRID
    ext = g.extent
    pos = [rng.uniform(-spread, ext[i] + spread, n) for i in range(3)]
    yaw = rng.uniform(-4, 4, n)
    pitch = rng.uniform(-np.pi / 2, np.pi / 2, n)
    pitch[: n // 8] = -np.pi / 2  # straight down
    yaw[n // 8: n // 4] = rng.integers(-4, 4, n // 4 - n // 8) * np.pi / 2  # axis-aligned headings
    fh = rng.uniform(0.02, math.radians(40), n)
    fv = rng.uniform(0.02, math.radians(20), n)
    r = rng.uniform(0.05, RMAX, n)
    sp = rng.integers(0, 8, n)
    r = np.where(sp == 0, np.inf, np.where(sp == 1, -np.inf, np.where(sp == 2, RMAX, r)))
    return (*pos, yaw, pitch, fh, fv, r)


@functools.cache
def _rasteriser(window):
    """One jitted, vmapped :func:`rasterise_3d` per window, so tests of one window and batch
    size share its compile."""
    return jax.jit(jax.vmap(lambda *a: rasterise_3d(window, GRID, *a, jnp.float32(RMAX))))


def _args(x, y, z, yaw, pitch, fh, fv, r):
    kind, R = jf.classify_readings(jnp.asarray(r, jnp.float32), 0.02, RMAX)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return [f32(v) for v in (x, y, z, yaw, pitch, fh / 2, fv / 2)] + [R, jnp.full(len(x), BAND, jnp.float32), kind]


def _check(x, y, z, yaw, pitch, fh, fv, r, window):
    g = GRID
    D, H, W = g.shape
    ras = _rasteriser(window)(*_args(x, y, z, yaw, pitch, fh, fv, r))
    cx, cy, cz = _centres(g)
    kn, Rn = classify_readings_np(r, 0.02, RMAX)
    n_cells = 0
    for b in range(len(x)):
        flat = np.asarray(ras.flat[b]).ravel()
        cls = np.asarray(ras.klass[b]).ravel()
        touched = flat < D * H * W
        assert len(np.unique(flat[touched])) == touched.sum(), "a cell appears twice in one window"
        got = np.zeros(D * H * W, np.int32)
        got[flat[touched]] = cls[touched]
        want, r_np, a2_np, _, margin = classify_cells_3d_np(cx, cy, cz, x[b], y[b], z[b], yaw[b], pitch[b], fh[b] / 2,
                                                            fv[b] / 2, Rn[b], BAND, int(kn[b]), RMAX)
        bad = (got.reshape(D, H, W) != want) & (margin > TOL)
        assert not bad.any(), f"beam {b}: {bad.sum()} cells differ"
        n_cells += int((want > 0).sum())
        sel = touched & (cls > 0)
        np.testing.assert_allclose(np.asarray(ras.r[b]).ravel()[sel], r_np.ravel()[flat[sel]], atol=1e-5)
        np.testing.assert_allclose(np.asarray(ras.a2[b]).ravel()[sel], a2_np.ravel()[flat[sel]], atol=2e-4)
    return n_cells


@pytest.mark.parametrize("seed", [0, 1])
def test_rasterise_3d_equals_brute_force_in_every_orientation_and_over_the_edges(seed):
    rng = np.random.default_rng(seed)
    window = cone_window_3d(RES, RMAX, math.radians(40), math.radians(20), BAND)
    n = _check(*_beams(rng, 160, spread=0.6), window)
    assert n > 300  # the beams really touched the grid


def test_rasterise_3d_wide_window_equals_brute_force():
    # half angles past pi / 8 run the folded bearing (the narrow one is exact only within
    # pi / 8): the windows above cover the narrow path, this one the folded path's classification
    rng = np.random.default_rng(2)
    window = cone_window_3d(RES, 1.0, math.radians(56), math.radians(20), BAND)
    assert window.max_half_h > math.pi / 8
    x, y, z, yaw, pitch, fh, fv, r = _beams(rng, 60, spread=0.4)
    fh = rng.uniform(math.radians(30), math.radians(56), 60)
    fv = rng.uniform(0.02, math.radians(20), 60)
    r = np.where(np.isfinite(r), np.minimum(np.abs(r), 1.0), r)
    n = _check(x, y, z, yaw, pitch, fh, fv, r, window)
    assert n > 300


def test_rasterise_3d_sonar_fan_with_limited_tilt():
    rng = np.random.default_rng(3)
    window = cone_window_3d(RES, RMAX, math.radians(20), math.radians(1.8), BAND, math.radians(30))
    k = 60
    x, y = rng.uniform(0, 1.8, k), rng.uniform(0, 1.6, k)
    s = rng.uniform(-math.radians(30), math.radians(30), k)
    from jaxfusion.underwater.scan import scan_beam_poses
    bx, by, bz, yaw, pitch = scan_beam_poses(x, y, rng.uniform(-4, 4, k), s, mount_depth_m=-1.35)
    r = rng.uniform(0.3, RMAX, k)
    _check(bx, by, bz, yaw, pitch, np.full(k, math.radians(20)), np.full(k, math.radians(1.8)), r, window)
    assert window.size < cone_window_3d(RES, RMAX, math.radians(20), math.radians(1.8), BAND).size


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_scatter_runs_3d_puts_each_value_in_its_cell():
    rng = np.random.default_rng(4)
    window = cone_window_3d(RES, RMAX, math.radians(40), math.radians(20), BAND)
    # rasterised as many as the brute-force tests above (their compile), 12 of them scattered
    ras = _rasteriser(window)(*_args(*_beams(rng, 160, spread=0.2)))
    ras = jax.tree_util.tree_map(lambda a: a[:12], ras)
    vals = jnp.where(ras.klass > 0, ras.r, 0.0)
    got = np.asarray(jax.jit(lambda s, v: scatter_runs_3d(GRID, window, s, v))(ras.start, vals))
    want = np.zeros(GRID.shape).ravel()
    flat = np.asarray(ras.flat).ravel()
    ok = flat < want.size
    np.add.at(want, flat[ok], np.asarray(vals).ravel()[ok])
    np.testing.assert_allclose(got.ravel(), want, atol=1e-5)


_BLOCK = 16  # runs a block (smaller than the update's RUN_BLOCK, so these beams span several)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@pytest.mark.parametrize("tilt", [None, math.radians(30)])
def test_runs_of_each_beams_own_cone_hold_its_cells_once_with_the_windows_geometry(tilt):
    """The runs the batched update walks, block by block (:func:`run_columns_3d`), hold exactly
    the cells the whole window classifies (itself checked against brute force above), each
    once, with the window's range and bearing; a beam never needs more runs than
    :func:`run_bound_3d`, and short or narrow beams need far fewer than the window holds."""
    rng = np.random.default_rng(7)
    window = cone_window_3d(RES, RMAX, math.radians(40), math.radians(20), BAND, tilt)
    x, y, z, yaw, pitch, fh, fv, r = _beams(rng, 160, spread=0.6)
    if tilt is not None:  # keep the axes within the window's tilt
        from jaxfusion.underwater.scan import scan_beam_poses
        s = rng.uniform(-tilt, tilt, len(x))
        x, y, _, yaw, pitch = scan_beam_poses(x, y, rng.uniform(-4, 4, len(x)), s)
    kind, R = jf.classify_readings(jnp.asarray(r, jnp.float32), 0.02, RMAX)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    band = jnp.full(len(x), BAND, jnp.float32)
    args = [f32(v) for v in (x, y, z, yaw, pitch, fh / 2, fv / 2)] + [R, band, kind]
    marks, clears, clear_limit = beam_limits(kind, R, jnp.float32(RMAX), band)
    reach = jnp.where(marks, R + band, jnp.where(clears, clear_limit, 0.0))
    n_blocks = -(-run_bound_3d(window) // _BLOCK)

    @jax.jit
    def runs(x, y, z, yaw, pitch, hh, hv, R, band, kind, reach):
        def one(x, y, z, yaw, pitch, hh, hv, R, band, kind, reach):
            bp = prepare_3d(window, GRID, x, y, z, yaw, pitch, hh, hv, reach)
            # the blocks one after another, as the update walks them, laid end to end
            def block(k):
                return raster_of_columns_3d(window, GRID, run_columns_3d(window, GRID, bp, _BLOCK, k * _BLOCK), hh, hv,
                                            R, band, kind, jnp.float32(RMAX))
            ras = jax.vmap(block)(jnp.arange(n_blocks, dtype=jnp.int32))
            cells = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
            return cells(ras.flat), cells(ras.klass), cells(ras.r), jnp.sum(bp.run_n)
        return jax.vmap(one)(x, y, z, yaw, pitch, hh, hv, R, band, kind, reach)

    flat, cls, rr, need = (np.asarray(a) for a in runs(*args, reach))
    ras = _rasteriser(window)(*args)
    full_flat, full_cls, full_r = np.asarray(ras.flat), np.asarray(ras.klass), np.asarray(ras.r)
    D, H, W = GRID.shape
    assert need.max() <= run_bound_3d(window) and len(set(need.tolist())) > 10
    n_cells = 0
    for b in range(len(x)):
        ok = full_flat[b] < D * H * W
        order = np.argsort(full_flat[b][ok])
        want = [a[b][ok][order] for a in (full_flat, full_cls, full_r)]
        live = np.arange(flat.shape[1]) < need[b]  # runs past the beam's last hold none of its cells
        assert not ((flat[b] < D * H * W) & ~live[:, None]).any(), f"beam {b}: a run past its last touches cells"
        ok = flat[b] < D * H * W
        order = np.argsort(flat[b][ok])
        got = [a[b][ok][order] for a in (flat, cls, rr)]
        assert len(np.unique(got[0])) == len(got[0]), f"beam {b}: a cell in two runs"
        np.testing.assert_array_equal(got[0], want[0], err_msg=f"beam {b}: the runs hold other cells than the window")
        np.testing.assert_array_equal(got[1], want[1], err_msg=f"beam {b}: a cell's class differs")
        np.testing.assert_allclose(got[2], want[2], atol=1e-6, err_msg=f"beam {b}: a cell's range differs")
        n_cells += len(want[0])
    assert n_cells > 300  # the beams really touched the grid
    # the runs' cells against the window's: every beam evaluates fewer, the mean far fewer
    assert need.max() * window.n_v <= window.size and need.mean() * window.n_v < 0.5 * window.size


@pytest.mark.parametrize("kw, match", [
    (dict(resolution=0.0), "resolution"), (dict(max_range=-1.0), "max_range"),
    (dict(max_fov=0.0), "max_fov must"), (dict(max_fov_v=4.0), "max_fov_v"),
    (dict(max_band=-0.1), "max_band"), (dict(max_tilt=1.2), "max_tilt"),
    (dict(max_fov=math.radians(120)), "too wide"), (dict(run_multiple=0), "run_multiple"),
    (dict(run_multiple=2.5), "run_multiple"),
])
def test_cone_window_3d_rejects_bad_arguments(kw, match):
    args = dict(resolution=0.1, max_range=2.0, max_fov=0.3, max_fov_v=0.1, max_band=0.1, max_tilt=None)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        cone_window_3d(**args)


def test_all_tilts_is_the_cube_diagonal():
    assert math.isclose(math.cos(ALL_TILTS), 1 / math.sqrt(3))


def test_run_multiple_rounds_the_runs_up_and_keeps_the_rest():
    base = cone_window_3d(0.1, 10.0, math.radians(20), math.radians(1.8), 0.15, math.radians(30))
    wide = cone_window_3d(0.1, 10.0, math.radians(20), math.radians(1.8), 0.15, math.radians(30), run_multiple=4)
    assert wide.n_v % 4 == 0 and base.n_v <= wide.n_v < base.n_v + 4
    assert (wide.n_u, wide.n_w, wide.reach) == (base.n_u, base.n_w, base.reach)


def test_crop_runs_3d_reads_only_the_used_layouts():
    """With ``used``, a layout not flagged is left out: the fold equals the full fold of the
    buffer with that layout zeroed, and ``into`` is applied to the sum (all 8 cases)."""
    window = cone_window_3d(RES, 0.5, 0.3, 0.1, 0.1)
    n = run_buffer_size_3d(GRID, window)
    D, H, W = GRID.shape
    p = window.pad
    ends = np.cumsum([D * H * (W + 2 * p), D * W * (H + 2 * p), H * W * (D + 2 * p)])
    full = jax.jit(lambda b: crop_runs_3d(GRID, window, b))
    part = jax.jit(lambda b, u: crop_runs_3d(GRID, window, b, u, into=lambda a: a * 2.0))
    for mask in range(8):
        buf = np.random.default_rng(mask).normal(size=n).astype(np.float32)
        used = np.array([mask >> i & 1 for i in range(3)], bool)
        zeroed = buf.copy()
        for i, (a, b) in enumerate(zip([0, *ends[:2]], ends)):
            if not used[i]:
                zeroed[a:b] = 0.0
        np.testing.assert_allclose(np.asarray(part(jnp.asarray(buf), jnp.asarray(used))),
                                   np.asarray(full(jnp.asarray(zeroed))) * 2.0, rtol=1e-6, atol=1e-6)
