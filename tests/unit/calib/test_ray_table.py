"""calib's ray table: the first-surface lookup that replaces the search over every cell edge of an
occupancy map, checked against the exact search under jit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calib


def _map():
    """A 4 x 3 m room at 0.05 m with a box rotated by 0.4 rad (a staircase of cell edges)."""
    res = 0.05
    h, w = 60, 80
    occ = np.zeros((h, w), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = (xx + 0.5) * res - 2.5, (yy + 0.5) * res - 1.6
    c, s = math.cos(0.4), math.sin(0.4)
    occ |= (np.abs(c * cx + s * cy) < 0.3) & (np.abs(-s * cx + c * cy) < 0.2)
    return calib.segments_from_occupancy(occ, (0.0, 0.0), res)


def _readings(n=300, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.3, 1.5, n)
    y = rng.uniform(0.3, 2.7, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    return tuple(jnp.asarray(v, jnp.float32) for v in (x, y, yaw))


def test_segment_neighbours_share_an_end_point():
    seg = _map()
    nb = np.asarray(calib.segment_neighbours(seg))
    a, b = np.asarray(seg.a), np.asarray(seg.b)
    for i in range(0, len(a), 7):
        for j in nb[i][nb[i] >= 0]:
            ends_i = {tuple(np.round(a[i], 5)), tuple(np.round(b[i], 5))}
            ends_j = {tuple(np.round(a[j], 5)), tuple(np.round(b[j], 5))}
            assert ends_i & ends_j
    assert np.all(np.sum(nb >= 0, axis=1) >= 1)  # every edge of a closed outline touches another


@pytest.mark.slow  # one compilation of each lookup with its gradient: about 5 s of CPU
def test_table_lookup_matches_the_exact_search_under_jit():
    seg = _map()
    x, y, yaw = _readings()
    tab = calib.ray_table(x, y, yaw, seg)
    nbr = calib.segment_neighbours(seg)
    # the range and its summed gradient in one compiled program per lookup, for every half-angle
    exact = jax.jit(lambda h: (calib.expected_range(h, x, y, yaw, seg),
                               jax.grad(lambda a: jnp.sum(calib.expected_range(a, x, y, yaw, seg)))(h)))
    table = jax.jit(lambda h: (calib.expected_range_table(h, x, y, yaw, seg, tab.first, tab.step, nbr),
                               jax.grad(lambda a: jnp.sum(calib.expected_range_table(a, x, y, yaw, seg, tab.first,
                                                                                      tab.step, nbr)))(h)))
    for half in (0.15, 0.3, 0.6):
        (a, ga), (b, gb) = exact(jnp.float32(half)), table(jnp.float32(half))
        a, b, ga, gb = np.asarray(a), np.asarray(b), float(ga), float(gb)
        close = np.abs(a - b) < 1e-3
        assert np.mean(close) > 0.99, (half, np.mean(close))
        assert abs(ga - gb) < 0.05 * abs(ga) + 1.0, (half, ga, gb)


def test_written_out_slope_of_the_table_range_equals_forward_mode_ad():
    # the range fit's d mu / d half on the table path is written out (calib._beam_mixture
    # ._table_mu_and_slope) instead of jax.jvp: it must give jax.jvp's value and slope
    from calib._beam_mixture import _table_mu_and_slope

    seg = _map()
    x, y, yaw = _readings()
    tab = calib.ray_table(x, y, yaw, seg)
    nbr = calib.segment_neighbours(seg)

    @jax.jit
    def both(h):
        ad = jax.jvp(lambda a: calib.expected_range_table(a, x, y, yaw, seg, tab.first, tab.step, nbr), (h,),
                     (jnp.ones_like(h),))
        return ad, _table_mu_and_slope(h, x, y, yaw, seg, tab.first, tab.step, nbr)

    for half in (0.15, 0.3, 0.6):
        (mu_ad, d_ad), (mu, d) = (tuple(np.asarray(v) for v in p) for p in both(jnp.float32(half)))
        np.testing.assert_allclose(mu, mu_ad, rtol=0, atol=1e-5)
        assert np.abs(d_ad).max() > 0.1  # the slope is not trivially zero
        np.testing.assert_allclose(d, d_ad, rtol=0, atol=1e-4 * np.abs(d_ad).max())
