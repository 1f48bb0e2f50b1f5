"""Tests of calib: recovery of simulated parameters, failure reporting, outliers, JSON I/O."""

import json
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calib
import jaxfusion as jf
from jaxfusion.eval.metrics import ground_truth
from jaxfusion.sim import indoor as I

TRUE_FOV = math.radians(35.0)
TRUE_SIGMA = 0.02


def _log(**kw):
    # 60 s, as `calibrate ultrasound --simulated --quick` (the same array, truth and world): the
    # same padded shapes, so the range fit compiled by the CLI's test serves this file's fits
    return calib.srf08_calibration_log(fov=TRUE_FOV, range_noise=TRUE_SIGMA, scale=1.02, bias=0.03,
                                       duration=60.0, seed=11, **kw)


@pytest.fixture(scope="module")
def clean():
    log = _log()
    data = calib.range_data_from_simlog(log)
    seg = calib.segments_from_world(log.world)
    return log, data, seg, calib.fit_range_model(data, seg)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_expected_range_matches_the_simulator_at_the_true_angle(clean):
    log, data, seg, _ = clean
    f = jax.jit(lambda h, x, y, yaw: calib.expected_range(h, x, y, yaw, seg, tau=0.0))
    mu = np.asarray(f(jnp.float32(TRUE_FOV / 2), data.x[0], data.y[0], data.yaw[0]))
    true = log.us_true_range[log.us_sensor == 0]
    fin = np.isfinite(true)
    np.testing.assert_allclose(mu[:true.size][fin], true[fin], atol=1e-4)


def test_expected_range_is_differentiable_in_the_angle(clean):
    _, data, seg, _ = clean
    g = jax.grad(lambda h: jnp.sum(calib.expected_range(h, data.x[0], data.y[0], data.yaw[0], seg)))
    d = g(jnp.float32(0.3))
    assert np.isfinite(float(d)) and float(d) < 0  # a wider cone sees nearer surfaces


def test_range_fit_recovers_opening_angle_and_noise_within_5_percent(clean):
    _, data, _, fit = clean
    assert fit.ok.all(), fit.messages()
    fov = fit.value("fov")
    assert np.all(np.abs(fov / TRUE_FOV - 1) < 0.05), np.degrees(fov)
    assert abs(np.median(fit.value("sigma")) / TRUE_SIGMA - 1) < 0.05
    assert abs(np.median(fit.value("bias")) - 0.03) < 0.01
    assert np.all(np.isfinite(fit.error("fov"))) and np.all(fit.error("fov") > 0)
    assert fit.params.shape == (data.n_sensors, len(calib.PARAM_NAMES))


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_fit_from_a_bad_start_converges_or_reports_failure(clean):
    _, data, seg, _ = clean
    bad = calib.beam_mixture(fov=math.radians(120.0), sigma=0.5, bias=0.4, scale=0.8)
    fit = calib.fit_range_model(data, seg, init=bad)  # never raises
    codes = np.asarray(fit.result)
    msgs = fit.messages()
    for ok, code, msg, fov in zip(fit.ok, codes, msgs, fit.value("fov")):
        if ok:
            assert abs(fov / TRUE_FOV - 1) < 0.05
        else:
            assert msg != "successful" and (code != 0 or "non-finite" in msg)


def test_outliers_do_not_move_sigma_by_more_than_10_percent(clean):
    _, _, seg, fit = clean
    noisy = calib.range_data_from_simlog(_log(outlier_fraction=0.1))
    fit_o = calib.fit_range_model(noisy, seg)
    assert fit_o.ok.all(), fit_o.messages()
    s0, s1 = np.median(fit.value("sigma")), np.median(fit_o.value("sigma"))
    assert abs(s1 / s0 - 1) < 0.10, (s0, s1)
    assert np.median(fit_o.value("w_rand")) > 0.05  # the uniform floor took the outliers


def test_range_data_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="range must have shape"):
        calib.range_data(np.zeros(3, np.int32), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(2),
                         min_range=0.03, max_range=3.0)


