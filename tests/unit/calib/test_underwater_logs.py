"""Underwater calibration from recordings (calib.underwater_logs): synthetic truth through a
jaxfusion log and a Humminbird-like recording, what a small depth span cannot identify, and
the exit codes of ``jaxfusion calibrate underwater REC``."""

import dataclasses
import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import calib
from calib import underwater_logs as U
from jaxfusion import cli
from jaxfusion.io import humminbird as H
from jaxfusion.io.log import LogWriter
from jaxfusion.underwater import acoustics as A

# the truth of the synthetic runs: a Lee et al. Clay bottom under 20 log R spreading
TRUTH = {"source_level_db": 60.0, "spreading_n": 2.0, "reflection_c": 0.67}


def _echo_log(path, depth, *, spacing=0.025, n_samples=None, metadata=None, absorption, seed=1, **kw):
    n_samples = n_samples or int(2.0 * depth.max() / spacing) + 60
    prof = U.simulate_echo_profiles(depth, spacing_m=spacing, n_samples=n_samples,
                                    source_level_db=TRUTH["source_level_db"], spreading_n=TRUTH["spreading_n"],
                                    absorption_db_per_m=absorption, reflection_c=TRUTH["reflection_c"], seed=seed,
                                    **kw)
    with LogWriter(path, metadata=metadata or {}) as w:
        w.add_sensor("sonar0", "sonar", x=0.0, y=0.0, pitch=math.pi / 2)
        for i, p in enumerate(prof):
            w.write_echo(float(i) * 0.1, "sonar0", p.astype(np.float32), spacing=spacing)
    return path


@pytest.fixture(scope="module")
def deep_sea_log(tmp_path_factory):
    """400 pings over 2-40 m of sea water at 200 kHz, 10 deg C: absorption at Francois-Garrison's value."""
    rng = np.random.default_rng(7)
    depth = rng.uniform(2.0, 40.0, 400)
    a = U.francois_garrison_db_per_m(200e3, 10.0, 35.0, 20.0)
    path = _echo_log(tmp_path_factory.mktemp("uw") / "sea.jflog", depth, absorption=a, spacing=0.04, pulse_m=0.16,
                     metadata={"frequency_hz": 200e3, "water_type": "salt"})
    return path, a


def test_synthetic_log_recovers_source_level_spreading_absorption_and_reflection(deep_sea_log):
    path, a_true = deep_sea_log
    echoes = calib.read_bottom_echoes([path])
    assert list(echoes) == ["sonar0"]
    e = echoes["sonar0"]
    assert e.n_pings == 400 and e.n_second == 400 and e.n_clipped == 0 and e.frequency_hz == 200e3
    ef = calib.fit_bottom_echoes(e, temperature_c=10.0)
    assert ef.ok and ef.conditions["salinity_ppt"] == 35.0  # from the log's water type
    rows = {r["parameter"]: r for r in ef.rows}
    # stated tolerances: 0.5 dB source level, 0.1 in n, 10 % absorption, 0.03 in |C|
    assert abs(rows["source_level_db"]["value"] - TRUTH["source_level_db"]) < 0.5
    assert abs(rows["spreading_n"]["value"] - TRUTH["spreading_n"]) < 0.1
    assert abs(rows["absorption_db_per_m"]["value"] - a_true) < 0.1 * a_true
    assert abs(rows["reflection_c"]["value"] - TRUTH["reflection_c"]) < 0.03
    assert all(r["identified"] for r in ef.rows)
    assert ef.fit_fixed is None  # identified: no refit at Francois-Garrison
    # Table 2 crowds here (Sandstone 0.66, Clay 0.67, Concrete 0.68): the material named is one within the tolerance
    named = rows["reflection_c"]["why"].split("material ")[1].split(" (")[0]
    assert abs(abs(A.material(named).c) - TRUTH["reflection_c"]) < 0.03


