"""NMEA-0183 / NMEA-2000 depth readers and the local projection, on the Signal K sample logs."""

import functools

import numpy as np
import pytest

from jaxfusion.io import geo as G
from jaxfusion.io import nmea as N

SK = "nmea-depth-signalk"


def _nmea(body: str) -> str:
    """``$body*hh`` with the XOR checksum of ``body``."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}"


@functools.lru_cache(maxsize=1)
def _plaka(path):
    return N.read_nmea_depths(path)


@pytest.fixture
def plaka(shared_data):
    return _plaka(shared_data / SK / "plaka.log")


def test_plaka_has_7250_dbt_depths_in_documented_range(plaka):
    assert len(plaka) == 7250 and plaka.n_lines == 116000
    assert set(plaka.kind) == {"DBT"}
    assert plaka.depth_m.min() == pytest.approx(1.43) and plaka.depth_m.max() == pytest.approx(38.05)
    assert plaka.n_bad_checksum == 0 and plaka.skipped == []


def test_each_depth_takes_the_latest_earlier_position(plaka):
    # the first DBT (line 10) precedes the first GLL (line 11): no position yet
    assert plaka.line[0] == 10 and not plaka.has_position[0]
    assert plaka.has_position[1:].all()
    # the second DBT (line 26) is paired with the GLL on line 11: 6005.071 N, 02332.346 E
    assert plaka.latitude_deg[1] == pytest.approx(60 + 5.071 / 60)
    assert plaka.longitude_deg[1] == pytest.approx(23 + 32.346 / 60)
    assert plaka.time_s[0] == 9 * 3600 + 55 * 60 + 59  # from the ZDA on line 9
    lat, lon = plaka.latitude_deg[1:], plaka.longitude_deg[1:]
    assert 59.85 < lat.min() < lat.max() < 60.09 and 23.32 < lon.min() < lon.max() < 23.54
    assert len(plaka.with_position()) == 7249


def test_bad_checksums_are_skipped_and_missing_ones_read_and_counted():
    lines = ["$GPGLL,6005.071,N,02332.346,E,095559,A,D*43",
             "$IIDBT,034.25,f,010.44,M,005.64,F*28",  # wrong checksum (27)
             "$IIDBT,034.25,f,010.44,M,005.64,F",  # no checksum: many loggers write none
             "$IIDBT,034.25,f,010.44,M,005.64,F*27",
             "garbage",
             "$GPGGA,xx*00"]
    f = N.parse_nmea_lines(lines)
    assert len(f) == 2 and f.line.tolist() == [3, 4] and f.depth_m[0] == pytest.approx(10.44)
    assert f.has_position.all() and f.latitude_deg[0] == pytest.approx(60.084516666)
    assert f.n_bad_checksum == 2 and f.n_no_checksum == 1
    assert [ln for ln, _ in f.skipped] == [2, 6]
    assert all(reason.startswith("checksum") for _, reason in f.skipped)


def test_proprietary_sentences_are_skipped_with_a_count_per_type():
    lines = ["$PGRME,15.0,M,45.0,M,25.0,M*1C", "$PGRME,15.0,M,45.0,M,25.0,M*1C", "$PSMDST,1,2",
             _nmea("SDDBT,10.0,f,3.05,M,,F"), "$PTNTHPR,85.9,N,-0.9,N,0.8,N"]
    f = N.parse_nmea_lines(lines)
    assert len(f) == 1 and f.proprietary == {"PGRME": 2, "PSMDST": 1, "PTNTHPR": 1}
    assert f.skipped == [] and f.n_no_checksum == 0


def test_an_empty_depth_is_no_bottom_never_a_depth():
    f = N.parse_nmea_lines([_nmea("SDDBT,,f,,M,,F"), _nmea("SDDPT,,0.3,"), _nmea("SDDBT,10.0,f,3.05,M,,F")])
    assert f.valid.tolist() == [False, False, True] and f.skipped == []
    assert np.isnan(f.depth_m[:2]).all() and f.depth_m[2] == pytest.approx(3.05)
    assert f.with_position().valid.shape == (0,)


def test_bad_checksum_in_a_copy_of_plaka_is_reported(shared_data, tmp_path):
    src = (shared_data / SK / "plaka.log").read_text().splitlines()[:64]
    src[9] = src[9].replace("*27", "*00")  # line 10, a DBT
    src[41] = src[41][:-4] + "X" + src[41][-3:]  # line 42, a DBT with a corrupted field
    p = tmp_path / "damaged.log"
    p.write_text("\n".join(src) + "\n")
    f = N.read_nmea_depths(p)
    assert f.n_bad_checksum == 2 and [ln for ln, _ in f.skipped] == [10, 42]
    assert len(f) == 2


def test_dbt_falls_back_to_feet_and_dpt_keeps_offset():
    f = N.parse_nmea_lines([_nmea("SDDBT,10.0,f,,M,,F"), _nmea("SDDPT,0.5,0.3,")])
    np.testing.assert_allclose(f.depth_m, [3.048, 0.5])
    assert np.isnan(f.offset_m[0]) and f.offset_m[1] == pytest.approx(0.3)
    assert f.kind.tolist() == ["DBT", "DPT"] and not f.has_position.any()


def test_gofree_log_pairs_dbt_and_dpt_with_gga_rmc(shared_data):
    f = N.read_nmea_depths(shared_data / SK / "gofree-merrimac.log")
    kinds, counts = np.unique(f.kind, return_counts=True)
    assert dict(zip(kinds.tolist(), counts.tolist())) == {"DBT": 142, "DPT": 142}
    assert f.has_position.all()
    assert 53.17 < f.latitude_deg.min() and f.latitude_deg.max() < 53.19
    assert 0.4 < f.depth_m.min() and f.depth_m.max() < 0.7


def test_n2k_water_depth_and_rapid_position(shared_data):
    f = N.read_n2k_depths(shared_data / SK / "aava-n2k.data")
    assert len(f) == 599 and f.skipped == [] and set(f.kind) == {"128267"}
    assert f.depth_m.min() == pytest.approx(10.61) and f.depth_m.max() == pytest.approx(71.04)
    assert f.has_position.all()
    assert 59.70 < f.latitude_deg.min() < f.latitude_deg.max() < 59.73
    assert 24.72 < f.longitude_deg.min() < f.longitude_deg.max() < 24.74
    assert np.all(np.diff(f.time_s) > 0) and f.time_s[0] == pytest.approx(1408129200.591)


def test_n2k_malformed_lines_are_skipped_with_line_numbers(tmp_path):
    p = tmp_path / "x.data"
    p.write_text("2014-08-15T19:00:00.540Z,2,129025,160,255,8,0f,4f,99,23,a3,83,be,0e\n"
                 "2014-08-15T19:00:00.591Z,3,128267,115,255,8,00,c0,1b\n"
                 "2014-08-15T19:00:00.591Z,3,128267,115,255,8,00,c0,1b,00,00,ff,ff,ff\n"
                 "2014-08-15T19:00:00.600Z,3,128267,115,255,8,00,ff,ff,ff,ff,ff,ff,ff\n"
                 "nonsense\n")
    f = N.read_n2k_depths(p)
    assert len(f) == 1 and f.depth_m[0] == pytest.approx(71.04) and f.line.tolist() == [3]
    assert [ln for ln, _ in f.skipped] == [2, 5]


def test_local_projection_round_trips_and_is_metric(plaka):
    pos = plaka.with_position()
    x, y, proj = G.to_local_metres(pos.latitude_deg, pos.longitude_deg)
    assert abs(np.mean(x)) < 1000 and abs(np.mean(y)) < 1000
    lat, lon = proj.to_latlon(x, y)
    np.testing.assert_allclose(lat, pos.latitude_deg, atol=1e-9)
    np.testing.assert_allclose(lon, pos.longitude_deg, atol=1e-9)
    # one arc-minute of latitude is about 1855 m at 60 N
    x1, y1 = proj.to_xy(np.array([60.0, 60.0 + 1 / 60]), np.array([23.5, 23.5]))
    assert np.diff(y1)[0] == pytest.approx(1855.0, rel=2e-3)
    assert "Transverse Mercator" in proj.crs.to_wkt() or "tmerc" in proj.crs.to_wkt().lower()
    xu, yu, utm = G.to_local_metres(pos.latitude_deg, pos.longitude_deg, kind="utm")
    assert utm.crs.to_epsg() == 32634 and 500_000 < np.nanmin(xu) < 700_000  # zone 34, CM 21 E


def test_geo_nan_positions_stay_nan():
    x, y, _ = G.to_local_metres(np.array([60.0, np.nan]), np.array([23.5, np.nan]))
    assert np.isfinite(x[0]) and np.isnan(x[1]) and np.isnan(y[1])


def test_error_paths_name_the_argument(tmp_path):
    with pytest.raises(ValueError, match="lat and lon must have the same shape"):
        G.to_local_metres(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="at least one finite position"):
        G.to_local_metres(np.array([np.nan]), np.array([np.nan]))
    with pytest.raises(ValueError, match=r"lat must lie in \[-90, 90\]"):
        G.to_local_metres(np.array([91.0]), np.array([0.0]))
    with pytest.raises(ValueError, match=r"lon must lie in \[-180, 180\]"):
        G.to_local_metres(np.array([0.0]), np.array([181.0]))
    with pytest.raises(ValueError, match="kind must be 'tm' or 'utm'"):
        G.to_local_metres(np.array([0.0]), np.array([0.0]), kind="lcc")
    with pytest.raises(ValueError, match="origin must be"):
        G.to_local_metres(np.array([0.0]), np.array([0.0]), origin="here")
    with pytest.raises(ValueError, match="lat0_deg must be a finite number"):
        G.local_tm(95.0, 0.0)
    with pytest.raises(ValueError, match="lon0_deg must be a finite number"):
        G.local_tm(0.0, float("nan"))
    with pytest.raises(ValueError, match="is not a file"):
        N.read_nmea_depths(tmp_path / "missing.log")
    with pytest.raises(ValueError, match="is not a file"):
        N.read_n2k_depths(tmp_path / "missing.data")
    txt = tmp_path / "plain.txt"
    txt.write_text("no sentences here\n")
    with pytest.raises(ValueError, match=r"plain\.txt: no NMEA-0183 sentence found"):
        N.read_nmea_depths(txt)
    with pytest.raises(ValueError, match=r"plain\.txt: no canboat CSV line"):
        N.read_n2k_depths(txt)


def test_dpt_positive_offset_gives_depth_below_the_waterline_and_a_keel_offset_is_not_applied():
    f = N.parse_nmea_lines([_nmea("SDDPT,2.0,0.4,"), _nmea("SDDPT,2.0,-0.6,"), _nmea("SDDPT,2.0,,"),
                            _nmea("SDDBS,,f,2.3,M,,F"), _nmea("SDDBT,,f,2.0,M,,F")])
    assert f.kind.tolist() == ["DPT", "DPT", "DPT", "DBS", "DBT"]
    np.testing.assert_allclose(f.reference_depth_m(), [2.4, 2.0, 2.0, 2.3, 2.0])
    assert f.reference.tolist() == ["waterline", "transducer", "transducer", "waterline", "transducer"]
    assert f.offset_applied.tolist() == [True, False, False, False, False]
    assert f.keel_offset.tolist() == [False, True, False, False, False]


@pytest.mark.parametrize("offset", ["inf", "nan", "-Infinity", "0.3x"])
def test_a_non_finite_dpt_offset_is_damage_skipped_and_counted(offset):
    f = N.parse_nmea_lines([_nmea("SDDPT,2.0,0.4,"), _nmea(f"SDDPT,2.0,{offset},")])
    assert len(f) == 1 and f.n_bad_offset == 1
    assert f.skipped == [(2, f"DPT: transducer offset {offset!r} is not a finite number")]


def test_one_depth_sentence_per_fix_prefers_the_waterline_then_dpt_dbs_dbt():
    gll = [_nmea(f"GPGLL,6005.0{i},N,02332.346,E,09555{i},A,D") for i in range(4)]
    lines = [gll[0], _nmea("SDDBT,,f,2.0,M,,F"), _nmea("SDDPT,2.0,0.5,"), _nmea("SDDBS,,f,2.5,M,,F"),
             gll[1], _nmea("SDDBT,,f,2.1,M,,F"), _nmea("SDDBS,,f,2.6,M,,F"),
             gll[2], _nmea("SDDBT,,f,2.2,M,,F"), _nmea("SDDBT,,f,2.3,M,,F"),  # two pings, one fix
             gll[3], _nmea("SDDPT,,0.5,"), _nmea("SDDBT,,f,2.4,M,,F")]  # DPT says no bottom, DBT has one
    f, dropped = N.parse_nmea_lines(lines).one_per_fix()
    assert f.kind.tolist() == ["DPT", "DBS", "DBT", "DBT", "DBT"] and dropped == 4
    np.testing.assert_allclose(f.reference_depth_m(), [2.5, 2.6, 2.2, 2.3, 2.4])
    assert f.line.tolist() == [3, 7, 9, 10, 13]


def test_gofree_log_keeps_dpt_with_its_half_metre_offset_once_per_fix(shared_data):
    f, dropped = N.read_nmea_depths(shared_data / SK / "gofree-merrimac.log").one_per_fix()
    assert dropped == 142 and set(f.kind) == {"DPT"} and set(f.reference) == {"waterline"}
    assert 0.9 < f.reference_depth_m().min() and f.reference_depth_m().max() < 1.2
    assert np.isfinite(f.heading_deg).mean() > 0.9  # from the HDG sentences


def test_heading_sentences_reach_each_depth():
    f = N.parse_nmea_lines([_nmea("SDDBT,,f,2.0,M,,F"), _nmea("HEHDT,123.4,T"), _nmea("SDDBT,,f,2.0,M,,F"),
                            _nmea("SDHDG,181.7,,,0.6,E"), _nmea("SDDBT,,f,2.0,M,,F")])
    np.testing.assert_allclose(f.heading_deg, [np.nan, 123.4, 181.7])


def test_projected_crs_for_easting_northing():
    assert G.projected_crs(25832).to_epsg() == 25832 and G.projected_crs("EPSG:32632").to_epsg() == 32632
    with pytest.raises(ValueError, match="epsg must be a positive integer EPSG code.*'x'"):
        G.projected_crs("x")
    with pytest.raises(ValueError, match="epsg 4326 .* is not a projected CRS"):
        G.projected_crs(4326)
    with pytest.raises(ValueError, match="epsg 2227 .* measures in US survey foot, not metres"):
        G.projected_crs(2227)
    with pytest.raises(ValueError, match="epsg 999999 is not an EPSG code pyproj knows"):
        G.projected_crs(999999)


# ---- physical ranges (found by the fuzz campaign of issue 21: each was read silently) ----------

def test_a_depth_below_zero_or_past_the_deepest_ocean_is_damage_with_its_line():
    from jaxfusion.io.nmea import parse_nmea_lines

    f = parse_nmea_lines(["$GPGGA,120000.00,5954.738,N,01043.452,E,1,08,0.9,5.0,M,40.0,M,,",
                          "$SDDPT,5.10,0.30,", "$IIDBT,,f,-4530.0,M,,F", "$SDDPT,12000.0,,"])
    assert f.depth_m.tolist() == [5.1]
    assert f.skipped == [(3, "DBT: depth -4530 m outside [0, 11000]"), (4, "DPT: depth 12000 m outside [0, 11000]")]


@pytest.mark.parametrize("sentence, why", [
    ("$GPRMC,120000.00,A,5954.738,N,01043.452,0,0.0,0.0,010524,,,A", "hemisphere 'N'/'0' is not N/S and E/W"),
    ("$GPGLL,5954.738,N,09060.000,E,120000.00,A,A", "has minutes of 60 or more"),
    ("$GPGGA,120000.00,9130.000,N,01043.452,E,1,08,0.9,5.0,M,40.0,M,,", "is off the globe"),
])
def test_a_position_that_cannot_be_is_damage_and_leaves_no_stale_position(sentence, why):
    from jaxfusion.io.nmea import parse_nmea_lines

    f = parse_nmea_lines(["$GPGGA,115959.00,5954.738,N,01043.452,E,1,08,0.9,5.0,M,40.0,M,,", sentence,
                          "$SDDPT,5.10,0.30,"])
    assert len(f.skipped) == 1 and f.skipped[0][0] == 2 and why in f.skipped[0][1]
    assert not f.has_position[0]  # the sounding after it is not put at the earlier fix


def test_times_going_back_are_counted_but_midnight_is_not():
    from jaxfusion.io.nmea import parse_nmea_lines

    gga = "$GPGGA,{},5954.738,N,01043.452,E,1,08,0.9,5.0,M,40.0,M,,"
    f = parse_nmea_lines([gga.format("120005.00"), "$SDDPT,5.1,,", gga.format("120001.00"), "$SDDPT,5.2,,"])
    assert f.n_time_backwards == 1
    f = parse_nmea_lines([gga.format("235959.00"), "$SDDPT,5.1,,", gga.format("000001.00"), "$SDDPT,5.2,,"])
    assert f.n_time_backwards == 0


def test_an_n2k_position_off_the_globe_is_damage(tmp_path):
    from jaxfusion.io.nmea import read_n2k_depths

    lat = (0x80000000).to_bytes(4, "little")  # -214.7 deg as a signed int: no position
    pos = " ".join(f"{b:02x}" for b in lat + (0).to_bytes(4, "little"))
    depth = " ".join(f"{b:02x}" for b in bytes([1]) + (510).to_bytes(4, "little") + (0).to_bytes(2, "little"))
    p = tmp_path / "n2k.csv"
    p.write_text(f"2024-05-01T12:00:00.000Z,2,129025,1,255,8,{pos.replace(' ', ',')}\n"
                 f"2024-05-01T12:00:00.100Z,3,128267,1,255,7,{depth.replace(' ', ',')}\n")
    f = read_n2k_depths(p)
    assert f.skipped == [(1, "PGN 129025: position -214.7483648, 0.0000000 off the globe")]
    assert f.depth_m.tolist() == pytest.approx([5.1]) and not f.has_position[0]
