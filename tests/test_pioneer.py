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
