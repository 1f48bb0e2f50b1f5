"""Terrain grids from the real recordings in ../shared/data (skipped where that folder is absent)."""

import dataclasses

import numpy as np
import pytest

from jaxfusion.io import geotiff as G
from jaxfusion.underwater import pipeline as T


@pytest.fixture(scope="module")
def powell(shared_data):
    return T.humminbird_terrain(shared_data / "humminbird-lake-powell" / "test.DAT", resolution=0.5)


def test_humminbird_terrain_has_sane_depths_and_confidence(shared_data, powell):
    r = powell
    assert r.epsg == 32612  # UTM 12N, Lake Powell
    d = r.depth[np.isfinite(r.depth)]
    assert 0.3 < d.min() and d.max() < 8.0  # the unit reports 1.0-6.6 m
    assert r.coverage_m2 > r.raw_coverage_m2 > 50.0
    assert 0.3 < np.median(r.confidence) <= 1.0
    at = r.depth_at(r.x, r.y) - r.raw_depth
    assert np.nanmedian(np.abs(at)) < 0.35  # the grid follows the soundings


def test_geotiff_round_trip_keeps_depths_and_georeference(shared_data, powell, tmp_path):
    p = G.write_geotiff(tmp_path / "powell.tif", powell)
    back = G.read_geotiff(p)
    assert back["epsg"] == powell.epsg
    np.testing.assert_allclose(back["depth"][::-1], powell.depth, equal_nan=True)
    o = np.asarray(powell.grid.origin, np.float64)
    assert back["tiepoint"][3] == pytest.approx(powell.offset[0] + o[0])
    assert back["scale"][:2] == (powell.grid.resolution, powell.grid.resolution)
    assert p.with_suffix(".tfw").exists() and "UTM" in p.with_suffix(".prj").read_text()
    xyz = np.loadtxt(G.write_xyz(tmp_path / "powell.xyz", powell))
    assert len(xyz) == np.isfinite(powell.depth).sum() and xyz[:, 0].min() > 4e5


def test_nmea_track_terrain_and_crossings(shared_data):
    r = T.nmea_terrain(shared_data / "nmea-depth-signalk" / "plaka.log", window_m=200.0, resolution=0.5)
    d = r.depth[np.isfinite(r.depth)]
    assert len(r.x) > 50 and 1.0 < d.min() and d.max() < 40.0
    c = T.track_crossings(r, radius_m=5.0, min_dt_s=300.0)
    assert c.n_pairs > 0 and c.raw_median_abs_m < 1.0 and np.isfinite(c.grid_median_abs_m)


def test_terrain_io_errors_name_the_argument(shared_data, tmp_path, powell):
    with pytest.raises(ValueError, match="x, y and depth"):
        T.soundings_terrain(np.zeros(3), np.zeros(3), np.ones(2))
    with pytest.raises(ValueError, match="at least one finite"):
        T.soundings_terrain(np.zeros(2), np.zeros(2), np.array([np.nan, -1.0]))
    with pytest.raises(ValueError, match="max_cells"):
        T.soundings_terrain(np.array([0.0, 5000.0]), np.zeros(2), np.ones(2), resolution=0.1, max_cells=1000)
    with pytest.raises(ValueError, match="beam must be one of"):
        T.humminbird_terrain(shared_data / "humminbird-lake-powell" / "test.DAT", beam="B009")
    # a result without a CRS (soundings_terrain's default epsg=0): the module's map, its code taken off
    with pytest.raises(ValueError, match="result.epsg"):
        G.write_geotiff(tmp_path / "x.tif", dataclasses.replace(powell, epsg=0, crs_wkt=""))
    with pytest.raises(ValueError, match="no sounding falls"):
        T.nmea_terrain(shared_data / "nmea-depth-signalk" / "plaka.log", centre=(-1e7, -1e7))


def test_one_file_through_the_survey_path_gives_the_single_file_grid(shared_data, powell):
    """``jaxfusion terrain`` maps every source list through survey_files_terrain: one recording
    must give the grid its own function gives."""
    from jaxfusion.underwater.survey import survey_files_terrain

    r = survey_files_terrain(shared_data / "humminbird-lake-powell" / "test.DAT", resolution=0.5)
    np.testing.assert_array_equal(r.depth, powell.depth)
    assert r.epsg == powell.epsg and np.array_equal(r.offset, powell.offset) and set(r.line.tolist()) == {0}
    log = shared_data / "nmea-depth-signalk" / "plaka.log"
    a, b = survey_files_terrain(log), T.nmea_terrain(log)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert a.summary["sources"][0]["used"] == b.summary["used"] and a.sources == b.sources == (str(log),)
    with pytest.raises(ValueError, match=r"beam must be one of \['B000', 'B001'\] \(in .*test.DAT\), got 'B009'"):
        survey_files_terrain(shared_data / "humminbird-lake-powell" / "test.DAT", beam="B009")
