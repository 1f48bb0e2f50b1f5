import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.core import grid as core_grid


def test_world_to_cell_floors_and_masks_out_of_bounds():
    g = jf.make_grid((1.0, -2.0), 0.5, (4, 6))  # 6 cells along x, 4 along y
    pts = jnp.array([[1.0, -2.0], [1.26, -1.4], [3.99, -0.01], [0.99, -1.0], [4.0, -1.0],
                     [jnp.nan, 0.0]], jnp.float32)
    idx, ok = jf.world_to_cell(g, pts)
    assert idx[:3].tolist() == [[0, 0], [0, 1], [5, 3]]
    assert idx[3].tolist() == [-1, 2] and idx[4].tolist() == [6, 2]
    assert ok.tolist() == [True, True, True, False, False, False]


def test_cell_centres_are_half_a_cell_from_the_corner():
    g = jf.make_grid((0.0, 0.0, -1.0), 0.1, (2, 3, 4))
    c = np.asarray(jf.cell_centres(g))
    assert c.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(c[0, 0, 0], [0.05, 0.05, -0.95], atol=1e-6)
    np.testing.assert_allclose(c[1, 2, 3], [0.35, 0.25, -0.85], atol=1e-6)
    idx, ok = jf.world_to_cell(g, jnp.asarray(c.reshape(-1, 3)))
    assert bool(ok.all())
    flat = np.asarray(core_grid.flat_index(g, idx))
    np.testing.assert_array_equal(flat, np.arange(24))


@pytest.mark.parametrize("move", [(0.3, 0.0), (-0.3, 0.0), (0.0, 0.3), (0.0, -0.3), (0.27, -0.61), (-1.5, 2.2)])
def test_recentre_keeps_world_positions_and_exposes_unknown(move):
    g = jf.make_grid((0.0, 0.0), 0.03, (100, 120))
    rng = np.random.default_rng(3)
    data = jnp.asarray(rng.integers(0, 9, g.shape).astype(np.float32))
    g2, d2 = jax.jit(core_grid.recentre)(g, data, g.origin + jnp.asarray(move, jnp.float32), -1.0)
    shift = np.round((np.asarray(g2.origin) - np.asarray(g.origin)) / 0.03).astype(int)
    # the new origin is the old one moved by whole cells, truncated toward zero
    assert np.all(np.abs(shift * 0.03) <= np.abs(np.asarray(move)) + 1e-6)
    np.testing.assert_allclose(np.asarray(g2.origin), np.asarray(g.origin) + shift * 0.03, atol=1e-5)
    d2 = np.asarray(d2)
    old = np.asarray(data)
    H, W = g.shape
    for iy in range(H):
        for ix in range(0, W, 7):
            oy, ox = iy + shift[1], ix + shift[0]
            want = old[oy, ox] if (0 <= oy < H and 0 <= ox < W) else -1.0
            assert d2[iy, ix] == want


def test_recentre_snaps_exact_multiples_despite_float32_rounding():
    g = jf.make_grid((0.0, 0.0), 0.03, (10, 10))
    g2, _ = core_grid.recentre(g, jnp.zeros(g.shape), jnp.asarray([0.3, -0.3], jnp.float32), 0.0)
    np.testing.assert_allclose(np.asarray(g2.origin), [0.3, -0.3], atol=1e-6)


def test_recentre_on_puts_the_point_in_the_middle():
    g = core_grid.grid_2d(6.0, 6.0, 0.03)
    g2, _ = core_grid.recentre_on(g, jnp.zeros(g.shape), jnp.asarray([10.0, -4.0], jnp.float32), 0.0)
    np.testing.assert_allclose(np.asarray(g2.origin) + 3.0, [10.0, -4.0], atol=0.031)


def test_shift_cells_handles_leading_axes_and_3d():
    d = jnp.arange(2 * 3 * 4 * 5, dtype=jnp.float32).reshape(2, 3, 4, 5)
    out = core_grid.shift_cells(d, jnp.asarray([1, 0, -1]), -7.0)
    np.testing.assert_array_equal(np.asarray(out[:, 1:, :, :4]), np.asarray(d[:, :2, :, 1:]))
    assert np.all(np.asarray(out[:, 0]) == -7.0) and np.all(np.asarray(out[..., 4]) == -7.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(origin=(0, 0), resolution=0.0, shape=(3, 3)), "resolution must be > 0"),
    (dict(origin=(0, 0), resolution=-1, shape=(3, 3)), "resolution must be > 0"),
    (dict(origin=(0, 0), resolution="a", shape=(3, 3)), "resolution must be a positive number"),
    (dict(origin=(0, 0), resolution=0.1, shape=(3,)), "shape must be"),
    (dict(origin=(0, 0), resolution=0.1, shape=(3, 0)), "shape must be 2 positive ints"),
    (dict(origin=(0, 0, 0), resolution=0.1, shape=(3, 3)), r"origin must have shape \(2,\)"),
    (dict(origin=(0, np.nan), resolution=0.1, shape=(3, 3)), "origin must be finite"),
])
def test_make_grid_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.make_grid(**kwargs)


@pytest.mark.parametrize("shift", [(0, 0), (3, -2), (-7, 5), (11, 0), (0, -9), (12, 9), (-12, -9), (40, 1), (2, -30)])
def test_shift_cells_2d_matches_a_cell_by_cell_reference(shift):
    """The flat-plane shift equals moving every cell on its own, for shifts past the edges too
    (with a leading channel axis, under jit and vmap)."""
    rng = np.random.default_rng(5)
    H, W = 9, 12
    data = rng.integers(0, 200, (3, H, W)).astype(np.uint8)
    want = np.full_like(data, 255)
    for iy in range(H):
        for ix in range(W):
            oy, ox = iy + shift[1], ix + shift[0]
            if 0 <= oy < H and 0 <= ox < W:
                want[:, iy, ix] = data[:, oy, ox]
    got = jax.jit(core_grid.shift_cells)(jnp.asarray(data), jnp.asarray(shift), jnp.uint8(255))
    np.testing.assert_array_equal(np.asarray(got), want)
    both = jax.vmap(core_grid.shift_cells, in_axes=(0, 0, None))(jnp.stack([data, data]), jnp.asarray([shift, (0, 0)]),
                                                          jnp.uint8(255))
    np.testing.assert_array_equal(np.asarray(both[0]), want)
    np.testing.assert_array_equal(np.asarray(both[1]), data)


def test_a_grid_too_large_to_index_is_refused_naming_the_way_out():
    # found by fuzzing: resolution 1e-9 was accepted and XLA then aborted the process
    from jaxfusion.core.grid import grid_2d

    with pytest.raises(ValueError, match=r"holds 3\.6e\+19 cells, more than the 2\.15e\+09 a grid can index.*"
                                         r"use coarser cells \(a larger resolution than 1e-09 m\)"):
        grid_2d(6.0, 6.0, 1e-9)
    with pytest.raises(ValueError, match=r"shape \(2000, 2000, 1000\) holds 4e\+09 cells"):
        jf.make_grid((0.0, 0.0, 0.0), 0.1, (2000, 2000, 1000))
