"""Property tests of every inverse sensor model (jaxfusion.core.models) over batch shapes and
parameter values: finite outputs of the broadcast shape inside their documented bounds, ``jit``
and ``vmap`` equal to the plain call, parameter gradients (``eqx.filter_grad``) equal to central
finite differences in float64 away from the piecewise models' kinks, and finite gradients at the
boundary points (the sensor, range 0, the cone's edge, the band's edges)."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import jaxfusion as jf

HALF = 0.3  # half opening angle (rad) used to normalise bearings: a2 = (theta / HALF) ** 2
RESOLUTIONS = (0.01, 0.03, 0.1)  # a static argument: a few values, so jit compiles a few times
MODELS = (jf.ForouherGaussian, jf.Nav2RangeModel, jf.LeeSonarModel, jf.TextbookModel)
ARGS = ("r", "a2", "theta", "R", "confidence", "marking")
# the arguments each model reads (its result has their broadcast shape): Forouher's angular
# Gaussian takes theta, Nav2 and Lee take a2, Nav2 has no marking/clearing split, and the
# textbook model is two constants
READS = {jf.ForouherGaussian: ("r", "theta", "R", "confidence", "marking"),
         jf.Nav2RangeModel: ("r", "a2", "R", "confidence"),
         jf.LeeSonarModel: ("r", "a2", "R", "confidence", "marking"),
         jf.TextbookModel: ("confidence", "marking")}


def _f(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# parameter values inside the ranges check_model accepts (and, for the bounds below, with
# p_min < 0.5 < p_max as every default has)
PARAMS = {
    jf.ForouherGaussian: st.fixed_dictionaries(dict(
        amp_occ=_f(0.05, 0.45), amp_free=_f(0.05, 0.45), sigma_r=_f(0.01, 0.3), sigma_theta=_f(0.05, 1.0),
        sigma_theta_free=_f(0.05, 1.0), free_scale=_f(0.2, 1.5), band_sigmas=_f(0.5, 4.0),
        p_min=_f(0.005, 0.45), p_max=_f(0.55, 0.995))),
    jf.Nav2RangeModel: st.fixed_dictionaries(dict(phi_v=_f(0.1, 5.0), p_min=_f(1e-5, 0.45),
                                                  p_max=_f(0.55, 1 - 1e-5))),
    jf.LeeSonarModel: st.fixed_dictionaries(dict(eps=_f(0.02, 0.5), p_min=_f(0.005, 0.45), p_max=_f(0.55, 0.995))),
    jf.TextbookModel: st.fixed_dictionaries(dict(p_occ=_f(0.01, 0.99), p_free=_f(0.01, 0.99), alpha=_f(0.01, 0.5))),
}


def _model_and_params(cls):
    return st.tuples(st.just(cls), PARAMS[cls])


ANY_MODEL = st.one_of(*[_model_and_params(c) for c in MODELS])


@st.composite
def batch_and_arg_shapes(draw):
    """A batch shape and, per argument, a shape that broadcasts to it at the same rank (size-1
    axes, as the update passes ``R[:, None, None]``) or a scalar: strict rank promotion allows
    nothing else."""
    batch = draw(st.sampled_from([(), (3,), (2, 4)]))

    def one():
        if draw(st.booleans()):
            return ()
        return tuple(d if draw(st.booleans()) else 1 for d in batch)

    shapes = {name: one() for name in ("r", "theta", "R", "confidence", "marking")}
    shapes["a2"] = shapes["theta"]  # a2 is the normalised bearing of theta
    return batch, shapes


def _reduce(x, shape):
    x = np.asarray(x)
    if shape == ():
        return x.reshape(-1)[0]
    return x[tuple(slice(0, 1) if s == 1 else slice(None) for s in shape)]


def _inputs(seed, batch, shapes, dtype=np.float32):
    """Readings and cells drawn at the batch shape, then cut down to each argument's shape."""
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.05, 3.0, batch)
    r = np.maximum(R + rng.uniform(-1.0, 0.5, batch), 0.0)
    theta = rng.uniform(-1.25 * HALF, 1.25 * HALF, batch)
    conf = rng.uniform(0.0, 1.0, batch)
    u = rng.uniform(0.0, 1.0, batch)
    conf = np.where(u < 0.2, 0.0, np.where(u > 0.9, 1.0, conf))  # exact 0 (no information) and 1
    marking = rng.uniform(0.0, 1.0, batch) < 0.5
    full = dict(r=r, a2=np.square(theta / HALF), theta=theta, R=R, confidence=conf, marking=marking)
    out = {}
    for name in ARGS:
        v = _reduce(full[name], shapes[name])
        out[name] = jnp.asarray(v, jnp.bool_ if name == "marking" else dtype)
    return out


