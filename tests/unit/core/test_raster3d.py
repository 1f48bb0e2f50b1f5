"""3D pencil-beam rasterisation against a brute-force NumPy classification of the whole grid."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core.raster2d import beam_limits
from jaxfusion.core.raster3d import (
    ALL_TILTS,
    cone_segments_3d,
    cone_window_3d,
    rasterise_3d,
    scatter_runs_3d,
    segments_needed_3d,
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


def _check(x, y, z, yaw, pitch, fh, fv, r, window, vmapped=True):
    g = GRID
    D, H, W = g.shape
    kind, R = jf.classify_readings(jnp.asarray(r, jnp.float32), 0.02, RMAX)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    args = [f32(v) for v in (x, y, z, yaw, pitch, fh / 2, fv / 2)] + [R, jnp.full(len(x), BAND, jnp.float32), kind]
    fn = jax.jit(jax.vmap(lambda *a: rasterise_3d(window, g, *a, jnp.float32(RMAX))))
    ras = fn(*args)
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
    x, y, z, yaw, pitch, fh, fv, r = _beams(rng, 12, spread=0.2)
    kind, R = jf.classify_readings(jnp.asarray(r, jnp.float32), 0.02, RMAX)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    ras = jax.vmap(lambda *a: rasterise_3d(window, GRID, *a, jnp.float32(RMAX)))(
        *[f32(v) for v in (x, y, z, yaw, pitch, fh / 2, fv / 2)], R, jnp.full(12, BAND, jnp.float32), kind)
    vals = jnp.where(ras.klass > 0, ras.r, 0.0)
    got = np.asarray(jax.jit(lambda s, v: scatter_runs_3d(GRID, window, s, v))(ras.start, vals))
    want = np.zeros(GRID.shape).ravel()
    flat = np.asarray(ras.flat).ravel()
    ok = flat < want.size
    np.add.at(want, flat[ok], np.asarray(vals).ravel()[ok])
    np.testing.assert_allclose(got.ravel(), want, atol=1e-5)


def _cells(window, args):
    fn = jax.jit(jax.vmap(lambda *a: rasterise_3d(window, GRID, *a, jnp.float32(RMAX))))
    ras = fn(*args)
    return np.asarray(ras.flat), np.asarray(ras.klass)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@pytest.mark.parametrize("tilt", [None, math.radians(30)])
def test_each_segment_set_covers_the_beams_it_is_chosen_for(tilt):
    """The segments a beam's reach selects hold exactly the cells the whole window classifies
    (itself checked against brute force above), each once; the others hold none of them."""
    rng = np.random.default_rng(7)
    window = cone_window_3d(RES, RMAX, math.radians(40), math.radians(20), BAND, tilt)
    segs = cone_segments_3d(window, 12)
    assert len(segs) > 2 and segs[0].u_start == 0 and segs[-1].u_start + segs[-1].n_u == window.n_u
    assert all(a.u_start + a.n_u == b.u_start for a, b in zip(segs[:-1], segs[1:]))
    assert sum(s.size for s in segs) < window.size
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
    need = np.asarray(segments_needed_3d(segs, reach))
    assert need.min() >= 1 and need.max() <= len(segs) and len(set(need.tolist())) > 2
    full_flat, full_cls = _cells(window, args)
    per_seg = [_cells(sg, args) for sg in segs]
    D, H, W = GRID.shape
    n_cells = 0
    for b in range(len(x)):
        ok = full_flat[b] < D * H * W
        want = dict(zip(full_flat[b][ok].tolist(), full_cls[b][ok].tolist()))
        got = {}
        for s_i, (flat, cls) in enumerate(per_seg):
            ok = flat[b] < D * H * W
            cells = flat[b][ok].tolist()
            if s_i >= need[b]:
                assert not cells, f"beam {b}: segment {s_i} not chosen but touches {len(cells)} cells"
                continue
            for c, k in zip(cells, cls[b][ok].tolist()):
                assert c not in got, f"beam {b}: cell {c} in two segments"
                got[c] = k
        assert got == want, f"beam {b}: segments differ from the whole window"
        n_cells += len(want)
    assert n_cells > 300


@pytest.mark.parametrize("kw, match", [
    (dict(resolution=0.0), "resolution"), (dict(max_range=-1.0), "max_range"),
    (dict(max_fov=0.0), "max_fov must"), (dict(max_fov_v=4.0), "max_fov_v"),
    (dict(max_band=-0.1), "max_band"), (dict(max_tilt=1.2), "max_tilt"),
    (dict(max_fov=math.radians(120)), "too wide"),
])
def test_cone_window_3d_rejects_bad_arguments(kw, match):
    args = dict(resolution=0.1, max_range=2.0, max_fov=0.3, max_fov_v=0.1, max_band=0.1, max_tilt=None)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        cone_window_3d(**args)


def test_all_tilts_is_the_cube_diagonal():
    assert math.isclose(math.cos(ALL_TILTS), 1 / math.sqrt(3))