def test_beam_mixture_rejects_a_bad_opening_angle():
    with pytest.raises(ValueError, match="fov"):
        calib.beam_mixture(fov=4.0)


@pytest.mark.parametrize("a", [0.2, 0.6])
def test_absorption_is_recovered_within_5_percent(a):
    log = calib.echo_intensity_log(n=3000, absorption_db_per_m=a, seed=4)
    fit = calib.fit_absorption(log.range, log.intensity, log.material, materials=log.materials)
    assert fit.ok.all(), fit.messages()
    assert abs(fit.value("absorption_db_per_m") / a - 1) < 0.05
    for name, c in zip(log.materials, log.reflection):
        assert abs(fit.value(f"C_{name}") - c) < 0.05
    assert 0 < fit.error("absorption_db_per_m") < 0.05 * a


def test_a_fit_out_of_steps_is_reported_not_raised():
    log = calib.echo_intensity_log(n=500, seed=1)
    fit = calib.fit_absorption(log.range, log.intensity, log.material, init_db_per_m=20.0, max_steps=1)
    assert int(fit.result) != 0
    assert not fit.ok.all()
    assert "max" in fit.messages()[0]


def _grid_and_beams(log):
    """The 6 x 4 m rooms' grid and a log's readings as beams (true poses)."""
    grid = jf.make_grid((-0.2, -0.2), 0.03, (148, 214))
    p, us = log.us_pose_true, log.ultrasound
    beams = jf.make_beams(p[:, 0], p[:, 1], p[:, 2], log.us_range, min_range=us.min_range, max_range=us.max_range,
                          fov=us.fov)
    return grid, beams