def _prob(model, args, res):
    return model.prob(*(args[n] for n in ARGS), res)


_prob_jit = eqx.filter_jit(_prob)


def _bounds_hold(cls, model, args, p, res):
    """The documented bounds, as NumPy booleans of p's shape."""
    b = {n: np.broadcast_to(np.asarray(args[n]), p.shape) for n in ARGS}
    prm = {f.name: float(getattr(model, f.name)) for f in dataclasses.fields(model)}
    tol = 1e-6
    if cls is jf.TextbookModel:
        lo = np.where(b["marking"], min(0.5, prm["p_occ"]), min(0.5, prm["p_free"]))
        hi = np.where(b["marking"], max(0.5, prm["p_occ"]), max(0.5, prm["p_free"]))
        return (p >= lo - tol) & (p <= hi + tol)
    ok = (p >= np.float32(prm["p_min"])) & (p <= np.float32(prm["p_max"]))
    if cls in (jf.ForouherGaussian, jf.LeeSonarModel):  # marking cells raise p, clearing cells lower it
        ok &= np.where(b["marking"], p >= 0.5, p <= 0.5)
    if cls in (jf.Nav2RangeModel, jf.LeeSonarModel):  # no evidence outside the cone
        ok &= np.where(b["a2"] > 1.0 + 1e-6, p == 0.5, True)
    if cls is jf.Nav2RangeModel:  # nor beyond the marking band (r >= R + resolution R)
        ok &= np.where(b["r"] > b["R"] * (1.0 + res) + 1e-4, p == 0.5, True)
    return ok


# ------------------------------------------------------------------------------ shapes, bounds, jit, vmap


@settings(max_examples=25, deadline=None)
@given(model_params=ANY_MODEL, shapes=batch_and_arg_shapes(), seed=st.integers(0, 2**16),
       res=st.sampled_from(RESOLUTIONS))
def test_prob_is_finite_broadcast_and_inside_its_bounds(model_params, shapes, seed, res):
    cls, params = model_params
    model = jf.check_model(cls(**params))  # the drawn parameters are valid ones
    batch, arg_shapes = shapes
    args = _inputs(seed, batch, arg_shapes)
    p = _prob(model, args, res)
    want = np.broadcast_shapes(*arg_shapes.values())
    assert p.shape == np.broadcast_shapes(*(arg_shapes[n] for n in READS[cls])) and p.dtype == jnp.float32
    p = np.broadcast_to(np.asarray(p), want)  # a cell's value, for the arguments it does not read too
    assert np.all(np.isfinite(p)) and np.all((p > 0.0) & (p < 1.0))
    assert np.all(_bounds_hold(cls, model, args, p, res))
    # zero confidence is no information: exactly the prior 0.5
    zero = np.broadcast_to(np.asarray(args["confidence"]) == 0.0, p.shape)
    np.testing.assert_array_equal(p[zero], 0.5)


@st.composite
def mapper_shapes(draw):
    """A batch shape, with the reading's ``R`` and ``confidence`` either per cell or one scalar
    (as the update evaluates a beam's cells): few distinct shapes, so the plain call, which
    compiles each operation for each new shape, stays quick."""
    batch = draw(st.sampled_from([(), (3,), (2, 4)]))
    per_beam = draw(st.booleans())
    return batch, {n: () if per_beam and n in ("R", "confidence") else batch for n in ARGS}


@eqx.filter_jit
def _vmap_over_args(model, stacked, axes, res):
    return jax.vmap(lambda a: _prob(model, a, res), in_axes=(axes,))(stacked)


@eqx.filter_jit
def _vmap_over_models(models, args, res):
    return eqx.filter_vmap(lambda m: _prob(m, args, res))(models)


