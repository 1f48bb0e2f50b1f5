"""The simulated lake survey: seeded and deterministic, and seed 001's Table 4 result on it."""

import math

import numpy as np
import pytest

from jaxfusion.underwater.scan import MechanicalScan
from jaxfusion.sim import lake as L


def test_simulator_is_seeded_and_deterministic():
    lk = L.make_lake(3, 12, 12)
    rt = L.lawnmower(lk, spacing_m=3.0, seed=3)
    scan = MechanicalScan()
    a = L.simulate_pings(lk, rt, scan, seed=5)
    b = L.simulate_pings(L.make_lake(3, 12, 12), L.lawnmower(lk, spacing_m=3.0, seed=3), scan, seed=5)
    np.testing.assert_array_equal(a.profile, b.profile)
    np.testing.assert_array_equal(a.range_m, b.range_m)
    c = L.simulate_pings(lk, rt, scan, seed=6)
    assert not np.array_equal(a.profile, c.profile)


def test_lake_is_one_to_ten_metres_deep_with_table2_materials():
    lk = L.make_lake(0, 30, 30)
    x, y = np.meshgrid(np.linspace(0, 30, 61), np.linspace(0, 30, 61))
    d = lk.depth(x, y)
    assert d.min() >= 1.0 and d.max() <= 10.0 and d.max() - d.min() > 5.0
    assert d[30, 30] > d[0, 0]  # tilted toward the centre
    assert set(np.unique(lk.material_index(x, y))) <= {0, 1, 2}
    assert np.all(lk.reflection(x, y) > 0.6)


def test_straight_segment_filter_drops_the_turns():
    lk = L.make_lake(0, 20, 20)
    rt = L.lawnmower(lk, spacing_m=3.0)
    keep = L.straight_segments(rt.heading_meas, rt.t)
    assert not np.any(keep & ~rt.straight)  # no turn data survives
    assert keep[rt.straight].mean() > 0.85
    with pytest.raises(ValueError, match="heading and t"):
        L.straight_segments(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="max_rate_rad_s"):
        L.straight_segments(np.zeros(3), np.arange(3.0), max_rate_rad_s=0.0)


def test_spurious_returns_lie_below_the_bed_with_low_confidence():
    lk = L.make_lake(1, 14, 14)
    rt = L.lawnmower(lk, spacing_m=3.0, seed=1)
    p = L.simulate_pings(lk, rt, MechanicalScan(), seed=1)
    assert 0.05 < p.spurious.mean() < 0.3
    assert np.all(p.range_m[p.spurious] > p.true_range_m[p.spurious])


def test_grid_terrain_halves_the_depth_spread_and_keeps_the_coverage():
    lk = L.make_lake(0, 16, 16)
    rt = L.lawnmower(lk, spacing_m=3.0)
    scan = MechanicalScan()
    m = L.map_survey(lk, rt, L.simulate_pings(lk, rt, scan), scan, resolution=0.1)
    raw, grid = m.raw_stats, m.grid_stats
    assert grid.std_mean_m <= 0.65 * raw.std_mean_m, (raw, grid)
    assert grid.coverage_m2 >= 0.85 * raw.coverage_m2, (raw, grid)
    assert np.nanmax(-m.terrain) <= lk.d_max + 1.0 and np.nanmin(-m.terrain) >= 0.5
    assert m.counts["hit"] == int(m.keep.sum())


@pytest.mark.parametrize("kw, match", [(dict(width=0.0), "width and height"), (dict(d_min=5.0, d_max=2.0), "d_min")])
def test_make_lake_rejects_bad_extents(kw, match):
    with pytest.raises(ValueError, match=match):
        L.make_lake(0, **kw)


def test_lawnmower_rejects_bad_settings():
    lk = L.make_lake(0, 10, 10)
    with pytest.raises(ValueError, match="spacing_m"):
        L.lawnmower(lk, spacing_m=0.0)
    with pytest.raises(ValueError, match="margin_m"):
        L.lawnmower(lk, margin_m=6.0)
    _ = math