def _calibration_run(duration: float):
    """A seeded SRF08 calibration log, its room's grid and its readings as beams (true poses)."""
    log = calib.srf08_calibration_log(fov=TRUE_FOV, range_noise=TRUE_SIGMA, duration=duration, seed=2)
    return (log, *_grid_and_beams(log))


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_inverse_fit_of_forouher_model_succeeds_on_a_simulated_log():
    log, grid, beams = _calibration_run(15.0)
    table = calib.occupancy_table(grid, ground_truth(log.world, grid).any, beams, d_min=-0.6, d_max=0.12)
    assert float(table.base_rate) < 0.2
    t = np.asarray(calib.target(table))
    assert t[: t.shape[0] // 2].max() < 0.2  # well in front of the echo: free
    inv = calib.fit_inverse_model(table, jf.ForouherGaussian())
    assert inv.fit.ok.all(), inv.fit.messages()
    assert 0.005 < float(inv.model.sigma_r) < 0.08
    jf.check_model(inv.model)
    _check_bounded_fit(inv.fit, table.half_angle)


def _occupied_before_the_echo(log) -> float:
    grid, beams = _grid_and_beams(log)
    t = calib.occupancy_table(grid, ground_truth(log.world, grid).any, beams, d_min=-0.6, d_max=0.12)
    d, f, n = np.asarray(t.d), np.asarray(t.freq, np.float64), np.asarray(t.count, np.float64)
    m = d < -0.1
    return float((f[m] * n[m]).sum() / n[m].sum())


def test_office_run_has_occupied_cells_before_the_echo_where_the_diffuse_room_has_none():
    # In the diffuse room every surface in the cone echoes, so every cell short of the first
    # echo is free; the office's painted walls and glass, met past their specular limits,
    # leave occupied cells there, which is what the glass-pane robot's clearing must be fitted to.
    diffuse = calib.srf08_calibration_log(fov=TRUE_FOV, range_noise=TRUE_SIGMA, duration=15.0, seed=2)
    office = calib.office_calibration_log(duration=15.0, seed=2)
    assert office.ultrasound.n == I.ultrasound_array().n  # the glass-pane robot's array
    assert _occupied_before_the_echo(diffuse) == 0.0
    assert _occupied_before_the_echo(office) > 0.004
    again = calib.office_calibration_log(duration=15.0, seed=2)
    np.testing.assert_array_equal(again.us_range, office.us_range)


def test_office_holdout_route_is_another_loop_and_bad_arguments_are_named():
    a, b = calib.office_route(), calib.office_holdout_route()
    assert a.waypoints.shape != b.waypoints.shape or not np.allclose(a.waypoints, b.waypoints)
    log = calib.office_calibration_log(duration=5.0, seed=3, route=b)
    np.testing.assert_allclose(log.pose_true[0, :2], b.waypoints[0], atol=1e-6)
    with pytest.raises(ValueError, match="route must be a jaxfusion.sim.indoor.Route, got list"):
        calib.office_calibration_log(route=[(0.0, 0.0), (1.0, 0.0)])
    with pytest.raises(ValueError, match="duration must be > 0 s, got -1.0"):
        calib.office_calibration_log(duration=-1.0)


def _check_bounded_fit(fit, half):
    """Every value inside its bound, every error finite unless its parameter is flagged as
    pinned, and every pinned parameter named in the notes."""
    wmax = calib.ANGLE_BOUND * half
    lims = {"amp_occ": 0.5, "amp_free": 0.5, "sigma_theta": wmax, "sigma_theta_free": wmax,
            "free_scale": calib.FREE_SCALE_BOUND, "sigma_r": np.inf}
    for name, hi in lims.items():
        v = float(fit.value(name))
        assert 0 < v <= hi * (1 + 1e-6), (name, v)
        if fit.pinned(name) == 0:
            assert np.isfinite(fit.error(name)) and fit.error(name) > 0, (name, fit.error(name))
        else:
            assert name in fit.notes()[0]
    doc = fit.to_json()
    assert doc["params"]["sigma_theta"]["bounds"] == [0.0, pytest.approx(wmax)]


def _forouher_table(true, half, *, count=2000, base=0.1, seed=0):
    """A table of Bernoulli draws whose occupancy odds follow ``true`` exactly: ``count``
    cells per (d, theta) bin at R = 1 m, 0.03 m bins, occupied with the frequency whose
    odds against ``base`` give the model's probability (the inverse of :func:`calib.target`)."""
    res = 0.03
    d = jnp.asarray(-0.9 + (np.arange(34) + 0.5) * res, jnp.float32)
    th = jnp.asarray((np.arange(6) + 0.5) * half / 6, jnp.float32)
    R = jnp.ones((34, 6), jnp.float32)
    n = jnp.full((34, 6), float(count), jnp.float32)
    empty = calib.OccupancyTable(d=d, theta=th, freq=jnp.zeros_like(R), count=n, R=R, base_rate=jnp.float32(base),
                                 half_angle=half, resolution=res)
    p = np.asarray(calib.predicted(true, jnp.float32(half), empty, False), np.float64)
    logit = lambda x: np.log(x) - np.log1p(-x)  # noqa: E731
    freq = 1 / (1 + np.exp(-(logit(p) + logit(base))))
    k = np.random.default_rng(seed).binomial(count, freq)
    return eqx.tree_at(lambda t: t.freq, empty, jnp.asarray(k / count, jnp.float32))


def test_inverse_fit_recovers_in_range_forouher_widths_with_calibrated_errors():
    half = math.radians(17.5)
    true = jf.ForouherGaussian(amp_occ=0.3, amp_free=0.25, sigma_r=0.03, sigma_theta=0.15, sigma_theta_free=0.2,
                               free_scale=0.7)
    fit = calib.fit_inverse_model(_forouher_table(true, half, seed=5), jf.ForouherGaussian()).fit
    assert fit.ok.all(), fit.messages()
    assert fit.notes() == [""]  # nothing pinned
    for name in fit.names:
        t, v, e = float(getattr(true, name)), float(fit.value(name)), float(fit.error(name))
        # 2000 draws per bin give 1-5 % errors (seeds 0-5 land within 2 sigma); 10 % and
        # 4 sigma leave room without hiding a bias or a wrong error bar
        assert abs(v / t - 1) < 0.10, (name, t, v)
        assert np.isfinite(e) and abs(v - t) < 4 * e, (name, t, v, e)


def test_inverse_fit_pins_a_width_the_data_cannot_see_at_its_bound():
    half = math.radians(17.5)
    flat = jf.ForouherGaussian(amp_occ=0.3, amp_free=0.25, sigma_r=0.03, sigma_theta=50.0, sigma_theta_free=0.2,
                               free_scale=0.7)  # no fall-off with bearing on the marking side
    fit = calib.fit_inverse_model(_forouher_table(flat, half, seed=1), jf.ForouherGaussian()).fit
    assert fit.ok.all(), fit.messages()
    assert fit.pinned("sigma_theta") == 1
    assert float(fit.value("sigma_theta")) <= calib.ANGLE_BOUND * half * (1 + 1e-6)
    assert np.isnan(fit.error("sigma_theta"))
    assert "sigma_theta at its upper bound" in fit.notes()[0]
    assert fit.to_json()["params"]["sigma_theta"]["at_bound"] == "upper"
    _check_bounded_fit(fit, half)
    assert abs(float(fit.value("sigma_r")) / 0.03 - 1) < 0.10  # the others are still recovered


def test_json_round_trip(tmp_path):
    model = jf.ForouherGaussian(sigma_r=0.025, amp_occ=0.4)
    path = calib.save_params(tmp_path / "cal.json", {"inverse_model": calib.model_to_params(model), "fov": 0.6,
                                                     "underwater": {"absorption_db_per_m": 0.2,
                                                                    "reflection": {"Clay": 0.67}}})
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]  # no temporary file left
    back = calib.model_from_params(path)
    assert isinstance(back, jf.ForouherGaussian)
    assert float(back.sigma_r) == pytest.approx(0.025) and float(back.amp_occ) == pytest.approx(0.4)
    kw = calib.fusion_kwargs(calib.load_params(path))
    assert kw["max_fov"] == pytest.approx(0.6)
    jf.fusion_params(**kw)  # the pipeline accepts it


