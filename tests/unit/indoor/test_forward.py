"""The forward sensor model and its maximum-likelihood mapper (:mod:`jaxfusion.indoor.forward`)."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfusion.codes import IGNORED, NO_ECHO, TOO_CLOSE
from jaxfusion.core.beams import classify_readings, make_beams
from jaxfusion.core.grid import make_grid
from jaxfusion.core.models import ForouherGaussian
from jaxfusion.core.update import apply_sequential, beam_updates, expit, make_config
from jaxfusion.indoor import forward as F
from jaxfusion.replay.forward import pad_readings

FOV = math.radians(35.0)


def _corridor(res=0.05):
    """A 3 x 2 m grid with a wall one cell thick along y = 1.5 m (Thrun's Fig. 1 corridor side)."""
    grid = make_grid((0.0, 0.0), res, (40, 60))
    truth = np.zeros(grid.shape, bool)
    truth[int(1.5 / res), :] = True
    return grid, truth


def _cast(model, grid, truth, x, y, yaw, max_range=3.0):
    """Noise-free reading: the first truth cell over the fan's rays (the simulator's rule)."""
    fan = F.fan_cells(model, grid, jnp.float32(x), jnp.float32(y), jnp.float32(yaw), jnp.float32(FOV))
    cell, valid, r = np.asarray(fan.cell), np.asarray(fan.valid), np.asarray(fan.r)
    # the raw cells, repeats included: a repeat cannot be the first hit of its ray anyway
    hit = truth.reshape(-1)[cell] & valid
    first = np.where(hit.any(axis=1), np.argmax(hit, axis=1), -1)
    rs = [r[k] for k in first if k >= 0]
    return min(rs) if rs and min(rs) < max_range else np.inf


def _readings(model, grid, truth):
    xs, ys, yaws, rs = [], [], [], []
    for x in np.arange(0.3, 2.5, 0.1):
        for yaw in (math.radians(90.0), math.radians(30.0), math.radians(150.0)):
            xs.append(x), ys.append(1.0), yaws.append(yaw)
            rs.append(_cast(model, grid, truth, x, 1.0, yaw))
    return make_beams(xs, ys, yaws, np.array(rs, np.float32), min_range=0.03, max_range=3.0, fov=FOV)


def _inverse_map(grid, beams):
    model = ForouherGaussian(sigma_r=0.04, band_sigmas=2.0)
    cfg = make_config(grid.resolution, 3.0, FOV, model)
    upd = beam_updates(cfg, grid, model, beams)
    return np.asarray(expit(apply_sequential(cfg, grid, jnp.zeros(grid.shape), upd)))


@pytest.mark.slow
@pytest.mark.parametrize("orientation", F.ORIENTATIONS)
def test_forward_map_recovers_corridor_where_inverse_model_conflicts(orientation):
    grid, truth = _corridor()
    model = F.forward_model(n_rays=15, step=0.05, sigma=0.03)
    beams = _readings(model, grid, truth)
    inv = _inverse_map(grid, beams)
    corridor = np.zeros(grid.shape, bool)
    corridor[int(1.05 / 0.05):int(1.4 / 0.05), :] = True  # free space between the sensors and the wall
    inv_fp = int((inv > 0.6)[corridor].sum())
    assert inv_fp > 0  # the angled cones paint their short arcs into the corridor
    # whole fans (one length class: a third of the compilation of cut ones, the same property)
    fit = F.forward_map(grid, beams, inv, model=model, orientation=orientation, cut_sigmas=None)
    assert all(r == 0 for r in fit.result)  # every occupancy solve converges, fixed or latent normals
    if orientation == "latent":  # the ascent ended on its own test, before its round limit
        assert 1 <= len(fit.normal_moves) == len(fit.result) < 8
    assert fit.log_likelihood[-1] > fit.log_likelihood[0]
    # the posterior rises in the first round and never falls (a later round may start at its optimum)
    assert len(fit.log_posterior) == len(fit.result) and fit.log_posterior[0][1] > fit.log_posterior[0][0]
    assert all(b >= a for a, b in fit.log_posterior)
    occ = np.asarray(fit.occupied)
    assert int(occ[corridor].sum()) == 0
    seen = truth & np.asarray(fit.known)
    seen[:, :4] = seen[:, -4:] = False
    near = occ | np.roll(occ, 1, axis=1) | np.roll(occ, -1, axis=1)
    assert near[seen].mean() >= 0.9


def _np_likelihood(model, grid, logits, tensor, x, y, yaw, fov, z, rmin, rmax):
    """Slow reference of :func:`F.reading_log_likelihood` with explicit loops."""
    h, w = grid.shape
    res, ox, oy = grid.resolution, float(grid.origin[0]), float(grid.origin[1])
    nr, nk = model.n_rays, model.n_samples
    fr = np.linspace(-0.5, 0.5, nr) if nr > 1 else np.zeros(1)
    r = (np.arange(nk) + 0.5) * model.step
    cells = np.full((nr, nk), -1)
    for b in range(nr):
        a = yaw + fr[b] * fov
        for k in range(nk):
            ix = int(np.floor((x + math.cos(a) * r[k] - ox) / res))
            iy = int(np.floor((y + math.sin(a) * r[k] - oy) / res))
            if 0 <= ix < w and 0 <= iy < h:
                cells[b, k] = iy * w + ix
    sig, lam = float(model.sigma), float(model.lambda_short)
    wh, ws, wm, wr = (float(v) for v in (model.w_hit, model.w_short, model.w_max, model.w_rand))
    cmax = math.cos(float(model.max_incidence))
    d = np.zeros((nr, nk))
    for b in range(nr):
        a = yaw + fr[b] * fov
        dx, dy = math.cos(a), math.sin(a)
        for k in range(nk):
            c = cells[b, k]
            if c < 0 or (k > 0 and cells[b, k - 1] == c) or (b > 0 and cells[b - 1, k] == c):
                continue
            jxx, jxy, jyy = tensor[:, c]
            lmax = 0.5 * (jxx + jyy) + math.sqrt((0.5 * (jxx - jyy)) ** 2 + jxy ** 2)
            c2 = (dx * dx * jxx + 2 * dx * dy * jxy + dy * dy * jyy) / lmax if lmax > 1e-6 else 1.0
            cos_inc = math.sqrt(min(max(c2, 0.0), 1.0) + 1e-12)
            det = float(model.p_detect) / (1 + math.exp(-(cos_inc - cmax) / float(model.incidence_width)))
            d[b, k] = min(det / (1 + math.exp(-logits[c])), 1 - 1e-6)
    kind = int(classify_readings(jnp.float32(z), rmin, rmax)[0])
    if kind == IGNORED:
        return 0.0
    from scipy.stats import norm

    def p_given(rk):
        if kind == NO_ECHO:
            return wm + wh * norm.sf((rmax - rk) / sig)
        if kind == TOO_CLOSE:
            short = (1 - math.exp(-lam * min(rmin, rk))) / (1 - math.exp(-lam * rk))
            return wh * norm.cdf((rmin - rk) / sig) + ws * short + wr * rmin / rmax
        short = lam * math.exp(-lam * z) / (1 - math.exp(-lam * rk)) if z < rk else 0.0
        return wh * norm.pdf(z, rk, sig) + ws * short + wr / rmax

    p_none = 1 - wr if kind == NO_ECHO else (wr * rmin / rmax if kind == TOO_CLOSE else wr / rmax)
    total, free = 0.0, 1.0
    for k in range(nk):
        q = 1 - np.prod(1 - d[:, k])
        total += free * q * p_given(r[k])
        free *= 1 - q
    return math.log(total + free * p_none)


def _random_map(grid, seed):
    rng = np.random.default_rng(seed)
    logits = rng.normal(-3.0, 2.0, grid.shape).astype(np.float32)
    tensor = F.structure_tensor(jax.nn.sigmoid(jnp.asarray(logits)))
    return jnp.asarray(logits.reshape(-1)), tensor.reshape(3, -1)


def _some_beams():
    return make_beams([0.51, 0.61, 1.01, 0.41, 0.81], [0.52, 1.02, 0.31, 0.71, 0.91], [0.3, -0.5, 1.8, 0.05, 2.5],
                      np.array([0.6, np.inf, 0.45, -np.inf, np.nan], np.float32), min_range=0.03, max_range=1.0,
                      fov=FOV)


@pytest.mark.slow  # over 5 s on 2 loaded cores (compilation)
def test_likelihood_matches_numpy_reference_under_jit_and_vmap():
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=7)
    logits, tensor = _random_map(grid, 0)
    beams = _some_beams()
    got = np.asarray(F.log_likelihoods_jit(model, grid, logits, tensor, beams))
    ref = [_np_likelihood(model, grid, np.asarray(logits), np.asarray(tensor), float(beams.x[i]), float(beams.y[i]),
                          float(beams.yaw[i]), FOV, float(beams.range[i]), 0.03, 1.0) for i in range(beams.n)]
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=2e-4)
    assert got[-1] == 0.0  # the NaN reading carries no weight


