"""The update rule and the boundary checks the 2D and the 3D log-odds updates share
(:func:`jaxfusion.core.update.add_then_clamp_sequential`, :func:`~jaxfusion.core.update.check_update_inputs`)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core.update import add_then_clamp, add_then_clamp_sequential
from jaxfusion.underwater import sonar3d as S

LO, HI = -2.0, 3.5


def _clamp_after_every_beam_np(L, flat, delta):
    """The textbook rule: add a beam's increments, then clamp the whole map; beam after beam."""
    m = np.asarray(L, np.float32).reshape(-1).copy()
    for f, d in zip(flat.reshape(len(flat), -1), delta.reshape(len(delta), -1)):
        ok = f < m.size
        m[f[ok]] += d[ok]
        m = np.clip(m, np.float32(LO), np.float32(HI))
    return m.reshape(np.shape(L))


@pytest.mark.parametrize("shape", [(6, 7), (3, 4, 5)])
def test_sequential_rule_equals_clamping_the_whole_map_after_every_beam(shape):
    rng = np.random.default_rng(0)
    n, B, k = int(np.prod(shape)), 9, 11
    L = rng.uniform(LO, HI, shape).astype(np.float32)
    # each beam touches k distinct cells; a third of its window lies outside the map (index n)
    flat = np.stack([rng.permutation(n)[:k] for _ in range(B)]).astype(np.int32)
    flat[rng.random(flat.shape) < 0.3] = n
    delta = rng.normal(0.0, 2.0, flat.shape).astype(np.float32)
    want = _clamp_after_every_beam_np(L, flat, delta)
    got = jax.jit(lambda L, f, d: add_then_clamp_sequential(L, f, d, LO, HI))(L, flat, delta)
    np.testing.assert_array_equal(np.asarray(got), want)
    summed = np.zeros(n, np.float32)
    np.add.at(summed, flat[flat < n], delta[flat < n])
    np.testing.assert_array_equal(np.asarray(add_then_clamp(L, summed.reshape(shape), LO, HI)),
                                  np.clip(L + summed.reshape(shape), np.float32(LO), np.float32(HI)))


def _updates():
    """A 2D and a 3D update of a few beams, as ``(integrate_sequential, config, grid, model, beams)``."""
    m2 = jf.LeeSonarModel()
    g2 = jf.make_grid((0.0, 0.0), 0.05, (40, 50))
    c2 = jf.make_config(0.05, 2.0, math.radians(35), m2)
    b2 = jf.make_beams([0.5, 1.0, 1.5], [1.0, 0.8, 1.2], [0.0, 0.5, -0.4], [1.0, 1.5, np.inf], min_range=0.02,
                       max_range=2.0, fov=math.radians(35))
    m3 = jf.LeeSonarModel()
    g3 = jf.make_grid((0.0, 0.0, -1.6), 0.1, (16, 16, 20))
    c3 = S.make_sonar_config(0.1, 1.5, math.radians(20), math.radians(6), m3, chunk=4, group=8)
    b3 = jf.make_beams([0.5, 1.0, 1.5], [0.5, 0.8, 1.0], [0.0, 1.0, 2.0], [1.0, 1.2, np.inf], z=[-0.2] * 3,
                       pitch=[-1.4, -1.0, -1.5], min_range=0.05, max_range=1.5, fov=math.radians(20),
                       fov_v=math.radians(6))
    return {"2d": (jf.integrate_sequential, c2, g2, m2, b2), "3d": (S.integrate_sequential_3d, c3, g3, m3, b3)}


@pytest.mark.parametrize("dim", ["2d", "3d"])
def test_sequential_update_adds_to_the_clamped_map(dim):
    # a map that starts outside the clamp is clamped first, in 2D as in 3D: a beam adds to a
    # clamped map, as after any earlier beam
    fn, cfg, grid, model, beams = _updates()[dim]
    L0 = np.asarray(np.random.default_rng(1).uniform(-6.0, 8.0, grid.shape), np.float32)
    a, ca = fn(cfg, grid, model, beams, jnp.asarray(L0))
    b, cb = fn(cfg, grid, model, beams, jnp.clip(jnp.asarray(L0), cfg.clamp_min, cfg.clamp_max))
    assert float(jnp.abs(b - jnp.clip(jnp.asarray(L0), cfg.clamp_min, cfg.clamp_max)).max()) > 0.1  # beams did land
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert ca.as_dict() == cb.as_dict()


@pytest.mark.parametrize("dim", ["2d", "3d"])
@pytest.mark.parametrize("bad, match", [
    ("grid", "grid must be a {n}D Grid"),
    ("resolution", "differs from the config's"),
    ("model", "model must be a SensorModel"),
    ("dtype", "logodds must be float32"),
    ("shape", "logodds must have shape"),
])
def test_both_updates_check_their_inputs_alike(dim, bad, match):
    fn, cfg, grid, model, beams = _updates()[dim]
    n = grid.ndim
    L = jnp.zeros(grid.shape, jnp.float32)
    args = dict(config=cfg, grid=grid, model=model, beams=beams, logodds=L)
    if bad == "grid":
        args["grid"] = jf.make_grid((0.0,) * (5 - n), grid.resolution, (4,) * (5 - n))
    elif bad == "resolution":
        args["grid"] = jf.make_grid(tuple(float(v) for v in grid.origin), 2 * grid.resolution, grid.shape)
    elif bad == "model":
        args["model"] = object()
    elif bad == "dtype":
        args["logodds"] = np.zeros(grid.shape)
    else:
        args["logodds"] = jnp.zeros((2,) * n, jnp.float32)
    with pytest.raises(ValueError, match=match.format(n=n)):
        fn(**args)