def test_malformed_json_names_the_file_and_the_line(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{"format": "jaxfusion.calibration",\n "version": 1,\n "fov": }\n')
    with pytest.raises(ValueError, match=r"broken\.json: line 3 column"):
        calib.load_params(p)


def test_bad_value_names_the_file_and_the_key(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"format": "jaxfusion.calibration", "version": 1,
                             "inverse_model": {"type": "LeeSonarModel", "params": {"eps": "wide"}}}))
    with pytest.raises(ValueError, match=r"bad\.json: at inverse_model\.params\.eps"):
        calib.load_params(p)
    p.write_text(json.dumps({"format": "jaxfusion.calibration", "version": 1,
                             "inverse_model": {"type": "Sonar9000", "params": {}}}))
    with pytest.raises(ValueError, match=r"bad\.json: at inverse_model\.type"):
        calib.load_params(p)


@pytest.mark.parametrize("underwater, match", [
    ({"reflection": 1.5}, r"at underwater\.reflection: must be an object of bottom material"),
    ({"reflection": {"Clay": 1.5}}, r"at underwater\.reflection\.Clay: a reflection coefficient lies in \[-1, 1\]"),
    ({"reflection": {"Clay": "hard"}}, r"at underwater\.reflection\.Clay: must be a finite number"),
])
def test_a_bad_underwater_reflection_names_the_file_and_the_key(tmp_path, underwater, match):
    # found by fuzzing: "reflection": 1.5 raised AttributeError
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"format": "jaxfusion.calibration", "version": 1, "underwater": underwater}))
    with pytest.raises(ValueError, match=r"bad\.json: " + match):
        calib.load_params(p)


def test_a_params_file_that_is_not_utf8_names_the_file_line_and_byte(tmp_path):
    p = tmp_path / "latin.json"
    p.write_bytes(b'{"format": "jaxfusion.calibration",\n "version": 1, "note": "20\xb0C"}\n')
    with pytest.raises(ValueError, match=r"latin\.json: line 2: not UTF-8 text \(byte 0xb0 at offset 62\)"):
        calib.load_params(p)


