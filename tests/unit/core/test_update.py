"""Log-odds updates: against the NumPy reference, batched vs sequential, invariants, errors."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxfusion as jf
from jaxfusion.core import update as core_update
from jaxfusion.reference.update_numpy import (
    forouher_prob_np,
    integrate_numpy,
    lee_prob_np,
    nav2_prob_np,
    textbook_prob_np,
)

RES = 0.05
FOV = math.radians(35)
GRID = jf.make_grid((0.0, 0.0), RES, (48, 60))

MODELS = {
    "nav2": (jf.Nav2RangeModel(),
             lambda r, t, R, h, m, c: np.clip(0.5 + (nav2_prob_np(r, t, R, h, RES) - 0.5) * c, 1e-4, 1 - 1e-4),
             lambda R: RES * R),
    "lee": (jf.LeeSonarModel(), lambda r, t, R, h, m, c: np.clip(lee_prob_np(r, t, R, h, m, c), 0.05, 0.95),
            lambda R: 0.15),
    "forouher": (jf.ForouherGaussian(), lambda r, t, R, h, m, c: np.clip(forouher_prob_np(r, t, R, m, c), 0.02, 0.98),
                 lambda R: 0.08),
    "textbook": (jf.TextbookModel(), lambda r, t, R, h, m, c: textbook_prob_np(m, c), lambda R: 0.05),
}


def _beams(rng, n, max_range=2.0):
    x = rng.uniform(-0.5, 3.5, n)
    y = rng.uniform(-0.5, 2.9, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.1, max_range, n)
    r[rng.random(n) < 0.1] = np.inf
    r[rng.random(n) < 0.05] = np.nan
    conf = rng.uniform(0.3, 1.0, n)
    b = jf.make_beams(x, y, yaw, r, min_range=0.02, max_range=max_range, fov=FOV, confidence=conf)
    dicts = [dict(x=x[i], y=y[i], yaw=yaw[i], range=r[i], min_range=0.02, max_range=max_range, fov=FOV,
                  confidence=conf[i]) for i in range(n)]
    return b, dicts


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("sequential", [False, True])
def test_integrate_matches_numpy_reference(name, sequential):
    model, model_np, band_np = MODELS[name]
    cfg = jf.make_config(RES, 2.0, FOV, model)
    rng = np.random.default_rng(11)
    beams, dicts = _beams(rng, 40)
    L0 = jf.empty_logodds(GRID)
    fn = jf.integrate_sequential if sequential else jf.integrate_batched
    got, counts = fn(cfg, GRID, model, beams, L0)
    want = integrate_numpy(np.zeros(GRID.shape), (0.0, 0.0), RES, dicts, model_np, band_np,
                           sequential=sequential, reach_margin=0.2)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-4)
    assert counts.hit + counts.no_echo + counts.ignored + counts.too_close == 40


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_batched_update_is_vmappable_over_maps():
    model = jf.Nav2RangeModel()
    cfg = jf.make_config(RES, 2.0, FOV, model)
    beams, _ = _beams(np.random.default_rng(2), 8)
    maps = jnp.stack([jf.empty_logodds(GRID), jnp.full(GRID.shape, 0.5, jnp.float32)])
    # under jit, as a user vmaps it (op by op, the eager vmap took minutes on 2 cores)
    f = jax.jit(jax.vmap(lambda L: core_update.apply_batched(cfg, GRID, L, core_update.beam_updates(cfg, GRID, model, beams))))
    out = f(maps)
    one, _ = jf.integrate_batched(cfg, GRID, model, beams, maps[1])
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(one), atol=5e-5)


@pytest.mark.slow  # 8-10 s on 2 cores (two compilations of each kernel): out of the fast subset
@pytest.mark.parametrize("fov", [FOV, math.radians(140)])
def test_one_pass_update_over_segments_equals_the_whole_window_update(fov):
    """The one-pass batched update evaluates only each beam's own cone (segments) where
    :func:`beam_updates` evaluates the whole window: same sums to float rounding, in narrow
    and wide cones, every heading, hits, no-echo and too-close readings."""
    model = jf.ForouherGaussian()
    cfg = jf.make_config(RES, 2.0, fov, model, clamp_min=-60.0, clamp_max=60.0)
    rng = np.random.default_rng(4)
    n = 300
    x, y = rng.uniform(-0.5, 3.5, n), rng.uniform(-0.5, 2.9, n)
    yaw, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.01, 2.0, n)
    r[rng.random(n) < 0.15] = np.inf
    beams = jf.make_beams(x, y, yaw, r, min_range=0.02, max_range=2.0, fov=rng.uniform(0.2, 1.0, n) * fov)
    L0 = jf.empty_logodds(GRID)
    whole = jax.jit(lambda b: core_update.apply_batched(cfg, GRID, L0, core_update.beam_updates(cfg, GRID, model, b)))
    got, _ = jf.integrate_batched(cfg, GRID, model, beams, L0)
    want = np.asarray(whole(beams))
    assert np.abs(want).max() > 5.0  # the beams overlap: the sums are not trivial
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5, rtol=1e-6)


_cfg_wide = jf.make_config(RES, 2.0, FOV, jf.LeeSonarModel(), clamp_min=-60.0, clamp_max=60.0)
_cfg_tight = jf.make_config(RES, 2.0, FOV, jf.LeeSonarModel())
_beam = st.tuples(st.floats(0.0, 3.0), st.floats(0.0, 2.4), st.floats(-3.2, 3.2),
                  st.one_of(st.floats(0.0, 2.5), st.sampled_from([np.inf, -np.inf, np.nan])),
                  st.floats(0.0, 1.0))


def _mk(bs):
    a = np.array(bs, dtype=np.float64)
    return jf.make_beams(a[:, 0], a[:, 1], a[:, 2], a[:, 3], min_range=0.02, max_range=2.0, fov=FOV,
                         confidence=a[:, 4])


@settings(max_examples=25, deadline=None)
@given(st.lists(_beam, min_size=6, max_size=6))
def test_batched_equals_sequential_when_no_clamp_is_reached(bs):
    beams = _mk(bs)
    m = jf.LeeSonarModel()
    L0 = jf.empty_logodds(GRID)
    a, ca = jf.integrate_batched(_cfg_wide, GRID, m, beams, L0)
    b, cb = jf.integrate_sequential(_cfg_wide, GRID, m, beams, L0)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    assert ca.as_dict() == cb.as_dict()


@settings(max_examples=25, deadline=None)
@given(st.lists(_beam, min_size=6, max_size=6), st.integers(1, 4))
def test_logodds_stay_finite_and_clamped(bs, repeats):
    beams = _mk(bs)
    m = jf.LeeSonarModel()
    L = jf.empty_logodds(GRID)
    for _ in range(repeats):
        L, _ = jf.integrate_sequential(_cfg_tight, GRID, m, beams, L)
        L2, _ = jf.integrate_batched(_cfg_tight, GRID, m, beams, L)
        for M in (L, L2):
            M = np.asarray(M)
            assert np.all(np.isfinite(M)) and M.min() >= -2.0 and M.max() <= 3.5


def test_ignored_readings_never_touch_the_map():
    m = jf.Nav2RangeModel()
    cfg = jf.make_config(RES, 2.0, FOV, m)
    beams = jf.make_beams([1.0] * 4, [1.0] * 4, [0.0, 1.0, 2.0, 3.0], [np.nan, 0.001, 5.0, np.nan],
                          min_range=0.02, max_range=2.0, fov=FOV)
    L0 = jf.empty_logodds(GRID)
    L, c = jf.integrate_batched(cfg, GRID, m, beams, L0)
    assert np.array_equal(np.asarray(L), np.asarray(L0))
    assert c.as_dict() == {"hit": 0, "no_echo": 0, "too_close": 0, "ignored": 4}


def test_no_echo_clears_out_to_max_range_and_too_close_only_marks():
    m = jf.TextbookModel()
    cfg = jf.make_config(RES, 2.0, FOV, m)
    L0 = jf.empty_logodds(GRID)
    L, _ = jf.integrate_batched(cfg, GRID, m, jf.make_beams([0.2], [1.225], [0.0], [np.inf], min_range=0.1,
                                                            max_range=2.0, fov=FOV), L0)
    row = np.asarray(L)[24]
    assert np.all(row[4:44] < 0) and np.all(row[44:] == 0) and row[:4].max() == 0  # cleared to 2.0 m, no marking
    L, _ = jf.integrate_batched(cfg, GRID, m, jf.make_beams([0.2], [1.225], [0.0], [-np.inf], min_range=0.1,
                                                            max_range=2.0, fov=FOV), L0)
    assert np.asarray(L).min() == 0.0 and np.asarray(L)[24, 5] > 0 and np.asarray(L)[24, 8] == 0  # marked at min_range only


def test_probability_logodds_conversions_never_give_nan_or_inf():
    p = jnp.asarray([0.0, 1.0, 0.5, jnp.nan, -1.0, 2.0, 1e-30], jnp.float32)
    l = jf.logit(p)
    assert bool(jnp.all(jnp.isfinite(l)))
    back = jf.expit(jnp.asarray([jnp.inf, -jnp.inf, jnp.nan, 0.0, 1e30], jnp.float32))
    assert bool(jnp.all(jnp.isfinite(back))) and float(back[3]) == 0.5
    np.testing.assert_allclose(np.asarray(jf.expit(jf.logit(jnp.asarray([0.1, 0.7], jnp.float32)))), [0.1, 0.7], rtol=1e-5)


@pytest.mark.parametrize("kwargs, match", [
    (dict(prior=1.0), r"prior must be a probability in \(0, 1\)"),
    (dict(clamp_min=1.0, clamp_max=1.0), "clamp_min must be < clamp_max"),
    (dict(prior=0.99), "outside the clamp"),
])
def test_make_config_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.make_config(RES, 2.0, FOV, jf.Nav2RangeModel(), **kwargs)


def test_integrate_rejects_bad_maps_and_beams_past_the_window():
    m = jf.Nav2RangeModel()
    cfg = jf.make_config(RES, 2.0, FOV, m)
    b = jf.make_beams([1.0], [1.0], [0.0], [1.0], min_range=0.02, max_range=2.0, fov=FOV)
    with pytest.raises(ValueError, match=r"logodds must have shape \(48, 60\)"):
        jf.integrate_batched(cfg, GRID, m, b, jnp.zeros((10, 10), jnp.float32))
    with pytest.raises(ValueError, match="logodds must be float32"):
        jf.integrate_batched(cfg, GRID, m, b, np.zeros(GRID.shape))
    far = jf.make_beams([1.0], [1.0], [0.0], [1.0], min_range=0.02, max_range=4.0, fov=FOV)
    with pytest.raises(ValueError, match="exceeds the window's reach"):
        jf.integrate_batched(cfg, GRID, m, far, jf.empty_logodds(GRID))
    wide = jf.make_beams([1.0], [1.0], [0.0], [1.0], min_range=0.02, max_range=2.0, fov=1.0)
    with pytest.raises(ValueError, match="exceeds the window's max_fov"):
        jf.integrate_batched(cfg, GRID, m, wide, jf.empty_logodds(GRID))
    with pytest.raises(ValueError, match="differs from the config"):
        jf.integrate_batched(cfg, jf.make_grid((0, 0), 0.1, (48, 60)), m, b, jf.empty_logodds(GRID))


def _hand_built(beams, field, values):
    """A raw Beams with one field replaced, as a caller that skips make_beams would build it."""
    import equinox as eqx

    return eqx.tree_at(lambda b: getattr(b, field), beams, jnp.asarray(values, jnp.float32))


@pytest.mark.parametrize("field", ["confidence", "x", "y", "yaw", "fov", "max_range", "min_range"])
@pytest.mark.parametrize("sequential", [False, True])
def test_a_hand_built_beam_with_a_non_finite_field_is_ignored_and_writes_no_nan(field, sequential):
    m = jf.ForouherGaussian()
    cfg = jf.make_config(RES, 2.0, FOV, m)
    good = jf.make_beams([1.0, 1.0], [1.2, 1.2], [0.0, 0.0], [1.0, 1.0], min_range=0.02, max_range=2.0, fov=FOV)
    vals = np.asarray(getattr(good, field)).copy()
    vals[0] = np.nan
    bad = _hand_built(good, field, vals)
    only = jax.tree_util.tree_map(lambda a: a[1:], good)
    f = jf.integrate_sequential if sequential else jf.integrate_batched
    L, c = f(cfg, GRID, m, bad, jf.empty_logodds(GRID))
    L1, _ = f(cfg, GRID, m, only, jf.empty_logodds(GRID))
    assert np.all(np.isfinite(np.asarray(L)))
    assert c.as_dict() == {"hit": 1, "no_echo": 0, "too_close": 0, "ignored": 1}
    # the ignored beam adds nothing: the map of the other beam alone (to float rounding, since
    # XLA compiles the two batch sizes differently)
    np.testing.assert_allclose(np.asarray(L), np.asarray(L1), atol=1e-6)


def test_sanitise_beams_clips_a_hand_built_confidence_into_the_unit_interval():
    good = jf.make_beams([1.0, 1.0], [1.2, 1.2], [0.0, 0.0], [1.0, 1.0], min_range=0.02, max_range=2.0, fov=FOV)
    kind, R, clean = jf.core.sanitise_beams(_hand_built(good, "confidence", [1.7, -0.2]))
    np.testing.assert_array_equal(np.asarray(clean.confidence), [1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(kind), [0, 0])


@pytest.mark.parametrize("sequential", [False, True])
def test_an_empty_batch_is_a_no_op(sequential):
    m = jf.Nav2RangeModel()
    cfg = jf.make_config(RES, 2.0, FOV, m)
    empty = jf.make_beams([], [], [], [], min_range=0.02, max_range=2.0, fov=FOV)
    L0 = jf.empty_logodds(GRID)
    f = jf.integrate_sequential if sequential else jf.integrate_batched
    L, c = f(cfg, GRID, m, empty, L0)
    np.testing.assert_array_equal(np.asarray(L), np.asarray(L0))
    assert c.as_dict() == {"hit": 0, "no_echo": 0, "too_close": 0, "ignored": 0}