@pytest.mark.slow  # over 5 s on 2 loaded cores (compilation)
@pytest.mark.parametrize("fan", F.FANS)
def test_batched_likelihood_equals_per_reading(fan):
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=7, fan=fan)
    logits, tensor = _random_map(grid, 1)
    beams = _some_beams()
    batched = np.asarray(F.log_likelihoods_jit(model, grid, logits, tensor, beams))
    one = jax.jit(lambda b: F.reading_log_likelihood(model, grid, logits, tensor, b.x, b.y, b.yaw, b.fov, b.range,
                                                     b.min_range, b.max_range))
    for i in range(beams.n):
        bi = jax.tree_util.tree_map(lambda a, i=i: a[i], beams)
        np.testing.assert_allclose(batched[i], float(one(bi)), rtol=1e-6, atol=1e-6)
    assert np.all(np.isfinite(batched))


@pytest.mark.slow  # over 5 s on 2 loaded cores (compilation)
@pytest.mark.parametrize("fan", F.FANS)
def test_gradient_matches_finite_differences_in_float64(fan):
    jax.config.update("jax_enable_x64", True)
    try:
        grid = make_grid((0.0, 0.0), 0.05, (30, 30))
        model = F.forward_model(max_range=1.0, step=0.05, n_rays=7, fan=fan)
        model = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), model)
        logits, tensor = _random_map(grid, 2)
        logits, tensor = jnp.asarray(logits, jnp.float64), jnp.asarray(tensor, jnp.float64)
        beams = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), _some_beams())
        f = jax.jit(lambda L: jnp.sum(F.log_likelihoods(model, grid, L, tensor, beams)))
        g = np.asarray(jax.grad(f)(logits))
        cells = np.argsort(-np.abs(g))[:8]
        assert np.abs(g[cells[0]]) > 1e-3
        for c in cells:
            e = jnp.zeros_like(logits).at[c].set(1e-5)
            fd = (float(f(logits + e)) - float(f(logits - e))) / 2e-5
            np.testing.assert_allclose(g[c], fd, rtol=1e-5, atol=1e-7)
    finally:
        jax.config.update("jax_enable_x64", False)


