import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.reference.update_numpy import classify_readings_np


def test_reading_rules_follow_rep117_and_are_counted():
    r = jnp.asarray([1.0, jnp.inf, -jnp.inf, jnp.nan, 0.01, 4.5, 3.0, 0.02], jnp.float32)
    kind, eff = jax.jit(jf.classify_readings)(r, 0.02, 3.0)
    assert kind.tolist() == [jf.HIT, jf.NO_ECHO, jf.TOO_CLOSE, jf.IGNORED, jf.IGNORED, jf.IGNORED,
                             jf.NO_ECHO, jf.HIT]
    np.testing.assert_allclose(np.asarray(eff), [1.0, 3.0, 0.02, 0.0, 0.0, 0.0, 3.0, 0.02])
    assert bool(jnp.all(jnp.isfinite(eff)))
    c = jf.count_kinds(kind)
    assert c.as_dict() == {"hit": 2, "no_echo": 2, "too_close": 1, "ignored": 3}


def test_classify_readings_matches_numpy_reference_on_random_input():
    rng = np.random.default_rng(0)
    r = rng.uniform(-1, 5, 500).astype(np.float32)
    r[rng.integers(0, 500, 50)] = np.nan
    r[rng.integers(0, 500, 20)] = np.inf
    r[rng.integers(0, 500, 20)] = -np.inf
    kind, eff = jax.vmap(jf.classify_readings, in_axes=(0, None, None))(jnp.asarray(r), 0.1, 3.0)
    kn, en = classify_readings_np(r, 0.1, 3.0)
    np.testing.assert_array_equal(np.asarray(kind), kn)
    np.testing.assert_allclose(np.asarray(eff), en, rtol=1e-6)


def test_make_beams_broadcasts_scalars_and_defaults_confidence():
    b = jf.make_beams([0.0, 1.0], [0.0, 0.0], [0.0, 1.0], [1.0, np.inf], min_range=0.02, max_range=3.0,
                      fov=math.radians(35))
    assert b.n == 2 and b.fov.shape == (2,) and b.confidence.tolist() == [1.0, 1.0]
    assert b.range.dtype == jnp.float32


@pytest.mark.parametrize("kwargs, match", [
    (dict(x=[0.0], y=[0.0, 1.0]), r"y must be a scalar or have shape \(1,\)"),
    (dict(x=[np.nan]), "x must be finite"),
    (dict(yaw=["a"]), "yaw must be a floating-point array"),
    (dict(max_range=0.01), "max_range must be > min_range"),
    (dict(min_range=-1.0), "min_range must be >= 0"),
    (dict(fov=0.0), r"fov must lie in \(0, pi\)"),
    (dict(fov=3.5), r"fov must lie in \(0, pi\)"),
    (dict(confidence=[1.5]), r"confidence must lie in \[0, 1\]"),
    (dict(fov_v=4.0), r"fov_v must lie in \(0, pi\)"),
    (dict(range=[[1.0]]), r"range must have shape \(B,\)"),
])
def test_make_beams_rejects_bad_arguments(kwargs, match):
    args = dict(x=[0.0], y=[0.0], yaw=[0.0], range=[1.0], min_range=0.02, max_range=3.0, fov=0.6)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jf.make_beams(**args)
