"""Sensor models against their formulas written out in NumPy, under jit and vmap."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.reference.update_numpy import forouher_prob_np, lee_prob_np, nav2_prob_np, textbook_prob_np

HALF = math.radians(17.5)
RES = 0.03


def _cells(seed, n=4000, R=1.5):
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.0, R + 0.3, n)
    theta = rng.uniform(0.0, HALF, n)
    return r, theta


def _jax_prob(model, r, theta, R, marking, conf=1.0):
    f = jax.jit(jax.vmap(lambda r, t, m: model.prob(r, jnp.square(t / HALF), t, jnp.float32(R),
                                                    jnp.float32(conf), m, RES)))
    return np.asarray(f(jnp.asarray(r, jnp.float32), jnp.asarray(theta, jnp.float32), jnp.asarray(marking)))


def test_nav2_model_matches_the_range_sensor_layer_formula():
    r, th = _cells(0)
    R = 1.5
    got = _jax_prob(jf.Nav2RangeModel(), r, th, R, np.abs(r - R) <= RES * R)
    want = nav2_prob_np(r, th, R, HALF, RES)
    np.testing.assert_allclose(got, np.clip(want, 1e-4, 1 - 1e-4), atol=2e-5)


def test_nav2_model_is_neutral_beyond_the_reading_and_peaks_at_it():
    m = jf.Nav2RangeModel()
    p = lambda r, t=0.0: float(m.prob(jnp.float32(r), jnp.float32((t / HALF) ** 2), jnp.float32(t), jnp.float32(1.0), jnp.float32(1.0), True, RES))  # noqa: E731
    assert p(1.2) == pytest.approx(0.5)
    assert p(1.0) > 0.5 > p(0.5)
    assert p(1.0, HALF) == pytest.approx(0.5, abs=1e-6)  # gamma = 0 on the edge


def test_lee_model_matches_equations_9_and_10():
    r, th = _cells(1)
    R = 1.5
    mark = np.abs(r - R) <= 0.15
    for conf in (1.0, 0.4):
        got = _jax_prob(jf.LeeSonarModel(), r, th, R, mark, conf)
        want = np.clip(lee_prob_np(r, th, R, HALF, mark, conf), 0.05, 0.95)
        np.testing.assert_allclose(got, want, atol=2e-6)


def test_lee_model_weak_evidence_pulls_toward_half():
    m = jf.LeeSonarModel()
    args = lambda conf, t: (jnp.float32(0.5), jnp.float32((t / HALF) ** 2), jnp.float32(t), jnp.float32(2.0), jnp.float32(conf), False, RES)  # noqa: E731
    strong = float(m.prob(*args(1.0, 0.0)))
    weak = float(m.prob(*args(0.1, 0.0)))
    edge = float(m.prob(*args(1.0, 0.999 * HALF)))
    assert strong < weak < 0.5 and abs(edge - 0.5) < 0.01


def test_forouher_model_matches_its_two_gaussians():
    r, th = _cells(2)
    R = 1.5
    mark = np.abs(r - R) <= 0.08
    got = _jax_prob(jf.ForouherGaussian(), r, th, R, mark)
    np.testing.assert_allclose(got, np.clip(forouher_prob_np(r, th, R, mark), 0.02, 0.98), atol=2e-6)


def test_textbook_model_is_two_constants():
    r, th = _cells(3)
    mark = r > 1.4
    got = _jax_prob(jf.TextbookModel(), r, th, 1.5, mark)
    np.testing.assert_allclose(got, textbook_prob_np(mark), atol=1e-6)


@pytest.mark.parametrize("model", [jf.Nav2RangeModel(), jf.LeeSonarModel(), jf.ForouherGaussian(), jf.TextbookModel()])
def test_models_stay_strictly_inside_zero_one(model):
    r, th = _cells(4, n=20000)
    for mark in (True, False):
        p = _jax_prob(model, r, th, 1.5, np.full(r.shape, mark))
        assert np.all((p > 0) & (p < 1)) and np.all(np.isfinite(p))


def test_models_are_differentiable_in_their_parameters():
    m = jf.LeeSonarModel()
    g = jax.grad(lambda mm: mm.prob(jnp.float32(1.45), jnp.float32(0.1), jnp.float32(0.03), jnp.float32(1.5), jnp.float32(1.0), True, RES))(m)
    assert float(g.eps) != 0.0 and np.isfinite(float(g.eps))


@pytest.mark.parametrize("model, match", [
    (jf.LeeSonarModel(eps=-0.1), "LeeSonarModel.eps must be > 0"),
    (jf.TextbookModel(p_occ=1.2), r"TextbookModel.p_occ must be a probability in \(0, 1\)"),
    (jf.ForouherGaussian(amp_occ=0.7), r"ForouherGaussian.amp_occ must lie in \(0, 0.5\)"),
    (jf.ForouherGaussian(sigma_r=0.0), "ForouherGaussian.sigma_r must be > 0"),
    (jf.Nav2RangeModel(p_min=0.6, p_max=0.5), "Nav2RangeModel.p_min must be < p_max"),
])
def test_check_model_rejects_bad_parameters(model, match):
    with pytest.raises(ValueError, match=match):
        jf.check_model(model)