@pytest.mark.parametrize("doc, match", [
    ({"inverse_model": {"type": ["LeeSonarModel"]}}, r"bad\.json: at inverse_model\.type: must be one of"),
    ({"inverse_model": {"type": {}}}, r"bad\.json: at inverse_model\.type: must be one of"),
    ({}, r"bad\.json: params hold no inverse_model"),
    ({"fov": 10 ** 400}, r"bad\.json: at fov: must be a finite number"),
    ({"range_model": {"sensors": [{"sigma": -10 ** 400}]}}, r"bad\.json: at range_model\.sensors\[0\]\.sigma: must be a finite"),
])
def test_a_params_file_without_a_usable_model_names_the_file(tmp_path, doc, match):
    # found by fuzzing (benchmarks/fuzz_readers.py): a list as the type raised TypeError
    # (unhashable), an int of 400 digits OverflowError, and a file with no inverse_model did not
    # say which file
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"format": "jaxfusion.calibration", "version": 1, **doc}))
    with pytest.raises(ValueError, match=match):
        calib.model_from_params(p)


def test_save_refuses_invalid_params_and_keeps_the_old_file(tmp_path):
    p = tmp_path / "cal.json"
    calib.save_params(p, {"fov": 0.5})
    with pytest.raises(ValueError, match="fov"):
        calib.save_params(p, {"fov": 5.0})
    assert calib.load_params(p)["fov"] == 0.5
    assert sorted(os.listdir(tmp_path)) == ["cal.json"]


