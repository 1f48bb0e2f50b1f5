"""``jaxfusion terrain`` on a survey of many files, reduced to a datum (issue 15 items 7, 10, 12),
through the CLI as a user types it; each fixture a small synthetic survey built here (stamps near
1.7e9 s, CRLF, a degree sign, fixed seeds)."""

import datetime as dt
import itertools
import re

import numpy as np
import pytest
from _terrain_cli_helpers import ddmm, nmea, run

from jaxfusion import cli
from jaxfusion.io.geo import utm_for
from jaxfusion.underwater import quality as Q
from jaxfusion.underwater.survey import survey_files_terrain

LAT0, LON0 = 59.9, 10.7
M_LAT = 111_320.0
M_LON = M_LAT * np.cos(np.radians(LAT0))
T0 = dt.datetime(2024, 5, 1, 6, 0, tzinfo=dt.timezone.utc).timestamp()  # 1714543200
PERIOD = 12.42 * 3600  # the M2 tide


def latlon(x, y, lat0=LAT0, lon0=LON0):
    return np.round(lat0 + np.asarray(y) / M_LAT, 7), np.round(lon0 + np.asarray(x) / M_LON, 7)


def dm(v, hemi):
    deg = int(abs(v))
    return f"{deg}\u00b0{(abs(v) - deg) * 60:.6f}'{hemi}"


def write_csv(path, lat, lon, depth, t=None):
    """Latin-1, CRLF, semicolons, degrees-minutes with a degree sign; ISO times or a constant one."""
    rows = ["Time;Latitude;Longitude;Depth (m);Quality"]
    for i, (a, b, d) in enumerate(zip(lat, lon, depth)):
        stamp = "2024-05-01T10:00:00" if t is None else dt.datetime.fromtimestamp(t[i], dt.timezone.utc).isoformat()
        rows.append(f"{stamp};{dm(a, 'N')};{dm(b, 'E')};{d:.3f};A")
    path.write_bytes(("\r\n".join(rows) + "\r\n").encode("latin-1"))
    return path


def write_nmea(path, lat, lon, depth, t):
    """RMC (UTC time of day and date) then DBT per sounding, CRLF."""
    out = []
    for a, b, d, s in zip(lat, lon, depth, t):
        u = dt.datetime.fromtimestamp(s, dt.timezone.utc)
        out.append(nmea(f"GPRMC,{u:%H%M%S}.00,A,{ddmm(a, 2)},N,{ddmm(b, 3)},E,1.0,90.0,{u:%d%m%y},,,A"))
        out.append(nmea(f"SDDBT,{d / 0.3048:.2f},f,{d:.2f},M,{d / 1.8288:.2f},F"))
    path.write_bytes(("\r\n".join(out) + "\r\n").encode())
    return path


def stat(out, label):
    """``(pairs, crossings, raw median)`` of a crossing line of the summary."""
    m = re.search(rf"^{label}[^:]*: (\d+) pairs at (\d+) crossings?; raw difference median \|d\| ([\d.]+) m", out, re.M)
    assert m, out
    return int(m[1]), int(m[2]), float(m[3])


# ---- item 7 and 12: two lines crossing, constant time field --------------------------------

def crossing_lines(tmp_path, seed=0):
    """Two survey lines as two files, west-east along y = 10 and south-north along x = 15,
    crossing at (15, 10) in a 2.5 m flat basin (1 cm noise); every time stamp the same."""
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, 30.0, 0.3)
    ax, ay = s, np.full(len(s), 10.0)
    bx, by = np.full(len(s), 15.0), s + 0.05
    a = write_csv(tmp_path / "line_a.csv", *latlon(ax, ay), 2.5 + rng.normal(0, 0.01, len(s)))
    b = write_csv(tmp_path / "line_b.csv", *latlon(bx, by), 2.5 + rng.normal(0, 0.01, len(s)))
    return a, b


