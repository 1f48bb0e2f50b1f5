"""The table-of-soundings reader and the format sniffer, on small files built here."""

import numpy as np
import pytest

from jaxfusion.io import soundings as S


def write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_header_latin1_degree_sign_crlf_semicolon_and_flags(tmp_path):
    body = ("Time;Latitude;Longitude;Depth (m);Quality\r\n"
            "10:00:00;59°54,738'N;010°44,100'E;2,5;A\r\n"
            "10:00:01;59°54,738'N;010°44,100'E;2,6;V\r\n"  # repeated position, flagged no bottom
            "\r\n"
            "10:00:02;59°54,740'N;010°44,102'E;;A\r\n"
            "10:00:03;oops;010°44,102'E;2,4;A\r\n")
    p = write(tmp_path, "track.csv", body.encode("latin-1"))
    t = S.read_soundings_table(p)
    assert t.encoding == "latin-1" and t.delimiter == ";" and t.geographic
    assert len(t) == 3 and t.line.tolist() == [2, 3, 5]
    assert t.valid.tolist() == [True, False, True]
    np.testing.assert_allclose(t.depth_m, [2.5, 2.6, np.nan])
    assert t.latitude_deg[0] == pytest.approx(59 + 54.738 / 60)
    assert t.time_s.tolist() == [36000.0, 36001.0, 36002.0] and t.time_source == "column"
    assert t.n_repeated_positions == 1
    assert len(t.skipped) == 1 and t.skipped[0][0] == 6 and "not an angle" in t.skipped[0][1]


def test_constant_or_missing_time_becomes_row_order(tmp_path):
    p = write(tmp_path, "a.txt", b"x y depth time\n0 0 1.0 5\n1 0 1.1 5\n2 0 1.2 5\n")
    t = S.read_soundings_table(p)
    assert t.delimiter == "whitespace" and not t.geographic
    assert t.time_source == "row order (time column is constant)" and t.time_s.tolist() == [0, 1, 2]
    p = write(tmp_path, "b.tsv", b"easting\tnorthing\tdepth\n500000\t6600000\t3\n")
    t = S.read_soundings_table(p)
    assert t.time_source == "row order (no time column)" and t.x_m[0] == 500000


def test_columns_map_with_and_without_a_header(tmp_path):
    rows = b"1,59.9,10.7,2.0,1\n2,59.9001,10.7,2.1,0\n"
    for data in (rows, b"a,b,c,d,e\n" + rows):
        t = S.read_soundings_table(write(tmp_path, "c.dat", data), columns="time=0,lat=1,lon=2,depth=3,quality=4")
        assert len(t) == 2 and t.valid.tolist() == [True, False] and t.columns["depth"] == 3


@pytest.mark.parametrize("spec, match", [
    ("lat=1,lon=2", "needs depth and lat/lon or x/y"),
    ("lat=1,lon=2,deep=3", "unknown field 'deep'"),
    ("lat=1,lon=x,depth=3", "lon= must be a 0-based column number"),
    ("lat=1,lon=1,depth=3", "uses a column twice"),
    ("lat:1", "field=index pairs"),
])
def test_bad_columns_map_names_the_argument(spec, match):
    with pytest.raises(ValueError, match=match):
        S.parse_columns(spec)


def test_table_errors_name_the_file_and_line(tmp_path):
    with pytest.raises(ValueError, match="is not a file"):
        S.read_soundings_table(tmp_path / "none.csv")
    with pytest.raises(ValueError, match=r"e\.csv: no rows \(line 1\)"):
        S.read_soundings_table(write(tmp_path, "e.csv", b"# only a comment\n"))
    with pytest.raises(ValueError, match=r"h\.csv: line 1 is not a header.*'a,b,c'.*--columns"):
        S.read_soundings_table(write(tmp_path, "h.csv", b"a,b,c\n1,2,3\n"))
    with pytest.raises(ValueError, match=r"r\.csv: no readable sounding \(line 2: 1 fields, need 3\)"):
        S.read_soundings_table(write(tmp_path, "r.csv", b"lat,lon,depth\n1\n"))
    with pytest.raises(ValueError, match="quality flag 'maybe'"):
        S._quality("maybe")
    with pytest.raises(ValueError, match="minutes or seconds over 60"):
        S.parse_angle("59 75", positive="N", negative="S")


