"""Tests of the real 8-sonar Pioneer log reader and the map it gives (skipped without the data)."""

import numpy as np
import pytest

import calib
import jaxfusion as jf


@pytest.fixture
def pioneer(shared_data):
    folder = shared_data / "pioneer-8-sonar"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    return folder


def test_reader_counts(pioneer):
    log = calib.read_pioneer(pioneer)
    c = log.counts()
    assert c["lines"] == 413 and c["readings"] == 413 * 8
    assert c["no_echo"] == int(np.sum(log.raw_mm == 5110)) > 0
    assert c["echo"] + c["no_echo"] + c["out_of_range"] == c["readings"]
    assert np.all(np.isposinf(log.range[log.raw_mm == 5110]))
    np.testing.assert_allclose(log.pose[0], 0.0)
    assert log.pose[:, 0].max() == pytest.approx(16.889)
    np.testing.assert_allclose(np.degrees(log.bearing), calib.BEARINGS_DEG)
    b = log.beams()
    assert b.n == 413 * 8


def test_reader_names_the_file_and_line_of_a_bad_row(tmp_path, pioneer):
    (tmp_path / "measurement.txt").write_text((pioneer / "measurement.txt").read_text())
    lines = (pioneer / "poses.txt").read_text().splitlines()
    lines[4] = "1 2 three 4"
    (tmp_path / "poses.txt").write_text("\n".join(lines))
    with pytest.raises(ValueError, match=r"poses\.txt: line 5"):
        calib.read_pioneer(tmp_path)


def test_reference_map_and_mapped_iou_above_floor(pioneer):
    ref = calib.reference_map(pioneer / "Map_reference_output.png")
    assert ref.occupied.shape == (150, 300)
    assert 500 < ref.occupied.sum() < 5000 and ref.free.sum() > 5000
    log = calib.read_pioneer(pioneer)
    grid = calib.pioneer_grid()
    model = jf.TextbookModel()
    cfg = jf.make_config(grid.resolution, 5.0, calib.BEAM_WIDTH_RAD, model)
    lo, counts = jf.integrate_sequential(cfg, grid, model, log.beams(), jf.empty_logodds(grid))
    lo = np.asarray(lo)
    iou, _ = calib.occupied_iou(lo > 1e-6, ref.occupied, max_shift=2)
    free_iou, _ = calib.occupied_iou(lo < -1e-6, ref.free)
    assert iou > 0.08, iou
    assert free_iou > 0.4, free_iou


def test_reimplemented_udacity_rules_reproduce_the_reference_png(pioneer):
    log = calib.read_pioneer(pioneer)
    png = calib.reference_map(pioneer / "Map_reference_output.png")
    ours, lo = calib.udacity_reference_map(log)
    agree = calib.class_agreement(ours, png)
    # 99.8 % of cells agree; the rest are dots at class boundaries of the matplotlib figure
    assert agree["cells_agreeing"] > 0.99, agree
    assert agree["occupied"] > 0.95 and agree["free"] > 0.98, agree
    iou, shift = calib.occupied_iou(ours.occupied, png.occupied, max_shift=1)
    assert shift == (0, 0), (iou, shift)  # the reader's frame needs no shift
    np.testing.assert_array_equal(ours.unknown, lo == 0)


def _one_line_log(mm):
    raw = np.asarray([mm], np.int64)
    return calib.PioneerLog(time=np.zeros(1), pose=np.zeros((1, 3)), range=np.where(raw == 5110, np.inf, raw / 1e3),
                            raw_mm=raw, bearing=np.radians(np.asarray(calib.BEARINGS_DEG)),
                            raw_pose=np.zeros((1, 3), np.int64))


def test_udacity_rules_ignore_no_echo_readings_unless_asked_to_clear():
    log = _one_line_log([5110] * 8)
    ref, lo = calib.udacity_reference_map(log)
    assert not lo.any() and ref.unknown.all()
    cleared, lo_c = calib.udacity_reference_map(log, no_echo="clear")
    assert cleared.free.sum() > 1000 and not cleared.occupied.any()


def test_udacity_rules_mark_the_nearest_bearing_sector_without_an_angular_limit():
    log = _one_line_log([1000, 5110, 5110, 5110, 5110, 5110, 5110, 5110])  # only the -90 deg sensor echoes
    ref, _ = calib.udacity_reference_map(log)
    grid = calib.pioneer_grid()
    i, j = np.nonzero(ref.occupied)
    y = grid.origin[1] + (i + 0.5) * grid.resolution
    x = grid.origin[0] + (j + 0.5) * grid.resolution
    bearing = np.degrees(np.arctan2(y, x))
    assert np.all(np.abs(np.hypot(x, y) - 1.0) < 0.1)
    # its sector runs from half-way to -37.5 deg (-63.75) round to straight behind: far beyond -90 +- 10 deg
    assert bearing.min() < -170 and bearing.max() > -70
    limited, _ = calib.udacity_reference_map(log, half_angle=calib.BEAM_WIDTH_RAD / 2)
    assert 0 < limited.occupied.sum() < ref.occupied.sum() / 4


def test_beams_reject_an_unknown_no_echo_rule(pioneer):
    log = calib.read_pioneer(pioneer)
    assert np.isnan(np.asarray(log.beams(no_echo="ignore").range)[np.asarray(log.raw_mm == 5110).reshape(-1)]).all()
    with pytest.raises(ValueError, match="no_echo"):
        log.beams(no_echo="max")
    with pytest.raises(ValueError, match="no_echo"):
        calib.udacity_reference_map(log, no_echo="max")