@settings(max_examples=15, deadline=None)
@given(model_params=ANY_MODEL, shapes=mapper_shapes(), seed=st.integers(0, 2**16), res=st.sampled_from(RESOLUTIONS))
def test_jit_and_vmap_agree_with_the_plain_call(model_params, shapes, seed, res):
    cls, params = model_params
    model = cls(**params)
    batch, arg_shapes = shapes
    args = _inputs(seed, batch, arg_shapes)
    plain = np.asarray(_prob(model, args, res))
    np.testing.assert_allclose(np.asarray(_prob_jit(model, args, res)), plain, rtol=1e-6, atol=1e-7)

    # vmap over a new leading axis: the per-cell arguments vary, a per-beam R and confidence are shared
    other = _inputs(seed + 1, batch, arg_shapes)
    axes = {n: 0 if arg_shapes[n] == batch else None for n in ARGS}
    if batch == ():
        axes = dict.fromkeys(ARGS, 0)
    stacked = {n: jnp.stack([args[n], other[n]]) if axes[n] == 0 else args[n] for n in ARGS}
    mapped = _vmap_over_args(model, stacked, axes, res)
    second = {n: other[n] if axes[n] == 0 else args[n] for n in ARGS}
    np.testing.assert_allclose(np.asarray(mapped[0]), plain, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(mapped[1]), np.asarray(_prob(model, second, res)), rtol=1e-6, atol=1e-7)

    # vmap over the parameters (a sweep or a calibration batch of models)
    scaled = jax.tree.map(lambda x: x * jnp.float32(0.95), model)
    models = jax.tree.map(lambda x, y: jnp.stack([x, y]), model, scaled)
    per_model = _vmap_over_models(models, args, res)
    np.testing.assert_allclose(np.asarray(per_model[0]), plain, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(per_model[1]), np.asarray(_prob(scaled, args, res)), rtol=1e-6, atol=1e-7)


@settings(max_examples=20, deadline=None)
@given(model_params=ANY_MODEL, shape=st.sampled_from([(), (3,), (2, 4)]), seed=st.integers(0, 2**16),
       res=st.sampled_from(RESOLUTIONS))
def test_band_has_the_reading_shape_and_its_documented_width(model_params, shape, seed, res):
    cls, params = model_params
    model = cls(**params)
    R = jnp.asarray(np.random.default_rng(seed).uniform(0.0, 5.0, shape), jnp.float32)
    band = model.band(R, res)
    assert band.shape == shape and band.dtype == jnp.float32
    want = {jf.ForouherGaussian: lambda: np.float32(params["band_sigmas"]) * np.float32(params["sigma_r"]),
            jf.Nav2RangeModel: lambda: np.float32(res) * np.asarray(R),
            jf.LeeSonarModel: lambda: np.float32(params["eps"]),
            jf.TextbookModel: lambda: np.float32(params["alpha"]) / np.float32(2.0)}[cls]()
    np.testing.assert_allclose(np.asarray(band), np.broadcast_to(want, shape), rtol=1e-6)
    jitted = jax.jit(lambda m, R: m.band(R, res))(model, R)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(band), rtol=1e-6)


@settings(max_examples=15, deadline=None)
@given(model_params=ANY_MODEL, max_range=_f(0.1, 10.0), res=st.sampled_from(RESOLUTIONS))
def test_max_band_bounds_the_band_of_every_reading_up_to_max_range(model_params, max_range, res):
    cls, params = model_params
    model = cls(**params)
    top = model.max_band(max_range, res)
    assert isinstance(top, float) and math.isfinite(top) and top > 0.0
    bands = np.asarray(model.band(jnp.linspace(0.0, max_range, 64, dtype=jnp.float32), res))
    assert np.all(bands <= top * (1 + 1e-6)) and bands.max() == pytest.approx(top, rel=1e-6)


# ------------------------------------------------------------------------------ gradients


def _float_leaves(model):
    params, static = eqx.partition(model, eqx.is_inexact_array)
    leaves, treedef = jax.tree.flatten(params)
    return leaves, treedef, static


def _to_f64(model):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if eqx.is_inexact_array(x) else x, model)


def _wide(cls, params):
    """The model with its clip opened (``p_min = -inf``, ``p_max = inf``): the unclipped p."""
    return eqx.tree_at(lambda m: (m.p_min, m.p_max), cls(**params), (jnp.float32(-np.inf), jnp.float32(np.inf)))


