"""Per-sensor inverse models in the log-odds update: a model whose leaves are stacked per sensor
and a per-beam sensor index, gathered per beam inside the kernel."""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core.update import stack_models

RES = 0.05
FOV = math.radians(35)
GRID = jf.make_grid((0.0, 0.0), RES, (32, 40))
# one window and wide clamps: one cheap compilation per program, and no clamp is reached, so a
# batched map is the sum of its beams' increments in any grouping
CFG = dict(buckets=1, clamp_min=-30.0, clamp_max=30.0)


def _beams(n, seed=3):
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.1, 2.0, n)
    r[rng.random(n) < 0.15] = np.inf
    fov = np.where(rng.random(n) < 0.5, FOV, math.radians(20))
    return jf.make_beams(rng.uniform(0.0, 2.0, n), rng.uniform(0.0, 1.6, n), rng.uniform(-np.pi, np.pi, n), r,
                         min_range=0.02, max_range=1.5, fov=fov), rng.integers(0, 3, n)


@pytest.mark.parametrize("sequential", [False, True])
def test_per_beam_models_equal_to_one_shared_model_give_the_bit_identical_map(sequential):
    model = jf.ForouherGaussian()
    stacked = stack_models([model] * 3)
    beams, sensor = _beams(40)
    cfg = jf.make_config(RES, 1.5, FOV, model, **CFG)
    fn = jf.integrate_sequential if sequential else jf.integrate_batched
    one, c1 = fn(cfg, GRID, model, beams, jf.empty_logodds(GRID))
    per, c2 = fn(cfg, GRID, stacked, beams, jf.empty_logodds(GRID), sensor=sensor)
    assert np.array_equal(np.asarray(one), np.asarray(per))
    assert np.array_equal(np.asarray(c1.hit), np.asarray(c2.hit))


def test_each_beam_is_mapped_with_its_own_sensors_model():
    models = [jf.ForouherGaussian(sigma_r=0.03, amp_occ=0.2), jf.ForouherGaussian(),
              jf.ForouherGaussian(sigma_r=0.06, amp_free=0.1, sigma_theta=0.1)]
    stacked = stack_models(models)
    beams, sensor = _beams(40)
    cfg = jf.make_config(RES, 1.5, FOV, stacked, **CFG)
    per, _ = jf.integrate_sequential(cfg, GRID, stacked, beams, jf.empty_logodds(GRID), sensor=sensor)
    # the map is the sum of each sensor's beams mapped alone with its model (the others' ranges
    # NaN: ignored, and the same shapes, so one compilation)
    want = np.zeros(GRID.shape, np.float32)
    for s, m in enumerate(models):
        sub = eqx.tree_at(lambda b: b.range, beams, jnp.where(jnp.asarray(sensor) == s, beams.range, jnp.nan))
        lo, _ = jf.integrate_sequential(cfg, GRID, m, sub, jf.empty_logodds(GRID))
        want += np.asarray(lo)
    np.testing.assert_allclose(np.asarray(per), want, atol=1e-5)
    shared, _ = jf.integrate_sequential(cfg, GRID, models[1], beams, jf.empty_logodds(GRID))
    assert np.abs(np.asarray(shared) - np.asarray(per)).max() > 0.05


def test_sensor_indices_that_do_not_fit_the_model_are_refused():
    stacked = stack_models([jf.ForouherGaussian()] * 2)
    beams, sensor = _beams(10)
    cfg = jf.make_config(RES, 1.5, FOV, stacked, **CFG)
    L = jf.empty_logodds(GRID)
    with pytest.raises(ValueError, match=r"sensor indices must lie in \[0, 2\)"):
        jf.integrate_batched(cfg, GRID, stacked, beams, L, sensor=np.full(10, 2))
    with pytest.raises(ValueError, match="a sensor index needs a per-sensor model"):
        jf.integrate_batched(cfg, GRID, jf.ForouherGaussian(), beams, L, sensor=sensor)
    with pytest.raises(ValueError, match=r"sensor must be a \(10,\) int array"):
        jf.integrate_batched(cfg, GRID, stacked, beams, L, sensor=np.zeros(4, np.int32))
    with pytest.raises(ValueError, match="of one type"):
        stack_models([jf.ForouherGaussian(), jf.TextbookModel()])
    with pytest.raises(ValueError, match=r"models\[1\]: ForouherGaussian.amp_occ"):
        stack_models([jf.ForouherGaussian(), jf.ForouherGaussian(amp_occ=0.7)])