def test_incidence_cos_reads_the_normal_of_a_straight_wall():
    p = np.zeros((20, 20), np.float32)
    p[10, :] = 1.0  # a wall along x: normal along y
    t = F.structure_tensor(jnp.asarray(p))
    c = t[:, 10, 10]
    np.testing.assert_allclose(float(F.incidence_cos(c, 0.0, 1.0)), 1.0, atol=1e-3)
    np.testing.assert_allclose(float(F.incidence_cos(c, 1.0, 0.0)), 0.0, atol=1e-3)
    a = math.radians(60.0)
    np.testing.assert_allclose(float(F.incidence_cos(c, math.cos(a), math.sin(a))), math.sin(a), atol=1e-3)
    assert float(F.incidence_cos(jnp.zeros(3), 1.0, 0.0)) == pytest.approx(1.0)  # no structure: diffuse


def test_specular_cells_do_not_block_a_reading():
    model = F.forward_model(max_incidence=math.radians(50.0))
    assert float(F.detection(model, math.cos(math.radians(70.0)))) < 1e-2 * float(model.p_detect)
    assert float(F.detection(model, 1.0)) == pytest.approx(float(model.p_detect), rel=1e-2)


@pytest.mark.parametrize("kw, match", [({"sigma": 0.0}, "sigma"), ({"n_rays": 0}, "n_rays"),
                                       ({"fan": "all"}, "fan"), ({"max_incidence": 2.0}, "max_incidence"),
                                       ({"p_detect": 1.5}, "p_detect")])
def test_forward_model_rejects_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        F.forward_model(**kw)


def test_fit_rejects_maps_of_the_wrong_shape():
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=5)
    with pytest.raises(ValueError, match="init_logits"):
        F.fit_forward_map(model, grid, _some_beams(), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="fixed"):
        F.fit_forward_map(model, grid, _some_beams(), np.zeros((30, 30)), fixed=np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="prior"):
        F.fit_forward_map(model, grid, _some_beams(), np.zeros((30, 30)), prior=1.0)