def test_lm_fit_and_standard_errors_match_a_numpy_least_squares_reference(deep_sea_log):
    e = calib.read_bottom_echoes([deep_sea_log[0]])["sonar0"]
    ef = calib.fit_bottom_echoes(e, temperature_c=10.0)
    k, r = e.order.astype(float), e.range_m
    X = np.stack([np.ones_like(r), -k, -10 * np.log10(r), -2 * r], 1)
    ref, *_ = np.linalg.lstsq(X, e.level_db, rcond=None)
    res = e.level_db - X @ ref
    cov = np.linalg.inv(X.T @ X) * (res @ res) / (len(r) - 4)
    np.testing.assert_allclose(np.asarray(ef.fit.params, np.float64), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ef.fit.stderr, np.float64), np.sqrt(np.diag(cov)), rtol=1e-4)


def test_without_surface_multiples_only_the_echo_level_at_1m_is_identified(deep_sea_log):
    e = calib.read_bottom_echoes([deep_sea_log[0]], second=False)["sonar0"]
    ef = calib.fit_bottom_echoes(e, temperature_c=10.0)
    rows = {r["parameter"]: r for r in ef.rows}
    for name in ("source_level_db", "bottom_loss_db", "reflection_c"):
        assert not rows[name]["identified"] and math.isnan(rows[name]["stderr"])
    assert rows["echo_level_1m_db"]["identified"]
    assert abs(rows["echo_level_1m_db"]["value"] - (60.0 + 10 * math.log10(0.67))) < 0.5
    assert "no surface multiples" in rows["reflection_c"]["why"]


# ---- a Humminbird-like recording: uint8 counts proportional to dB, clipped at 255 ---------------

def _son_record(num, t_ms, depth_m, counts):
    tags = [(0x80, struct.pack(">i", num)), (0x81, struct.pack(">i", t_ms)),
            (0x82, struct.pack(">i", -12_380_000)), (0x83, struct.pack(">i", 4_430_000 + num)),
            (0x84, struct.pack(">hh", 1, 900)), (0x85, struct.pack(">hh", 1, 20)),
            (0x87, struct.pack(">i", int(round(depth_m * 10)))), (0x50, bytes([1])),
            (0x92, struct.pack(">i", 200_000)), (0xA0, struct.pack(">I", len(counts)))]
    return H.MAGIC + b"".join(bytes([t]) + v for t, v in tags) + b"\x21" + bytes(counts)


def _dat(water_code=0):
    b = bytearray(64)
    b[0], b[1] = 0xC1, water_code
    b[20:32] = struct.pack(">iii", 1_382_657_324, -12_380_000, 4_430_000)
    b[32:42] = b"R00001.SON"
    b[44:52] = struct.pack(">ii", 400, 40_000)
    return bytes(b)


def _humminbird(folder, depth_m, *, n_samples=800, spacing=0.02, offset_db=20.0, with_samples=True):
    """A recording folder: .DAT (fresh water) and B001.SON of 200 kHz pings whose counts are
    ``(level_dB - offset_db) / DB_PER_COUNT`` clipped to 0..255 (the echoes at 1 m saturate),
    with 2 dB of speckle per echo (the residual RMS of the Lake Powell fits is 1.6-2 dB) and
    Francois-Garrison's 0.011 dB/m."""
    folder.mkdir()
    prof = U.simulate_echo_profiles(depth_m, spacing_m=spacing, n_samples=n_samples, source_level_db=52.0,
                                    spreading_n=TRUTH["spreading_n"], absorption_db_per_m=0.011,
                                    reflection_c=TRUTH["reflection_c"], speckle_db=2.0, seed=3)
    counts = np.clip(np.rint((10 * np.log10(prof) - offset_db) / U.DB_PER_COUNT), 0, 255).astype(np.uint8)
    recs = [_son_record(i, 100 * i, d, c.tobytes() if with_samples else b"") for i, (d, c) in
            enumerate(zip(np.round(depth_m, 1), counts))]
    (folder / "B001.SON").write_bytes(b"".join(recs))
    (folder / "R00001.DAT").write_bytes(_dat())
    return folder