def _gradient_points(cls, params, seed, margin=1e-3, n=32):
    """Cells and readings (float64 NumPy, always ``n`` of them so that jit compiles once) and
    weights, zero at the cells within ``margin`` of a kink a parameter can move.

    Kinks: the clip at ``p_min`` / ``p_max`` (all clipped models); Lee's band edges
    ``|r - R| = eps`` and ``r = R - eps``; Forouher's ``max(free_scale R, 1e-3)`` (avoided: R >= 0.2).
    Nav2's piecewise radial profile and the cone's edge stay put when its parameters move.
    """
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.2, 3.0, n)
    if cls is jf.LeeSonarModel:
        R = rng.uniform(params["eps"] + 0.1, 3.0 + params["eps"], n)
    r = np.maximum(R + rng.uniform(-1.5, 0.5, n), 0.0)
    theta = rng.uniform(-1.2 * HALF, 1.2 * HALF, n)
    pts = dict(r=r, a2=np.square(theta / HALF), theta=theta, R=R, confidence=rng.uniform(0.1, 1.0, n),
               marking=rng.uniform(0.0, 1.0, n) < 0.5)
    keep = np.ones(n, bool)
    raw = None
    if cls is jf.LeeSonarModel:
        keep &= np.abs(np.abs(r - R) - params["eps"]) > margin
    if "p_min" in params:  # the unclipped p must stay clear of the clip's limits
        pts32 = {k: jnp.asarray(x) if k == "marking" else jnp.asarray(x, jnp.float32) for k, x in pts.items()}
        raw = np.asarray(_prob_jit(_wide(cls, params), pts32, 0.03), np.float64)
        keep &= (np.abs(raw - params["p_min"]) > margin) & (np.abs(raw - params["p_max"]) > margin)
    w = np.where(keep, rng.uniform(0.5, 1.5, n), 0.0)
    return pts, w, rng.uniform(0.5, 1.5, n), raw


def _loss(model, pts, w, v, res):
    """A scalar loss touching every parameter: weighted probabilities plus weighted bands."""
    p = model.prob(*(pts[k] for k in ARGS), res)
    return jnp.sum(w * p) + jnp.sum(v * model.band(pts["R"], res))


_loss_jit = eqx.filter_jit(_loss)
_grad_jit = eqx.filter_jit(eqx.filter_grad(_loss))


def _check_gradients_against_finite_differences(cls, params, pts_np, w_np, v_np, res=0.03):
    with jax.enable_x64(True):
        model = _to_f64(cls(**params))
        pts = {k: jnp.asarray(x) if k == "marking" else jnp.asarray(x, jnp.float64) for k, x in pts_np.items()}
        w, v = jnp.asarray(w_np, jnp.float64), jnp.asarray(v_np, jnp.float64)
        g_leaves, _, _ = _float_leaves(_grad_jit(model, pts, w, v, res))
        leaves, treedef, static = _float_leaves(model)
        assert len(leaves) == len(params) and all(x.dtype == jnp.float64 for x in leaves + g_leaves)
        # the jitted gradient is the plain one
        plain, _, _ = _float_leaves(eqx.filter_grad(_loss)(model, pts, w, v, res))
        np.testing.assert_allclose(np.asarray(g_leaves), np.asarray(plain), rtol=1e-12, atol=1e-12)

        def loss_at(i, value):
            new = list(leaves)
            new[i] = jnp.asarray(value, jnp.float64)
            return float(_loss_jit(eqx.combine(jax.tree.unflatten(treedef, new), static), pts, w, v, res))

        for i, (x, g) in enumerate(zip(leaves, g_leaves)):
            x = float(x)
            h = 1e-6 * max(1.0, abs(x))
            fd = (loss_at(i, x + h) - loss_at(i, x - h)) / (2 * h)
            assert np.isfinite(float(g))
            np.testing.assert_allclose(float(g), fd, rtol=1e-5, atol=1e-6, err_msg=f"{cls.__name__} leaf {i}")
    assert not jax.config.jax_enable_x64  # the context put float32 back


@pytest.mark.parametrize("cls", [jf.ForouherGaussian, jf.LeeSonarModel, jf.TextbookModel])
@settings(max_examples=15, deadline=None)
@given(data=st.data(), seed=st.integers(0, 2**16))
def test_parameter_gradients_match_central_finite_differences_in_float64(cls, data, seed):
    params = data.draw(PARAMS[cls])
    pts, w, v, _ = _gradient_points(cls, params, seed)
    assume(np.count_nonzero(w) >= 4)
    _check_gradients_against_finite_differences(cls, params, pts, w, v)


@pytest.mark.xfail(strict=True, raises=jax.dtypes.TypePromotionError,
                   reason="Nav2RangeModel.prob and .band cast the resolution with jnp.float32(resolution), so "
                          "with float64 inputs and parameters it raises a TypePromotionError under strict "
                          "promotion; the other models follow their inputs' dtype")