def test_length_classes_drop_ignored_readings_and_pad_with_ignored_ones():
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=7)
    beams = _some_beams()  # ranges 0.6, inf, 0.45, -inf, nan
    classes = F.length_classes(model, beams, cut_sigmas=5.0, n_classes=4, pad=4)
    kept = np.concatenate([np.asarray(b.range) for _, b in classes])
    assert np.sum(~np.isnan(kept)) == 4  # the NaN reading is left out, every other kept once
    assert all(np.asarray(b.range).shape[0] % 4 == 0 for _, b in classes)
    by_len = {m.n_samples: np.asarray(b.range) for m, b in classes}
    assert np.isinf(by_len[model.n_samples]).any()  # no echo: the whole fan
    for n, r in by_len.items():
        hits = r[np.isfinite(r)]
        assert np.all(hits + 5 * 0.03 + 0.05 <= n * 0.05 + 1e-6)  # each hit's fan reaches past the cut
    (one,) = F.length_classes(model, beams, cut_sigmas=None, pad=1)
    assert one[0].n_samples == model.n_samples and np.asarray(one[1].range).shape[0] == 4


def test_a_cut_fan_scores_a_reading_as_the_whole_fan_when_the_cone_past_it_is_empty():
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=7)
    logits, tensor = _random_map(grid, 3)
    yy, xx = np.mgrid[0:30, 0:30] * 0.05 + 0.025
    for x, y, yaw, z in ((0.51, 0.52, 0.3, 0.3), (0.61, 0.41, 1.2, 0.45)):
        beams = make_beams([x], [y], [yaw], np.array([z], np.float32), min_range=0.03, max_range=1.0, fov=FOV)
        far = np.hypot(xx - x, yy - y) > z + 5 * 0.03 + 0.05 + 0.05  # past the cut (and its rounding)
        L = jnp.where(jnp.asarray(far.reshape(-1)), -40.0, logits)
        whole = float(F.log_likelihoods_jit(model, grid, L, tensor, beams)[0])
        ((m, b),) = F.length_classes(model, beams, pad=1)
        assert m.n_samples < model.n_samples
        cut = float(F.log_likelihoods_jit(m, grid, L, tensor, b)[0])
        np.testing.assert_allclose(cut, whole, rtol=1e-5, atol=1e-5)
        # and with the map past the cut left as it was, the two differ: the cut is a real cut
        assert float(F.log_likelihoods_jit(m, grid, logits, tensor, b)[0]) != float(
            F.log_likelihoods_jit(model, grid, logits, tensor, beams)[0])


