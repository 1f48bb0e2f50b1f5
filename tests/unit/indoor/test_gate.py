"""The A/B/C gate of Forouher et al. in the one-pass update, and the 4-neighbour filter."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.codes import GATE_A, GATE_B, GATE_C, GATE_NONE
from jaxfusion.core.update import batched_update
from jaxfusion.indoor.gate import fused_update, fused_update_many, gate_cases, neighbour_filter


def test_gate_cases_match_a_loop_reference():
    rng = np.random.default_rng(3)
    B, U, V = 64, 5, 7
    marking = rng.random((B, U, V)) < 0.2
    clearing = ~marking & (rng.random((B, U, V)) < 0.4)
    camera = rng.random((B, U, V)) < 0.05
    marks = rng.random(B) < 0.8
    got = np.asarray(jax.jit(gate_cases)(marking, clearing, camera, marks))
    want = [GATE_NONE if not marks[b] else GATE_A if (marking[b] & camera[b]).any()
            else GATE_B if (clearing[b] & camera[b]).any() else GATE_C for b in range(B)]
    assert got.dtype == np.int32 and got.tolist() == want
    assert {GATE_NONE, GATE_A, GATE_B, GATE_C} <= set(want)


def test_without_a_camera_every_marking_beam_is_case_c_and_the_map_is_the_plain_update():
    rng = np.random.default_rng(4)
    n, grid = 30, jf.make_grid((0.0, 0.0), 0.05, (50, 60))
    cfg = jf.make_config(0.05, 2.0, math.radians(35), jf.ForouherGaussian())
    r = np.where(rng.random(n) < 0.2, np.inf, rng.uniform(0.1, 2.0, n))
    r[:3] = np.nan
    b = jf.make_beams(rng.uniform(0, 3, n), rng.uniform(0, 2.5, n), rng.uniform(-3, 3, n), r, min_range=0.02,
                      max_range=2.0, fov=math.radians(35))
    L0 = jf.empty_logodds(grid)
    out, kind, gate = jax.jit(lambda b, L: fused_update(cfg, grid, jf.ForouherGaussian(), b, L))(b, L0)
    plain, _, marks = jax.jit(lambda b, L: batched_update(cfg, grid, jf.ForouherGaussian(), b, L))(b, L0)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(plain))
    np.testing.assert_array_equal(np.asarray(gate), np.where(np.asarray(marks) == 1, GATE_C, GATE_NONE))
    assert set(np.asarray(gate).tolist()) == {GATE_NONE, GATE_C}
    assert (np.asarray(gate)[np.asarray(kind) == jf.HIT] == GATE_C).all()


def test_batched_update_with_a_layer_needs_a_gate():
    grid = jf.make_grid((0.0, 0.0), 0.05, (20, 20))
    cfg = jf.make_config(0.05, 1.0, 0.6, jf.ForouherGaussian())
    b = jf.make_beams([0.5], [0.5], [0.0], [0.5], min_range=0.02, max_range=1.0, fov=0.6)
    with pytest.raises(ValueError, match="a layer needs a gate"):
        batched_update(cfg, grid, jf.ForouherGaussian(), b, jf.empty_logodds(grid), jnp.zeros(grid.shape, bool))


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@pytest.mark.parametrize("buckets, chunk", [(1, 16), (4, 16), (4, 128), (6, 8)])
def test_fused_update_of_many_maps_equals_each_map_alone(buckets, chunk):
    """N maps updated as one batch of N * B beams (sorted across maps, one window per chunk)
    give every map what it gets alone: gate cases and reading kinds exactly, log-odds to float
    rounding (a beam may run in a different window of the set, compiled separately)."""
    rng = np.random.default_rng(11)
    N, B, res = 3, 40, 0.05
    cfg = jf.make_config(res, 2.0, math.radians(35), jf.ForouherGaussian(), buckets=buckets)
    shape = (60, 70)
    origins = rng.uniform(-1.0, 1.0, (N, 2)).astype(np.float32)
    beams = [jf.make_beams(o[0] + rng.uniform(-0.5, 4.0, B), o[1] + rng.uniform(-0.5, 3.5, B),
                           rng.uniform(-4, 4, B), np.where(rng.random(B) < 0.15, np.inf, rng.uniform(0.05, 2.2, B)),
                           min_range=0.03, max_range=2.0, fov=math.radians(35)) for o in origins]
    L = jnp.asarray(rng.normal(0, 0.5, (N,) + shape).astype(np.float32))
    camera = jnp.asarray(rng.random((N,) + shape) < 0.02)
    grids = jf.Grid(origin=jnp.asarray(origins), resolution=res, shape=shape)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *beams)
    many = jax.jit(lambda b, L, c: fused_update_many(cfg, grids, jf.ForouherGaussian(), b, L, c, chunk=chunk))
    out, kind, gate = many(stacked, L, camera)
    assert out.shape == (N,) + shape and kind.shape == gate.shape == (N, B)
    # one compiled single-map update serves the N maps: the grid's origin is an argument
    alone = jax.jit(lambda g, b, L, c: fused_update(cfg, g, jf.ForouherGaussian(), b, L, c, chunk=chunk))
    for n in range(N):
        g = jf.Grid(origin=jnp.asarray(origins[n]), resolution=res, shape=shape)
        o1, k1, g1 = alone(g, beams[n], L[n], camera[n])
        np.testing.assert_allclose(np.asarray(out[n]), np.asarray(o1), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(kind[n]), np.asarray(k1))
        np.testing.assert_array_equal(np.asarray(gate[n]), np.asarray(g1))
    assert set(np.unique(np.asarray(gate)).tolist()) >= {jf.GATE_A, jf.GATE_C}


def test_neighbour_filter_matches_a_loop_reference():
    rng = np.random.default_rng(0)
    p = rng.uniform(size=(30, 40)).astype(np.float32)
    got = np.asarray(jax.jit(neighbour_filter)(jnp.asarray(p), 0.7))
    want = np.zeros_like(got)
    for i in range(30):
        for j in range(40):
            if p[i, j] > 0.7:
                nb = [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
                want[i, j] = any(0 <= a < 30 and 0 <= b < 40 and p[a, b] > 0.7 for a, b in nb)
    np.testing.assert_array_equal(got, want)


def test_neighbour_filter_removes_solitary_cells():
    p = np.zeros((5, 5), np.float32)
    p[2, 2] = 0.9
    p[0, 0] = p[0, 1] = 0.9
    got = np.asarray(neighbour_filter(jnp.asarray(p), 0.5))
    assert not got[2, 2] and got[0, 0] and got[0, 1]