@pytest.fixture(scope="module")
def shallow_lake(tmp_path_factory):
    """400 pings over 1.0-6.6 m of fresh water at 200 kHz, the span of the Lake Powell recording."""
    depth = np.round(np.random.default_rng(11).uniform(1.0, 6.6, 400), 1)
    return _humminbird(tmp_path_factory.mktemp("hb") / "lake", depth)


def _run(capsys, *argv):
    rc = cli.main(["calibrate", "underwater", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_small_depth_span_reports_absorption_not_identified(shallow_lake, tmp_path, capsys):
    rc, out, err = _run(capsys, shallow_lake, "--out", tmp_path / "P.json")
    assert rc == cli.EXIT_OK, err
    line = next(x for x in out.splitlines() if x.startswith("absorption_db_per_m"))
    assert "NO" in line and "too small to measure absorption" in line
    assert "200 kHz (the recording)" in out and "0.5 ppt (the recording's water type (fresh))" in out
    assert "clipped at the samples' ceiling 255" in out
    assert "optimistix LevenbergMarquardt: successful" in out
    doc = calib.load_params(tmp_path / "P.json")
    uw = doc["underwater"]
    fg = U.francois_garrison_db_per_m(200e3, 15.0, 0.5, uw["beams"]["B001"]["conditions"]["depth_m"])
    assert uw["absorption_from"] == "francois_garrison" and uw["absorption_db_per_m"] == pytest.approx(fg)
    table = {r["parameter"]: r for r in uw["beams"]["B001"]["table"]}
    assert not table["absorption_db_per_m"]["identified"]
    # the multiples still give the reflection, and the spreading at the predicted absorption
    assert abs(table["reflection_c"]["value"] - TRUTH["reflection_c"]) < 0.05 and table["reflection_c"]["identified"]
    assert abs(table["spreading_n_at_fg_absorption"]["value"] - TRUTH["spreading_n"]) < 0.2
    ((named, c),) = uw["reflection"].items()
    assert c == table["reflection_c"]["value"] and abs(abs(A.material(named).c) - TRUTH["reflection_c"]) < 0.03
    assert doc["calibration"]["inputs"]["recordings"] == [str(shallow_lake)]
    assert doc["fits"]["underwater_B001"]["message"] == ["successful"]


def test_frequency_temperature_and_salinity_flags_override_the_recording(shallow_lake, tmp_path, capsys):
    rc, out, _ = _run(capsys, shallow_lake, "--out", tmp_path / "P.json", "--frequency", "83000",
                      "--temperature", "4", "--salinity", "2")
    assert rc == cli.EXIT_OK
    cond = json.loads((tmp_path / "P.json").read_text())["underwater"]["beams"]["B001"]["conditions"]
    assert (cond["frequency_hz"], cond["temperature_c"], cond["salinity_ppt"]) == (83000.0, 4.0, 2.0)
    assert cond["frequency_from"] == "given" and "83 kHz (given)" in out


def test_recording_without_amplitude_samples_exits_3_naming_the_file(tmp_path, capsys):
    folder = _humminbird(tmp_path / "empty", np.linspace(1.0, 5.0, 20), with_samples=False)
    rc, out, err = _run(capsys, folder, "--out", tmp_path / "P.json")
    assert rc == cli.EXIT_INPUT
    assert len(err.strip().splitlines()) == 1
    assert "B001.SON" in err and "no echo-amplitude samples" in err
    assert not (tmp_path / "P.json").exists()


def test_log_without_echo_profiles_exits_3_naming_the_log(tmp_path, capsys):
    with LogWriter(tmp_path / "dry.jflog") as w:
        w.add_sensor("sonar0", "sonar", x=0.0, y=0.0)
        w.write_ranges(0.0, "sonar0", 3.0, min_range=0.1, max_range=10.0, fov=0.3)
    rc, _, err = _run(capsys, tmp_path / "dry.jflog", "--out", tmp_path / "P.json")
    assert rc == cli.EXIT_INPUT
    assert len(err.strip().splitlines()) == 1 and "dry.jflog" in err and "no echo profiles" in err


def test_a_fit_that_fails_exits_1_with_optimistix_message_and_parameters(shallow_lake, tmp_path, capsys):
    rc, out, err = _run(capsys, shallow_lake, "--out", tmp_path / "P.json", "--max-steps", "1")
    assert rc == cli.EXIT_FAILED
    assert "max_steps_reached" in err and "parameters at failure: source_level_db=" in err
    assert "yes:" not in out and "the fit failed" in out  # nothing judged identified at a failed fit
    assert not (tmp_path / "P.json").exists()


def test_simulated_calibration_refuses_a_recording(shallow_lake, tmp_path, capsys):
    rc, _, err = _run(capsys, shallow_lake, "--simulated", "--out", tmp_path / "P.json")
    assert rc == cli.EXIT_USAGE and "--simulated" in err


def test_bad_detection_arguments_raise_naming_the_argument():
    with pytest.raises(ValueError, match="spacing_m must be > 0"):
        calib.detect_bottom_echoes(np.ones((2, 10)), np.ones((2, 10), bool), 0.0)
    with pytest.raises(ValueError, match="amplitude must be 'linear' or 'db'"):
        calib.detect_bottom_echoes(np.ones((2, 10)), np.ones((2, 10), bool), 0.1, amplitude="volts")
    with pytest.raises(ValueError, match="amplitude must be 'auto', 'db' or 'linear'"):
        calib.read_bottom_echoes([], amplitude="volts")


def test_detection_finds_each_echo_at_its_range_and_level_without_speckle():
    depth = np.array([2.0, 3.5, 5.0, 7.25])
    prof = U.simulate_echo_profiles(depth, spacing_m=0.025, n_samples=700, source_level_db=60.0, spreading_n=2.0,
                                    absorption_db_per_m=0.05, reflection_c=0.67, speckle_db=0.0, seed=0)
    det = calib.detect_bottom_echoes(prof, np.ones(prof.shape, bool), 0.025)
    assert det["ok1"].all() and det["ok2"].all() and not det["clipped1"].any()
    np.testing.assert_allclose(det["range_m"], depth, atol=0.025)  # within one sample
    for k, key in ((1, "level1_db"), (2, "level2_db")):
        want = 60.0 + 10 * k * np.log10(0.67) - 20 * np.log10(k * depth) - 2 * 0.05 * k * depth
        np.testing.assert_allclose(det[key], want, atol=0.05)


@settings(max_examples=8, deadline=None)
@given(shift=st.floats(-30.0, 30.0), scale=st.floats(0.5, 2.0))
def test_a_gain_offset_moves_only_the_source_level_and_a_count_scale_scales_every_db_figure(deep_sea_log, shift,
                                                                                              scale):
    e = calib.read_bottom_echoes([deep_sea_log[0]])["sonar0"]
    base = np.asarray(calib.fit_bottom_echoes(e, temperature_c=10.0).fit.params, np.float64)
    moved = dataclasses.replace(e, level_db=e.level_db * scale + shift)
    got = np.asarray(calib.fit_bottom_echoes(moved, temperature_c=10.0).fit.params, np.float64)
    np.testing.assert_allclose(got, base * scale + np.array([shift, 0, 0, 0]), rtol=1e-4, atol=1e-4)


def test_sample_spacing_estimate_says_when_the_pings_hold_no_samples():
    with pytest.raises(ValueError, match="amplitude holds no echo samples"):
        H.estimate_sample_spacing(np.array([2.0, 3.0]), np.zeros((2, 0), np.uint8), np.zeros((2, 0), bool))