@pytest.mark.parametrize("params", [dict(phi_v=1.2, p_min=1e-4, p_max=1 - 1e-4),
                                    dict(phi_v=0.4, p_min=0.1, p_max=0.9), dict(phi_v=3.0, p_min=0.3, p_max=0.7)])
def test_nav2_parameter_gradients_match_central_finite_differences_in_float64(params):
    pts, w, v, _ = _gradient_points(jf.Nav2RangeModel, params, seed=0)
    assert np.count_nonzero(w) >= 4
    _check_gradients_against_finite_differences(jf.Nav2RangeModel, params, pts, w, v)


@settings(max_examples=15, deadline=None)
@given(params=PARAMS[jf.Nav2RangeModel], seed=st.integers(0, 2**16))
def test_nav2_parameter_gradients_match_central_finite_differences_in_float32(params, seed):
    # until the model runs in float64 (above): float32 with a step of 1e-2 and tolerances to
    # match; its kinks (radial profile, cone edge) do not move with phi_v, only the clip does
    cls = jf.Nav2RangeModel
    pts_np, w_np, v_np, raw = _gradient_points(cls, params, seed, margin=0.05)
    assume(np.count_nonzero(w_np) >= 4)
    pts = {k: jnp.asarray(x) if k == "marking" else jnp.asarray(x, jnp.float32) for k, x in pts_np.items()}
    w, v = jnp.asarray(w_np, jnp.float32), jnp.asarray(v_np, jnp.float32)
    model = cls(**params)
    g = _grad_jit(model, pts, w, v, 0.03)
    h = 1e-2

    def at(phi):
        return float(_loss_jit(eqx.tree_at(lambda m: m.phi_v, model, jnp.float32(phi)), pts, w, v, 0.03))

    fd = (at(params["phi_v"] + h) - at(params["phi_v"] - h)) / (2 * h)
    np.testing.assert_allclose(float(g.phi_v), fd, rtol=2e-2, atol=1e-2)
    # the clip passes the gradient to p_min / p_max at the cells it holds there
    w32 = np.asarray(w)
    np.testing.assert_allclose(float(g.p_min), np.sum(w32[raw < params["p_min"]]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(g.p_max), np.sum(w32[raw > params["p_max"]]), rtol=1e-5, atol=1e-6)


def _boundary_points(model, res=0.03, R=1.0):
    """Readings and cells on the edges of each model's pieces (float32 scalars)."""
    band = float(model.band(jnp.float32(R), res))
    dr = res * R
    radial = [0.0, R, R - band, R + band, R - 2 * dr, R - dr, R + dr, 10.0]
    pts = [dict(r=r, a2=a2, R=R) for r in radial for a2 in (0.0, 1.0)]
    pts += [dict(r=0.0, a2=0.0, R=0.0), dict(r=0.1, a2=0.5, R=0.0), dict(r=0.0, a2=1.0, R=0.0)]
    out = []
    for p in pts:
        for conf in (0.0, 1.0):
            for marking in (False, True):
                out.append(dict(r=p["r"], a2=p["a2"], theta=HALF * math.sqrt(p["a2"]), R=p["R"],
                                confidence=conf, marking=marking))
    return out


@pytest.mark.parametrize("cls", MODELS)
def test_gradients_are_finite_at_the_boundary_points(cls):
    # range 0, a reading of 0, the cone's edge (a2 = 1), the band's edges, Nav2's piece edges,
    # zero confidence: neither the parameter nor the input gradients may be NaN or infinite
    model = cls()
    res = 0.03

    def f(m, x, marking):
        return m.prob(x[0], x[1], x[2], x[3], x[4], marking, res)

    grad_m = eqx.filter_jit(eqx.filter_grad(f))
    grad_x = eqx.filter_jit(jax.grad(f, argnums=1))
    for pt in _boundary_points(model, res):
        x = jnp.asarray([pt[k] for k in ("r", "a2", "theta", "R", "confidence")], jnp.float32)
        mk = jnp.asarray(pt["marking"])
        gm, _, _ = _float_leaves(grad_m(model, x, mk))
        gx = grad_x(model, x, mk)
        assert all(np.isfinite(float(g)) for g in gm), (pt, gm)
        assert np.all(np.isfinite(np.asarray(gx))), (pt, gx)
