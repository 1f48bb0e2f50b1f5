"""The simulated lake survey: seeded and deterministic, Lee et al.'s Table 4 result on it, and the
experiment's harness end to end."""

import json
import math

import numpy as np
import pytest

from jaxfusion.eval.terrain import depth_std_and_coverage
from jaxfusion.sim import lake as L
from jaxfusion.underwater.pipeline import straight_segments, survey_terrain
from jaxfusion.underwater.scan import MechanicalScan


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
    keep = straight_segments(rt.heading_meas, rt.t)
    assert not np.any(keep & ~rt.straight)  # no turn data survives
    assert keep[rt.straight].mean() > 0.85
    with pytest.raises(ValueError, match="heading and t"):
        straight_segments(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="max_rate_rad_s"):
        straight_segments(np.zeros(3), np.arange(3.0), max_rate_rad_s=0.0)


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
    m = survey_terrain(L.simulate_pings(lk, rt, scan), scan, heading=rt.heading_meas, t=rt.t,
                       extent_xy=(lk.width, lk.height), max_depth_m=lk.d_max, resolution=0.1)
    ext = (lk.width, lk.height)
    raw, grid = (depth_std_and_coverage(p, column_m=1.0, extent_xy=ext) for p in (m.raw, m.grid_points))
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


def test_survey_with_a_callback_per_batch_maps_what_one_call_maps(monkeypatch):
    from jaxfusion.underwater import pipeline

    sizes = []
    batched = pipeline.integrate_batched_3d

    def spy(config, grid, model, beams, L):
        sizes.append(beams.n)
        return batched(config, grid, model, beams, L)

    monkeypatch.setattr(pipeline, "integrate_batched_3d", spy)
    lk = L.make_lake(2, 10, 10)
    rt = L.lawnmower(lk, spacing_m=3.0, seed=2)
    scan = MechanicalScan()
    pings = L.simulate_pings(lk, rt, scan, seed=2)
    kw = dict(heading=rt.heading_meas, t=rt.t, extent_xy=(lk.width, lk.height), max_depth_m=lk.d_max, batch=300)
    seen = []
    a = survey_terrain(pings, scan, **kw)
    b = survey_terrain(pings, scan, on_batch=lambda i, g, Lo, sl: seen.append((i, sl)), **kw)
    np.testing.assert_array_equal(a.logodds, b.logodds)
    np.testing.assert_array_equal(a.terrain, b.terrain)
    assert a.counts == b.counts and sum(a.counts.values()) == int(a.keep.sum())
    assert [i for i, _ in seen] == list(range(len(seen))) and len(seen) == -(-int(a.keep.sum()) // 300)
    np.testing.assert_array_equal(np.concatenate([sl for _, sl in seen]), np.nonzero(a.keep)[0])  # sl indexes pings
    # the short last batch is padded with ignored readings: every batch has one compiled shape
    assert int(a.keep.sum()) % 300 and sizes == [300] * len(seen)


def test_lake_survey_harness_writes_table4_and_its_figures(tmp_path):
    from jaxfusion.eval.lake_survey import VIEW_ANGLES, format_table4, run_experiment

    r = run_experiment(tmp_path, quick=True, seed=0)
    # Table 4: the grid terrain is thinner than the raw points and covers nearly as much
    assert 0.1 < r["raw_std_m"] < 2.0 and 0.0 < r["grid_std_m"] < r["raw_std_m"]
    assert r["std_reduction"] >= 0.35 and 0.85 <= r["coverage_ratio"] <= 1.5
    assert 100.0 < r["raw_coverage_m2"] <= 400.0 and 100.0 < r["grid_coverage_m2"] <= 400.0  # a 20 x 20 m lake
    assert 0 < r["n_pings_kept"] < r["n_pings"] and r["n_raw_points"] > 0 and r["n_grid_points"] > 0
    assert r["lake_m"] == [20.0, 20.0] and r["quick"] is True and r["seed"] == 0
    # against the true bed (IHO S-44 Order 1a): the grid terrain complies in at least 95 % of the
    # columns it maps, and its error is smaller than the per-cell mean's on the same soundings
    grid, mean = r["truth"]["methods"]["grid"], r["truth"]["methods"]["mean_1m"]
    assert grid["orders"]["1a"]["fraction"] >= 0.95 and grid["rms_m"] < mean["rms_m"]
    assert abs(grid["bias_m"]) < abs(mean["bias_m"])  # the spurious returns below the bed make the mean too deep
    assert set(r["truth"]["methods"]) == {"grid", "mean_1m", "median_1m", "median_0.5m", "cube_0.5m"}
    assert json.loads((tmp_path / "lake_survey.json").read_text()) == r
    for ang in VIEW_ANGLES:
        for name in ("raw", "grid"):
            assert (tmp_path / f"lake_{name}_{ang}.png").stat().st_size > 0
    from jaxfusion.viz.record import inspect_recording, recording_problems

    assert recording_problems(tmp_path / "lake_survey.rrd", sequence="ping") == []
    span = inspect_recording(tmp_path / "lake_survey.rrd", isolate=False)["timelines"]["time"]["range"]
    assert span[1] <= r["n_pings"] * 0.0312 + 1e-6  # within the survey's time; the map at its last kept ping
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
    text = format_table4(r, 1.0)
    assert text.startswith("Table 4") and f"{r['grid_std_m']:11.4f}" in text and text.endswith("; 1.0 s")