def test_occupancy_table_counts_only_masked_cells_and_checks_the_mask_shape():
    log, grid, beams = _calibration_run(10.0)
    occ = ground_truth(log.world, grid).any
    full = calib.occupancy_table(grid, occ, beams)
    west = np.zeros(grid.shape, bool)
    west[:, : grid.shape[1] // 2] = True
    a = calib.occupancy_table(grid, occ, beams, mask=west)
    b = calib.occupancy_table(grid, occ, beams, mask=~west)
    np.testing.assert_allclose(np.asarray(a.count) + np.asarray(b.count), np.asarray(full.count))
    with pytest.raises(ValueError, match="mask must have the grid's shape"):
        calib.occupancy_table(grid, occ, beams, mask=west[:-1])


def test_no_worse_rule_names_each_broken_condition():
    no_worse = calib.no_worse
    base = {"pane_detection": 0.95, "other_detection": 0.50, "false_positive_cells": 40,
            "pane_width": 1.20, "pane_real_width": 1.00}
    assert no_worse(base, dict(base, pane_detection=0.946, false_positive_cells=10, pane_width=1.22)) == []
    broken = no_worse(base, dict(base, pane_detection=0.94, other_detection=0.49, false_positive_cells=41,
                                 pane_width=0.76))
    assert [b.split(" ")[0] for b in broken] == ["pane", "other-object", "false", "pane"]
    assert "0.24 m > 0.20 m" in broken[-1]
    assert no_worse(base, dict(base, pane_detection=float("nan")))[0].startswith("pane detection nan")


@pytest.mark.slow  # three solver compilations: over 5 s on 2 cores
def test_batched_inverse_fits_of_tables_with_different_half_angles_equal_one_at_a_time():
    true = jf.ForouherGaussian(amp_occ=0.3, amp_free=0.25, sigma_r=0.03, sigma_theta=0.15, sigma_theta_free=0.2,
                               free_scale=0.7)
    halves = [math.radians(17.5), math.radians(25.0)]
    tables = [_forouher_table(true, h, seed=5 + k) for k, h in enumerate(halves)]
    many = calib.fit_inverse_models(tables, jf.ForouherGaussian())
    for t, h, m in zip(tables, halves, many):
        one = calib.fit_inverse_model(t, jf.ForouherGaussian()).fit
        assert m.fit.ok.all() and m.fit.notes() == one.notes()
        # the same least squares with bearings in units of the half-angle: equal to float rounding
        np.testing.assert_allclose(np.asarray(m.fit.params), np.asarray(one.params), rtol=2e-3)
        np.testing.assert_allclose(np.asarray(m.fit.stderr), np.asarray(one.stderr), rtol=2e-2)
        assert m.fit.to_json()["params"]["sigma_theta"]["bounds"] == [0.0, pytest.approx(calib.ANGLE_BOUND * h)]
    with pytest.raises(ValueError, match="non-empty list of OccupancyTable"):
        calib.fit_inverse_models([], jf.ForouherGaussian())


@pytest.mark.slow  # five table compilations: over 5 s on 2 cores
def test_per_sensor_occupancy_tables_bin_each_sensor_at_its_own_opening_angle():
    log, grid, beams = _calibration_run(10.0)
    occ = ground_truth(log.world, grid).any
    full = calib.occupancy_table(grid, occ, beams)
    sensor = np.arange(beams.n) % 2
    a, b = calib.occupancy_tables(grid, occ, beams, sensor, 2)
    # one sensor's readings split in two: the counts add up to the one table, bit for bit
    np.testing.assert_array_equal(np.asarray(a.count) + np.asarray(b.count), np.asarray(full.count))
    (one,) = calib.occupancy_tables(grid, occ, beams, np.zeros(beams.n, np.int32), 1)
    np.testing.assert_array_equal(np.asarray(one.freq), np.asarray(full.freq))
    wide = eqx.tree_at(lambda q: q.fov, beams, jnp.where(jnp.asarray(sensor) == 1, beams.fov * 1.5, beams.fov))
    a2, b2 = calib.occupancy_tables(grid, occ, wide, sensor, 2)
    np.testing.assert_array_equal(np.asarray(a2.count), np.asarray(a.count))  # the wider window changes nothing
    assert b2.half_angle == pytest.approx(1.5 * b.half_angle) and float(b2.count.sum()) > float(b.count.sum())
    with pytest.raises(ValueError, match="the beams of sensor 0 must share one opening angle"):
        calib.occupancy_tables(grid, occ, wide, np.zeros(beams.n, np.int32), 1)
    # binned on the device (scatter-adds) and indexed there (the default: bins computed where
    # the cells are rasterised, counted on the host) against the host's NumPy loop (the
    # reference): the same cells, but XLA rounds (r - R - d_min) / res its own way, so a cell on
    # a bin's edge may land in the next bin (2 of 240 bins moved one cell of ~1,600 in this
    # run): each bin's count within 0.2 %, its frequency within 0.002, its mean reading within
    # 1e-3 relative
    host = calib.occupancy_tables(grid, occ, wide, sensor, 2, chunk=64, pooled_half=0.3, binning="numpy")
    dev = calib.occupancy_tables(grid, occ, wide, sensor, 2, device=True, chunk=100, pooled_half=0.3)
    idx = calib.occupancy_tables(grid, occ, wide, sensor, 2, chunk=100, pooled_half=0.3)
    for h, d, i in zip(host, dev, idx):
        assert float(d.count.sum()) == float(h.count.sum())
        for other in (d, i):
            np.testing.assert_allclose(np.asarray(other.count), np.asarray(h.count), rtol=2e-3, atol=1)
            np.testing.assert_allclose(np.asarray(other.freq), np.asarray(h.freq), atol=2e-3)
            np.testing.assert_allclose(np.asarray(other.R), np.asarray(h.R), rtol=1e-3)
        np.testing.assert_allclose(np.asarray(i.count).sum(), np.asarray(h.count).sum(), rtol=1e-4)
    with pytest.raises(ValueError, match="binning must be 'indexed', 'numpy' or 'device', got 'gpu'"):
        calib.occupancy_tables(grid, occ, wide, sensor, 2, binning="gpu")
    pooled = host[-1]
    np.testing.assert_array_equal(np.asarray(pooled.count), np.asarray(host[0].count) + np.asarray(host[1].count))
    assert pooled.half_angle == 0.3