def expected_pairs(paths, radius):
    """Pairs of soundings of different files within ``radius`` in the UTM plane, from the files."""
    pts = []
    for k, p in enumerate(paths):
        for row in p.read_bytes().decode("latin-1").splitlines()[1:]:
            f = row.split(";")
            lat = sum(float(v) / 60 ** i for i, v in enumerate(re.findall(r"[\d.]+", f[1])))
            lon = sum(float(v) / 60 ** i for i, v in enumerate(re.findall(r"[\d.]+", f[2])))
            pts.append((lat, lon, k))
    lat, lon, line = (np.array(c) for c in zip(*pts))
    x, y = utm_for(LAT0, LON0).to_xy(lat, lon)
    return [(i, j) for i, j in itertools.combinations(range(len(x)), 2)
            if line[i] != line[j] and np.hypot(x[i] - x[j], y[i] - y[j]) <= radius]


def test_two_files_one_grid_per_file_counts_and_crossing_pairs_as_constructed(tmp_path, capsys):
    a, b = crossing_lines(tmp_path)
    rc, out, err = run(capsys, a, b, "-o", tmp_path / "ab.map.npz")
    assert rc == 0, err
    assert f"file 1/2 (line 0): {a}" in out and f"file 2/2 (line 1): {b}" in out
    assert out.count("  format: table (;-separated, latin-1)") == 2
    assert out.count("  time: row order (time column is constant)") == 2
    assert out.count("100 read, 0 flagged no-bottom") == 2
    assert "total (2 files): 200 read, 0 flagged no-bottom, 0 zero, 0 gated, 0 despiked, 0 without position, " \
           "0 outside the window, 200 used" in out
    assert "frame: EPSG:32632 (WGS 84 / UTM zone 32N)" in out
    assert "datum: depths below the transducer (no draft, no tide table)" in out
    n, k, med = stat(out, "crossings between lines")
    assert n == len(expected_pairs([a, b], 1.0)) > 0 and k == 1 and med < 0.05
    assert "revisits on the same line (within 1 m, >= 300 s apart): 0 pairs" in out
    assert "EPSG:32632" in out.splitlines()[-1]


def test_a_folder_and_an_unexpanded_pattern_are_the_same_survey(tmp_path, capsys):
    d = tmp_path / "survey"
    d.mkdir()
    a, b = crossing_lines(d)
    (d / "README.txt").write_text("two lines, May 2024\r\n")
    rc, out, err = run(capsys, d, "-o", tmp_path / "d.map.npz")
    assert rc == 0, err
    assert "total (2 files): 200 read" in out and f"skipped {d / 'README.txt'}: not a sounding format" in out
    rc, out2, err = run(capsys, str(d / "line_*.csv"), "-o", tmp_path / "g.map.npz")
    assert rc == 0, err
    assert stat(out2, "crossings between lines") == stat(out, "crossings between lines")


