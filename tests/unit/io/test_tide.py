"""Tide tables as tide services and loggers export them: header or none, ISO or Unix times,
commas, semicolons (decimal comma) or blanks, CRLF."""

import datetime as dt

import numpy as np
import pytest

from jaxfusion.io.tide import iso_utc, read_tide_table

T0 = dt.datetime(2024, 5, 1, 6, 0, tzinfo=dt.timezone.utc).timestamp()  # 1714543200, near 1.7e9 s


def test_csv_with_a_header_iso_times_and_crlf(tmp_path):
    p = tmp_path / "tide.csv"
    p.write_bytes(b"Time (UTC),Height (m)\r\n2024-05-01T06:00:00Z,1.20\r\n2024-05-01T06:10:00Z,1.35\r\n"
                  b"# a comment\r\n\r\n2024-05-01T06:20:00Z,1.51\r\n")
    tab = read_tide_table(p)
    np.testing.assert_allclose(tab.time_s, T0 + np.array([0, 600, 1200]))
    np.testing.assert_allclose(tab.height_m, [1.20, 1.35, 1.51])
    assert tab.header == ["time", "height"] and tab.skipped == [] and len(tab) == 3
    assert tab.span_text() == "2024-05-01T06:00:00Z to 2024-05-01T06:20:00Z"


def test_two_columns_without_header_unix_seconds_and_blanks(tmp_path):
    p = tmp_path / "tide.txt"
    p.write_text(f"{T0 + 600:.0f}   0.9\n{T0:.0f}\t 0.8\n")  # out of order: sorted
    tab = read_tide_table(p)
    assert tab.header is None
    np.testing.assert_allclose(tab.time_s, [T0, T0 + 600])
    np.testing.assert_allclose(tab.height_m, [0.8, 0.9])


def test_blank_separated_date_and_time_and_a_zone(tmp_path):
    p = tmp_path / "tide.dat"
    p.write_text("2024-05-01 08:00:00+02:00 1.0\n2024-05-01 08:30 1.2\n2024-05-01 09:00 xx\n")
    tab = read_tide_table(p)
    np.testing.assert_allclose(tab.time_s, [T0, T0 + 2 * 3600 + 1800])
    assert tab.skipped == [(3, "height 'xx' is not a number")]


def test_semicolons_with_a_decimal_comma_and_named_columns(tmp_path):
    p = tmp_path / "tide.csv"
    p.write_bytes("Station;Datetime;Water level [m]\nOslo;2024-05-01T06:00;1,25\nOslo;2024-05-01T07:00;1,75\n"
                  .encode("latin-1"))
    tab = read_tide_table(p)
    np.testing.assert_allclose(tab.height_m, [1.25, 1.75])
    assert iso_utc(tab.time_s[1]) == "2024-05-01T07:00:00Z"


@pytest.mark.parametrize("text, match", [
    ("", "no rows"),
    ("time,height\n2024-05-01T06:00,1.0\n", "1 readable reading"),
    ("time,height\n2024-05-01T06:00,1.0\nnoon,1.1\n", r"line 3: time 'noon' is neither ISO 8601"),
    ("1714543200,1.0\n1714543200,1.1\n", "two readings at the same time 2024-05-01T06:00:00Z"),
    ("station,when,what\na,1,2\na,2,3\n", "line 1: header .* names no time and height column"),
])
def test_unreadable_tables_name_the_file_and_the_reason(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_tide_table(p)
    with pytest.raises(ValueError, match="tide table .*missing.csv is not a file"):
        read_tide_table(tmp_path / "missing.csv")