@settings(max_examples=200, deadline=None)
@given(n=st.integers(0, 10**6), unit=st.integers(1, 2048))
def test_shape_buckets_hold_n_waste_at_most_a_quarter_and_come_from_a_short_ladder(n, unit):
    b = F._bucket(n, unit)
    assert b % unit == 0 and b >= max(n, 1) and b >= unit
    assert b <= max(4 * unit, 1.25 * -(-n // unit) * unit)
    # a ladder: 4 sizes per doubling, so the sizes up to n number O(log n)
    assert len({F._bucket(m, unit) for m in range(0, n + 1, max(1, n // 500))}) <= 4 * (n // unit + 1).bit_length() + 4


def test_logs_of_other_lengths_mostly_reuse_the_fits_static_shapes():
    """50 logs of 300-1280 readings (padded as replay pads them): the length classes' padded sizes (the fit's static shapes)
    repeat: fewer than half as many compilations as logs (with plain padding, one per log)."""
    rng = np.random.default_rng(3)
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=7)
    n = 1300
    x, y, yaw = rng.uniform(0.4, 1.1, n), rng.uniform(0.4, 1.1, n), rng.uniform(-3, 3, n)
    r = rng.uniform(0.1, 0.9, n).astype(np.float32)
    laddered, plain = set(), set()
    for m in range(300, 1300, 20):
        beams = pad_readings(make_beams(x[:m], y[:m], yaw[:m], r[:m], min_range=0.03, max_range=1.0, fov=FOV))
        classes = F.length_classes(model, beams)
        laddered.add(tuple(sorted((c.n_samples, np.asarray(b.range).shape[0]) for c, b in classes)))
        plain.add(tuple(sorted((c.n_samples, int(np.sum(~np.isnan(np.asarray(b.range))))) for c, b in classes)))
    assert len(plain) == 50 and len(laddered) <= 25


def test_latent_detection_equals_the_structure_tensors_at_the_tensors_own_normal():
    """A latent normal set to the structure tensor's main eigenvector gives the fixed-normal
    detection terms, for every bearing of the fan and from either side of the surface."""
    grid = make_grid((0.0, 0.0), 0.05, (20, 20))
    model = F.forward_model(max_range=0.8, step=0.05, n_rays=7)
    p = np.zeros((20, 20), np.float32)
    p[10, :] = 1.0
    p[:, 4] = 1.0  # a second wall across it: a corner where the two differ (left out below)

    @jax.jit  # as the fit runs them (op by op it took minutes on 2 loaded cores)
    def detections(p, y, yaw):
        tensor = F.structure_tensor(p).reshape(3, -1)
        theta = F.orientation_from_tensor(tensor)
        pre = F.prepare_reading(model, grid, tensor, jnp.float32(0.7), y, yaw, jnp.float32(FOV), jnp.float32(0.4),
                                0.03, 0.8)
        lat = F.latent_detection(model, pre, jnp.cos(2 * theta)[pre.cell], jnp.sin(2 * theta)[pre.cell])
        return tensor, pre, lat

    for y, yaw in ((0.2, 1.2),):
        tensor, pre, lat = detections(jnp.asarray(p), jnp.float32(y), jnp.float32(yaw))
        structured = np.asarray(tensor[0] + tensor[2]) > 1e-3  # where the tensor has no structure it is diffuse
        lat = np.asarray(lat)
        ix = np.asarray(pre.cell) % 20
        far = np.asarray(pre.valid) & (np.abs(ix - 4) > 4) & structured[np.asarray(pre.cell)]  # one normal
        assert far.sum() > 10
        np.testing.assert_allclose(lat[far], np.asarray(pre.det)[far], atol=2e-3)
        assert np.all(lat[~np.asarray(pre.valid)] == 0)


def test_fit_rejects_an_unknown_orientation_mode():
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    model = F.forward_model(max_range=1.0, step=0.05, n_rays=5)
    with pytest.raises(ValueError, match="orientation"):
        F.fit_forward_map(model, grid, _some_beams(), np.zeros((30, 30)), orientation="tensor")


def _corner():
    """A wall along y = 0.1 m and a pane at right angles to it (x = 0.5 m, up to y = 0.85 m),
    seen from the east at 0.8 m, as scenario 2's robot sees its pane: a concave corner."""
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    truth = np.zeros(grid.shape, bool)
    truth[2, :] = True
    truth[2:17, 10] = True
    model = F.forward_model(max_range=1.5, step=0.05, n_rays=15)
    xs, ys, yaws, rs = [], [], [], []
    for y in np.arange(0.35, 0.6, 0.05):
        for yaw in np.radians([165.0, 180.0, 195.0, 210.0]):
            xs.append(1.3), ys.append(y), yaws.append(yaw)
            rs.append(_cast(model, grid, truth, 1.3, y, yaw, max_range=1.5))
    beams = make_beams(xs, ys, yaws, np.array(rs, np.float32), min_range=0.03, max_range=1.5, fov=FOV)
    return grid, truth, model, beams


@pytest.mark.slow  # over 5 s on 2 loaded cores (compilation)
def test_a_first_echo_sensor_tells_nothing_about_the_inside_of_a_concave_corner():
    grid, truth, model, beams = _corner()
    logits = jnp.asarray(np.where(truth, 4.0, -4.0).reshape(-1), jnp.float32)
    tensor = F.structure_tensor(jnp.asarray(truth, jnp.float32)).reshape(3, -1)
    inf = np.asarray(eqx.filter_jit(F.data_influence)(model, grid, logits, tensor, beams)).reshape(30, 30)
    assert inf[9, 10] > 0.5  # the pane cell the cones meet head-on: its echo
    assert inf[9, 16] > 0.5  # a free cell in front of it: the cones look through it
    # the pane's last cell at the wall is never the nearest surface of a cone, and no cone looks
    # through it before its echo: what is left is the short-reading term behind the echoes
    assert inf[3, 10] < 0.1 * inf[9, 10]


@pytest.mark.slow  # two fits of one shape (one L-BFGS compilation): over 5 s
def test_cells_the_readings_leave_to_the_prior_are_unknown_or_taken_from_the_inverse_map():
    grid, truth, model, beams = _corner()
    init = np.where(truth, 2.0, -2.0).astype(np.float32)  # an inverse map that has the corner
    p = 1.0 / (1.0 + np.exp(-init))
    # whole fans: one length class, a third of the cut fans' compilation; the corner is as silent
    fit = F.forward_map(grid, beams, p, model=model, rounds=1, cut_sigmas=None)
    dec, known, occ = (np.asarray(a) for a in (fit.prior_decided, fit.known, fit.occupied))
    assert dec[3, 10] and not occ[3, 10] and not known[3, 10]  # left to the prior: free, not known
    assert occ[9, 10] and known[9, 10] and not dec[9, 10]
    fb = F.forward_map(grid, beams, p, model=model, rounds=1, cut_sigmas=None, fallback_occupied=truth)
    focc, fknown = np.asarray(fb.occupied), np.asarray(fb.known)
    assert focc[3, 10] and fknown[3, 10]  # the inverse map's state, and known (counted as observed)
    np.testing.assert_array_equal(focc[~dec], occ[~dec])  # the readings' cells untouched
    with pytest.raises(ValueError, match="fallback_occupied"):
        F.forward_map(grid, beams, p, model=model, fallback_occupied=np.zeros((2, 2), bool))


def test_the_glass_pane_experiments_forward_kinds_fall_back_on_their_own_inverse_map():
    from jaxfusion.eval import glass_panes as G

    us, fused = np.zeros((2, 2), bool), np.ones((2, 2), bool)
    inv = {"ultrasound_occupied": us, "fused_occupied": fused}
    s = dict(G.SETTINGS)
    assert s["forward_fallback"] == "auto"
    for fb in ("auto", "band", "inverse"):
        assert G._fallback("forward", dict(s, forward_fallback=fb), inv) is us
        assert G._fallback("forward_fused", dict(s, forward_fallback=fb), inv) is fused
    with pytest.raises(ValueError, match="forward_fused's inverse fallback needs the gate's fused map"):
        G._fallback("forward_fused", s, {"ultrasound_occupied": us})  # never the ultrasound layer instead
    assert G._fallback("forward", dict(s, forward_fallback="prior"), inv) is None
    with pytest.raises(ValueError, match=r"fallback must be one of \('auto', 'band', 'inverse', 'prior'\), got 'both'"):
        G.run_scenario_maps("scenario1", settings={"forward_fallback": "both"}, kinds=("forward",))
    # what each kind's fit gets: "auto" is the band (2 sigma_r of the default two-Gaussian model)
    # on the gate's map where the camera holds cells, the inverse map's every cell otherwise
    cam = np.zeros((2, 2), bool)
    assert G._fallback_args("forward_fused", s, inv, cam | True, None, 3.0) == ("band", fused, pytest.approx(0.08))
    assert G._fallback_args("forward_fused", s, inv, cam, None, 3.0) == ("inverse", fused, None)  # saw nothing
    assert G._fallback_args("forward", s, inv, cam | True, None, 3.0) == ("inverse", us, None)  # camera ignored
    wide = ForouherGaussian(sigma_r=0.05, band_sigmas=3.0)
    assert G._fallback_args("forward", dict(s, forward_fallback="band"), inv, None, wide, 3.0)[2] == pytest.approx(0.15)
    assert G._fallback_args("forward_fused", dict(s, forward_fallback="prior"), inv, cam | True, None, 3.0) == \
        ("prior", None, None)


def test_fallback_for_resolves_auto_by_whether_camera_cells_are_held_fixed():
    from jaxfusion.indoor import defaults as D

    assert F.FALLBACKS == D.FORWARD_FALLBACKS
    assert F.fallback_for("auto", None) == D.FORWARD_FALLBACK_ULTRASOUND == "inverse"
    assert F.fallback_for("auto", np.zeros((3, 3), bool)) == "inverse"
    assert F.fallback_for("auto", np.eye(3, dtype=bool)) == D.FORWARD_FALLBACK_FUSED == "band"
    for fb in ("band", "inverse", "prior"):
        assert F.fallback_for(fb, np.eye(3, dtype=bool)) == fb and F.fallback_for(fb, None) == fb
    with pytest.raises(ValueError, match="fallback must be one of"):
        F.fallback_for("nearest", None)


def test_resolve_fallback_gives_forward_map_the_map_and_the_reach_of_each_setting():
    occ, cam = np.eye(3, dtype=bool), np.eye(3, dtype=bool)
    model = ForouherGaussian()  # sigma_r 0.04, two sigmas: a band of 0.08 m
    assert F.resolve_fallback("auto", cam, occ, model, 3.0, 0.03) == ("band", occ, pytest.approx(0.08))
    assert F.resolve_fallback("auto", None, occ, None, 3.0, 0.03) == ("inverse", occ, None)
    assert F.resolve_fallback("inverse", cam, occ, None, 3.0, 0.03) == ("inverse", occ, None)
    assert F.resolve_fallback("prior", cam, occ, model, 3.0, 0.03) == ("prior", None, None)
    assert F.resolve_fallback("auto", cam, None, model, 3.0, 0.03) == ("prior", None, None)  # no map to take
    with pytest.raises(ValueError, match="the band fallback needs inverse_model"):
        F.resolve_fallback("band", None, occ, None, 3.0, 0.03)
    with pytest.raises(ValueError, match="fallback must be one of"):
        F.resolve_fallback("nearest", None, None, None, 3.0, 0.03)  # checked even with no map


def _fit_of(occupied, prior_decided):
    """A :class:`ForwardFit` with the given occupied and prior-decided cells (what
    :func:`F.fallback_cells` reads) and placeholders elsewhere."""
    z = jnp.zeros(occupied.shape, jnp.float32)
    return F.ForwardFit(logits=z, prob=z, occupied=jnp.asarray(occupied), known=jnp.asarray(~prior_decided),
                        result=(0,), steps=(1,), log_likelihood=(0.0,), log_posterior=((0.0, 0.0),), seconds=0.0,
                        normal=z, influence=z, prior_decided=jnp.asarray(prior_decided))


def test_the_fallback_paints_the_inverse_map_only_within_its_band_of_a_surface_the_readings_decided():
    """Scenario 2's free pane end: the readings decide the pane (a column of cells), but leave
    to the prior both the cells beside it and the inverse model's arc past its end (no reading
    looks through either).  Within the band (0.08 m, 2.67 cells of 0.03 m) of the decided pane
    the fallback takes the inverse map's state; the arc farther out stays free and not known.
    With no reach (the old fallback) the arc is painted and the pane grows past its end."""
    res = 0.03
    occ = np.zeros((20, 20), bool)
    occ[0:10, 5] = True  # the pane the readings decided, rows 0-9
    dec = np.zeros_like(occ)
    dec[:, 2:14] = ~occ[:, 2:14]  # everything around it is left to the prior
    inverse = occ.copy()
    inverse[0:10, 4] = True  # the inverse model's mark beside the pane (its thickness)
    arc = [(10 + i, 6 + i) for i in range(6)]  # its arc past the pane's end, diagonally away
    for r, c in arc:
        inverse[r, c] = True
    fit = _fit_of(occ, dec)
    near = F.fallback_cells(fit, res, 0.08)
    assert near[0:10, 4].all()  # beside the decided pane: within the band
    assert near[10, 6] and not near[11, 7]  # the arc's first cell (1.4 cells away) and its second (2.8)
    assert not near[occ].any()  # decided cells are never the fallback's
    np.testing.assert_array_equal(F.fallback_cells(fit, res, None), dec)  # no reach: every one
    assert not F.fallback_cells(fit, res, 0.0).any()  # a zero band: none (the prior fallback)
    with pytest.raises(ValueError, match="fallback_reach must be None or a finite number >= 0"):
        F.fallback_cells(fit, res, -0.01)
    with pytest.raises(ValueError, match="resolution must be > 0"):
        F.fallback_cells(fit, 0.0, 0.08)
    # through forward_map's own step after the fit (with_fallback): what the pane's extent becomes
    for reach, rows in ((0.08, 11), (None, 16)):
        cells = F.fallback_cells(fit, res, reach)
        got = F.with_fallback(fit, inverse, res, reach)
        painted = np.asarray(got.occupied)
        np.testing.assert_array_equal(painted, np.where(cells, inverse, np.asarray(fit.occupied)))
        np.testing.assert_array_equal(np.asarray(got.known), np.asarray(fit.known) | (cells & inverse))
        assert np.nonzero(painted.any(axis=1))[0].max() + 1 == rows
    with pytest.raises(ValueError, match=r"fallback_occupied must have shape \(\d+, \d+\), got \(3, 3\)"):
        F.with_fallback(fit, np.zeros((3, 3), bool), res, 0.08)


@given(seed=st.integers(0, 2**31 - 1), reach=st.floats(0.0, 15.0))  # past the map's sides too
@settings(max_examples=25, deadline=None)
def test_within_reach_matches_a_brute_force_distance_test(seed, reach):
    m = np.random.default_rng(seed).random((9, 11)) < 0.08
    got = F.within_reach(m, reach)
    iy, ix = np.nonzero(m)
    yy, xx = np.mgrid[0:9, 0:11]
    d2 = (yy[..., None] - iy) ** 2 + (xx[..., None] - ix) ** 2
    want = (d2 <= reach * reach + 1e-9).any(axis=-1) if iy.size else np.zeros_like(m)
    np.testing.assert_array_equal(got, want)


def test_within_reach_and_forward_map_reject_a_negative_reach():
    with pytest.raises(ValueError, match="reach_cells must be a finite number >= 0, got -1"):
        F.within_reach(np.zeros((3, 3), bool), -1)
    grid = make_grid((0.0, 0.0), 0.05, (30, 30))
    with pytest.raises(ValueError, match="fallback_reach must be None or a finite number >= 0 \\(m\\), got nan"):
        F.forward_map(grid, _some_beams(), np.full((30, 30), 0.5), fallback_reach=float("nan"))
    with pytest.raises(ValueError, match="fallback_reach needs fallback_occupied"):
        F.forward_map(grid, _some_beams(), np.full((30, 30), 0.5), fallback_reach=0.08)


@eqx.filter_jit
def _ll_and_detection_gradient(model, pe, det, pre):
    return jax.value_and_grad(lambda d: F._ll_of_occupancy(model, pe, d, pre))(det)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=10, deadline=None)
def test_one_samples_detection_moves_a_readings_log_likelihood_by_log_1_plus_g_times_the_change(seed):
    """What the latent normals' step relies on: a reading's likelihood is affine in any one
    sample's detection term, so ``log(1 + g D)`` (``g = d log p / d det``) is its exact change."""
    rng = np.random.default_rng(seed)
    model = F.forward_model(max_range=1.0, step=0.1, n_rays=4)  # the first-echo fan, the fit's
    r, k = model.n_rays, model.n_samples
    pe = jnp.asarray(rng.uniform(0.0, 1.0, (r, k)), jnp.float32)
    det = jnp.asarray(rng.uniform(0.0, 0.2, (r, k)), jnp.float32)
    pre = F.Prepared(cell=jnp.zeros((r, k), jnp.int32), det=det,
                     log_range=jnp.asarray(rng.normal(-2.0, 1.0, k), jnp.float32), log_none=jnp.float32(-3.0),
                     used=jnp.bool_(True), valid=jnp.ones((r, k), bool), c2=jnp.zeros(r), s2=jnp.zeros(r))
    ll, g = _ll_and_detection_gradient(model, pe, det, pre)
    b, j = int(rng.integers(r)), int(rng.integers(k))
    new = float(rng.uniform(0.0, 0.2))
    want = float(_ll_and_detection_gradient(model, pe, det.at[b, j].set(new), pre)[0] - ll)
    got = math.log(1.0 + float(g[b, j]) * (new - float(det[b, j])))
    assert abs(got - want) <= 2e-4 + 2e-3 * abs(want)


@pytest.mark.slow  # a latent fit's compilation: over 5 s
def test_a_cell_its_own_latent_normal_hides_is_not_left_to_the_prior():
    """Under latent normals the fit can turn a free cell's normal past the specular limit of
    every reading that looks through it; the readings then seem silent about it, but under its
    normal's prior centre they say it is free.  Such a cell is not ``prior_decided``, so the
    inverse fallback does not paint it; the concave corner, silent whatever its normal, is."""
    grid, truth, model, beams = _corner()
    p = 1.0 / (1.0 + np.exp(-np.where(truth, 2.0, -2.0)))
    everything = np.ones(grid.shape, bool)  # a fallback map that would paint every cell it is asked for
    fit = F.forward_map(grid, beams, p, model=model, orientation="latent", cut_sigmas=None,
                        fallback_occupied=everything)
    assert all(r == 0 for r in fit.result) and sum(fit.normal_moves) > 0
    logits = jnp.asarray(np.asarray(fit.logits).reshape(-1))
    under_fitted = np.asarray(eqx.filter_jit(F.data_influence)(model, grid, logits, F.normal_tensor(
        jnp.asarray(fit.normal).reshape(-1)), beams)).reshape(grid.shape)
    penalty = 0.5 * 0.01 * math.log(0.05 / 0.95) ** 2
    silent = np.asarray(fit.known) & (under_fitted * 0.45 < penalty)  # silent under the fitted normals alone
    dec, occ = np.asarray(fit.prior_decided), np.asarray(fit.occupied)
    hidden = silent & ~dec
    assert hidden.sum() >= 10  # the situation arises: cells hidden by their own normals ...
    assert not occ[hidden].any()  # ... stay free: the fallback did not paint them
    assert dec[3, 10] and occ[3, 10]  # the corner is still left to the prior, and takes the fallback's state