def test_angles():
    assert S.parse_angle("S 33 52 30", positive="N", negative="S") == pytest.approx(-(33 + 52 / 60 + 30 / 3600))
    assert S.parse_angle("-23.5", positive="E", negative="W") == -23.5
    assert S.parse_angle("151.2°W", positive="E", negative="W") == -151.2


def test_sniff_by_content_not_suffix(tmp_path):
    assert S.sniff_format(write(tmp_path, "x.bin", b"$SDDBT,1.0,f,0.3,M,,F\n")) == "nmea0183"
    assert S.sniff_format(write(tmp_path, "x.log", b"lat,lon,depth\n1,2,3\n")) == "table"
    assert S.sniff_format(write(tmp_path, "x.txt", b"\xc1\x00" + bytes(60))) == "humminbird"
    assert S.sniff_format(write(tmp_path, "y", b"2014-08-15T19:00:00.5Z,2,129025,160,255,8,0f\n")) == "n2k"
    assert S.sniff_format(tmp_path) == "humminbird"
    assert S.sniff_format(write(tmp_path, "z", b"junk"), columns="lat=0,lon=1,depth=2") == "table"
    with pytest.raises(ValueError, match=r"q\.xyz: not a sounding format.*first line 'hello world'.*NMEA-0183"):
        S.sniff_format(write(tmp_path, "q.xyz", b"hello world\n"))
    with pytest.raises(ValueError, match=r"first bytes 00 01 02"):
        S.sniff_format(write(tmp_path, "q.bin", bytes(range(40))))
    with pytest.raises(ValueError, match="the file is empty"):
        S.sniff_format(write(tmp_path, "empty", b""))
    with pytest.raises(ValueError, match="does not exist"):
        S.sniff_format(tmp_path / "nope")


def test_comment_and_blank_lines_are_skipped_and_counted_even_before_the_header(tmp_path):
    body = ("# exported by a plotter\r\n# datum WGS84\r\n\r\neasting,northing,depth,heading\r\n"
            "500000,6600000,3.0,90\r\n# a remark mid-table\r\n\r\n500001,6600000,3.1,91\r\n")
    p = write(tmp_path, "c.csv", body.encode())
    assert S.sniff_format(p) == "table"
    t = S.read_soundings_table(p)
    assert len(t) == 2 and t.n_comment_lines == 3 and t.n_blank_lines == 2 and t.skipped == []
    assert t.heading_deg.tolist() == [90.0, 91.0] and t.line.tolist() == [5, 8]
    t = S.read_soundings_table(write(tmp_path, "n.csv", b"lat,lon,depth\n59.9,10.7,2\n"))
    assert np.isnan(t.heading_deg).all() and t.n_comment_lines == 0 and t.n_blank_lines == 0


def test_a_negative_depth_is_damage_and_times_going_back_are_said(tmp_path):
    # found by fuzzing: -4.5 m was read as a valid depth and the time's jump back went unsaid
    p = tmp_path / "t.csv"
    p.write_text("time,lat,lon,depth\n12:00:00,59.9,10.7,4.5\n12:00:01,59.9,10.7,-4.5\n"
                 "12:00:02,59.9,10.7,4.4\n11:59:00,59.9,10.7,4.6\n")
    t = S.read_soundings_table(p)
    assert t.depth_m.tolist() == [4.5, 4.4, 4.6]
    assert t.skipped == [(3, "depth -4.5 m outside [0, 11000]")]
    assert t.time_source == "column (1 place where the time goes back)"