def test_files_in_different_utm_zones_or_frames_are_refused(tmp_path, capsys):
    a, _ = crossing_lines(tmp_path)
    east = write_csv(tmp_path / "zone33.csv", *latlon(np.arange(10.0), np.zeros(10), lon0=12.1), np.full(10, 2.0))
    rc, _, err = run(capsys, a, east, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "Traceback" not in err
    assert f"paths {a} (EPSG:32632) and {east} (EPSG:32633) lie in different UTM zones" in err
    xy = tmp_path / "xy.csv"
    xy.write_text("easting,northing,depth\r\n600000,6640000,2.0\r\n600001,6640000,2.1\r\n")
    rc, _, err = run(capsys, a, xy, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "(projected x / y, CRS unknown) cannot share one frame" in err
    rc, _, err = run(capsys, str(tmp_path / "*.nothing"), "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "matches no file" in err


def test_the_despiker_never_straddles_two_files(tmp_path):
    """A short line over a 9 m hole between two lines on a 2 m flat: on its own nothing in it is a
    spike; run over the three files as one series, the hole would be despiked away."""
    rng = np.random.default_rng(3)
    d1, d2, d3 = (2.0 + rng.normal(0, 0.01, 40), 9.0 + rng.normal(0, 0.01, 4), 2.0 + rng.normal(0, 0.01, 40))
    assert Q.clean_soundings(np.concatenate([d1, d2, d3])).counts["despiked"] >= 4  # the straddling way
    f1 = write_csv(tmp_path / "1.csv", *latlon(np.arange(40) * 0.5, np.zeros(40)), d1)
    f2 = write_csv(tmp_path / "2.csv", *latlon(np.full(4, 30.0), np.arange(4) * 0.5 + 5), d2)
    f3 = write_csv(tmp_path / "3.csv", *latlon(np.arange(40) * 0.5, np.full(40, 10.0)), d3)
    r = survey_files_terrain([f1, f2, f3], resolution=0.5)
    assert [s["despiked"] for s in r.summary["sources"]] == [0, 0, 0]
    assert r.summary["total"]["used"] == 84 and r.sources == (str(f1), str(f2), str(f3))
    assert np.bincount(r.line).tolist() == [40, 4, 40]
    assert r.raw_depth[r.line == 1].min() > 8.9


# ---- item 10: a tidal survey -----------------------------------------------------------------

def tide_height(t):
    return 1.0 + 1.5 * np.sin(2 * np.pi * (np.asarray(t) - T0) / PERIOD)


def bed(x, y):
    """Depth below the datum (m): a bed sloping 5 cm/m east and 3 cm/m north from 4 m."""
    return 4.0 + 0.05 * x + 0.03 * y


@pytest.fixture(scope="module")
def tidal(tmp_path_factory):
    """Morning: an NMEA-0183 log of west-east lines (07:00, tide about +1.7 m) and the middle one
    again at 14:00 (tide about -0.2 m); afternoon: a CSV of south-north lines at 15:00 (tide about
    -0.5 m) with five rows past the tide table's end; draft 0.4 m; a tide table every 10 min from
    06:00 to 18:00 with a header."""
    tmp = tmp_path_factory.mktemp("tidal")
    rng = np.random.default_rng(7)
    s = np.arange(0.0, 40.0, 0.5)
    ex = np.concatenate([s[:: 1 if k % 2 == 0 else -1] for k in range(5)] + [s])
    ey = np.concatenate([np.full(len(s), 8.0 * k) for k in range(5)] + [np.full(len(s), 16.0)])
    et = T0 + 3600 + np.arange(len(ex)) * 1.0
    et[-len(s):] = T0 + 8 * 3600 + np.arange(len(s))
    draft = 0.4
    e_depth = bed(ex, ey) + tide_height(et) - draft + rng.normal(0, 0.02, len(ex))
    log = write_nmea(tmp / "morning.nmea", *latlon(ex, ey), e_depth, et)
    nx = np.concatenate([np.full(len(s), 4.0 + 8.0 * k) for k in range(5)] + [np.full(5, 20.0)])
    ny = np.concatenate([s[:: 1 if k % 2 == 0 else -1] for k in range(5)] + [np.arange(5.0)])
    nt = T0 + 9 * 3600 + np.arange(len(nx)) * 1.0
    nt[-5:] = T0 + 12.5 * 3600 + np.arange(5)  # 18:30, after the table
    n_depth = bed(nx, ny) + tide_height(nt) - draft + rng.normal(0, 0.02, len(nx))
    csv = write_csv(tmp / "afternoon.csv", *latlon(nx, ny), n_depth, nt)
    tt = T0 + np.arange(0, 12 * 3600 + 1, 600.0)
    tide = tmp / "tide.csv"
    tide.write_bytes(("time,height (m)\r\n" + "".join(
        f"{dt.datetime.fromtimestamp(v, dt.timezone.utc):%Y-%m-%dT%H:%M:%SZ},{h:.3f}\r\n"
        for v, h in zip(tt, tide_height(tt)))).encode())
    return tmp, log, csv, tide


def test_tide_and_draft_make_crossings_and_revisits_agree(tidal, capsys):
    tmp, log, csv, tide = tidal
    rc, raw, err = run(capsys, log, csv, "-o", tmp / "raw.map.npz")
    assert rc == 0, err
    assert "datum: depths below the transducer (no draft, no tide table)" in raw
    rc, out, err = run(capsys, log, csv, "-o", tmp / "datum.map.npz", "--tide", tide, "--draft", "0.4")
    assert rc == 0, err
    assert (f"datum: reduced to datum: draft 0.4 m, tide {tide} (73 points, 2024-05-01T06:00:00Z to "
            f"2024-05-01T18:00:00Z)") in out
    assert "  format: NMEA-0183" in out and "time: column; UTC times of day on 2024-05-01 (the tide table's day)" in out
    assert "5 outside the tide table's span, 0 at or above the datum" in out  # the 18:30 rows, refused
    for label in ("crossings between lines", "revisits on the same line"):
        n0, k0, before = stat(raw, label)
        n1, k1, after = stat(out, label)
        assert before > 1.0 and after < 0.06 and after < before / 20, (label, before, after)
        assert n1 > 0 and k1 >= 1
    assert stat(out, "crossings between lines")[1] == 25  # 5 west-east lines x 5 south-north ones
    assert stat(out, "revisits on the same line")[1] == 1  # the middle line, run again


def test_tide_errors_name_the_file_and_the_reason(tidal, tmp_path, capsys):
    tmp, log, csv, tide = tidal
    rc, _, err = run(capsys, log, "-o", tmp_path / "x.map.npz", "--tide", tmp_path / "none.csv")
    assert rc == cli.EXIT_INPUT and "none.csv: no such tide table" in err
    a, _ = crossing_lines(tmp_path)
    rc, _, err = run(capsys, a, "-o", tmp_path / "x.map.npz", "--tide", tide)
    assert rc == cli.EXIT_INPUT and "Traceback" not in err
    assert f"path {a} cannot be reduced with the tide table: its time is row order (time column is constant)" in err
    rc, _, err = run(capsys, csv, "-o", tmp_path / "x.map.npz", "--tide", tide, "--tide-offset", "-86400")
    assert rc == cli.EXIT_INPUT and f"path {csv}: every sounding lies outside the tide table's span" in err
    bad = tmp_path / "tide_bad.csv"
    bad.write_text("time,height\r\n2024-05-01T06:00Z,1.0\r\n")
    rc, _, err = run(capsys, csv, "-o", tmp_path / "x.map.npz", "--tide", bad)
    assert rc == cli.EXIT_INPUT and "tide table" in err and "1 readable reading(s), need at least 2" in err
    for flags in (["--draft", "-0.4"], ["--tide-offset", "soon"], ["--crossing-radius", "0"]):
        with pytest.raises(SystemExit) as e:
            cli.main(["terrain", str(csv), "-o", str(tmp_path / "x.npz"), *flags])
        assert e.value.code == cli.EXIT_USAGE
    assert "expected a number" in capsys.readouterr().err


def test_surveys_with_nothing_usable_are_refused_naming_the_files(tidal, tmp_path, capsys):
    tmp, log, csv, tide = tidal
    flagged = tmp_path / "flagged.csv"
    flagged.write_bytes(b"time;lat;lon;depth;quality\r\n1714550000;59.9;10.7;2.0;V\r\n1714550001;59.9;10.7;2.1;V\r\n")
    rc, _, err = run(capsys, flagged, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT
    assert f"path {flagged} holds no usable sounding with a position (read 2, no_bottom 2, zero 0" in err
    rc, _, err = run(capsys, flagged, flagged, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "holds no usable sounding" in err  # the same file twice is one file
    other = tmp_path / "flagged_too.csv"
    other.write_bytes(flagged.read_bytes())
    rc, _, err = run(capsys, flagged, other, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "none of the 2 paths holds a usable sounding with a position" in err
    blind = tmp_path / "blind.nmea"
    blind.write_bytes((nmea("SDDBT,6.56,f,2.00,M,1.09,F") + "\r\n").encode() * 3)
    rc, _, err = run(capsys, blind, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and f"path {blind} holds no depth with a position" in err
    days = tmp_path / "seconds.csv"  # seconds since some start, neither Unix time nor a time of day
    days.write_text("t,lat,lon,depth\n200000,59.9,10.7,2.0\n200001,59.9,10.70001,2.0\n")
    rc, _, err = run(capsys, days, "-o", tmp_path / "x.map.npz", "--tide", tide)
    assert rc == cli.EXIT_INPUT and "its times are neither Unix time nor a UTC time of day" in err
    with pytest.raises(ValueError, match="no sounding falls in the 10.0 m window around"):
        survey_files_terrain(csv, window_m=10.0, centre=(-1e6, -1e6))
    with pytest.raises(ValueError, match="draft_m must be a finite number >= 0, got -1.0"):
        survey_files_terrain(csv, draft_m=-1.0)
