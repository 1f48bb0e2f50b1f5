
"""``jaxfusion terrain``'s reader and grid options end to end (issue 15 items 8 and 11): DPT offsets
and depth references, ``--epsg``, comment lines, ``--fov``, ``--max-cells``, ``--window``,
``--resolution auto`` and ``--straight-only``, each on a small synthetic survey built here with
the property under test (stamps near 1.7e9 s, CRLF, latin-1 where a real export has them)."""

import math
import re

import numpy as np
import pytest
from _terrain_cli_helpers import ddmm, nmea, run

from jaxfusion import cli
from jaxfusion.io.maps import load_map

LAT0, LON0 = 59.9, 10.7
M_PER_DEG_LAT = 111_320.0
E0, N0 = 597_000.0, 6_642_000.0  # ETRS89 / UTM 32N, near Oslo
T0 = 1_714_557_600.0  # 2024-05-01T10:00:00Z


def lawnmower(lines, per, width, height, depth0, depth1, seed=0):
    """``(x, y, depth)`` of a survey of ``lines`` east-west lines, depth sloping with x."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([np.linspace(0, width, per)[:: 1 if i % 2 == 0 else -1] for i in range(lines)])
    y = np.repeat(np.linspace(0, height, lines), per)
    return x, y, depth0 + (depth1 - depth0) * x / width + rng.normal(0, 0.02, len(x))


def write_en(path, x, y, d, *, heading=None, comments=True, time=True):
    """An easting/northing CSV (CRLF), with ``#`` comments and blank lines, Unix stamps."""
    head = "Time,Easting,Northing,Depth (m)" + (",Heading" if heading is not None else "") if time else \
        "Easting,Northing,Depth (m)" + (",Heading" if heading is not None else "")
    rows = (["# exported 2024-05-01 by a plotter", "# datum ETRS89 / UTM 32N", ""] if comments else []) + [head]
    for i in range(len(x)):
        r = ([f"{T0 + i:.1f}"] if time else []) + [f"{E0 + x[i]:.2f}", f"{N0 + y[i]:.2f}", f"{d[i]:.2f}"]
        if heading is not None:
            r.append(f"{heading[i]:.1f}")
        rows.append(",".join(r))
        if comments and i == len(x) // 2:
            rows += ["# pause", ""]
    path.write_bytes(("\r\n".join(rows) + "\r\n").encode("latin-1"))
    return path


def shallow_columns(path, x, y, d):
    """Fraction of the soundings shallower than 1.1 m whose position has a grid column."""
    m = load_map(path)
    res, o = float(m["resolution"]), m["origin"]
    ix = np.floor((E0 + x - o[0]) / res).astype(int)
    iy = np.floor((N0 + y - o[1]) / res).astype(int)
    sh = d < 1.1
    return float(np.isfinite(m["depth"][iy[sh], ix[sh]]).mean())


def test_resolution_auto_gives_shallow_soundings_a_column_where_half_a_metre_does_not(tmp_path, capsys):
    x, y, d = lawnmower(12, 80, 24.0, 22.0, 0.6, 1.8)
    src = write_en(tmp_path / "shallow.csv", x, y, d)
    rc, out, err = run(capsys, src, "-o", tmp_path / "a.map.npz", "--resolution", "auto", "--epsg", "25832")
    assert rc == 0, err
    assert "grid: 0.15 m cells (auto: 10th-percentile depth 0.7" in out and "footprint 0.25 m" in out
    assert "along-track step 0.30 m" in out and "20 deg cone" in out
    auto = shallow_columns(tmp_path / "a.map.npz", x, y, d)
    rc, out, err = run(capsys, src, "-o", tmp_path / "h.map.npz", "--resolution", "0.5", "--epsg", "25832")
    assert rc == 0, err and "grid: 0.5 m cells; 20 deg cone" in out
    half = shallow_columns(tmp_path / "h.map.npz", x, y, d)
    assert auto > 0.9 and half < 0.3, (auto, half)


def test_epsg_gives_easting_northing_a_real_crs_and_comments_are_counted(tmp_path, capsys):
    x, y, d = lawnmower(4, 30, 20.0, 12.0, 3.0, 5.0)
    x[[6, 7, 50]], y[[6, 7, 50]] = x[[5, 5, 49]], y[[5, 5, 49]]  # several pings per fix
    src = write_en(tmp_path / "en.csv", x, y, d, time=False)
    rc, out, err = run(capsys, src, "-o", tmp_path / "e.map.npz", "--epsg", "25832")
    assert rc == 0, err
    assert "frame: EPSG:25832 (ETRS89 / UTM zone 32N, --epsg)" in out and out.rstrip().endswith("EPSG:25832")
    assert "3 # comment lines" in out and "2 blank lines" in out and "time: row order (no time column)" in out
    assert "3 rows at the previous row's position" in out and "120 used" in out
    m = load_map(tmp_path / "e.map.npz")
    assert int(m["epsg"]) == 25832 and "ETRS89 / UTM zone 32N" in str(m["crs_wkt"])
    assert E0 - 10 < m["origin"][0] < E0 and N0 - 10 < m["origin"][1] < N0
    rc, out, err = run(capsys, src, "-o", tmp_path / "u.map.npz")
    assert rc == 0 and "frame: projected x / y as given (CRS unknown, EPSG 0; --epsg names it)" in out and "EPSG:0" in out
    for code, msg in (("4326", "epsg 4326 (WGS 84) is not a projected CRS"),
                      ("2227", "measures in US survey foot, not metres"), ("abc", "epsg must be a positive integer")):
        rc, _, err = run(capsys, src, "-o", tmp_path / "x.map.npz", "--epsg", code)
        assert rc == cli.EXIT_INPUT and msg in err and "Traceback" not in err
    geo = tmp_path / "geo.csv"
    geo.write_text("lat,lon,depth\n59.9,10.7,2\n59.90001,10.7,2.1\n")
    rc, _, err = run(capsys, geo, "-o", tmp_path / "x.map.npz", "--epsg", "25832")
    assert rc == cli.EXIT_INPUT and "--epsg '25832' applies to easting/northing tables" in err
    log = tmp_path / "d.log"
    log.write_text(nmea("SDDBT,,f,2.0,M,,F") + "\n")
    rc, _, err = run(capsys, log, "-o", tmp_path / "x.map.npz", "--epsg", "25832")
    assert rc == cli.EXIT_INPUT and "applies to easting/northing tables; " in err


def nmea_survey(path, x, y, d, *, offset=0.4, heading=None, damage=True):
    """DBT + DPT (offset ``offset``) for every GGA fix, one DPT with an inf offset and one with a
    keel offset; an HDT per fix when ``heading`` is given."""
    lat = LAT0 + y / M_PER_DEG_LAT
    lon = LON0 + x / (M_PER_DEG_LAT * math.cos(math.radians(LAT0)))
    lines = []
    for i in range(len(x)):
        hh, mm, ss = 10 + i // 3600, (i // 60) % 60, i % 60
        lines.append(nmea(f"GPGGA,{hh:02d}{mm:02d}{ss:02d}.00,{ddmm(lat[i], 2)},N,{ddmm(lon[i], 3)},E,1,08,0.9,1.0,M,,M,,"))
        if heading is not None:
            lines.append(nmea(f"HEHDT,{heading[i]:.1f},T"))
        lines.append(nmea(f"SDDBT,,f,{d[i]:.2f},M,,F"))
        off = f"{offset:.1f}"
        if damage and i == 10:
            off = "inf"
        elif damage and i == 20:
            off = "-1.2"
        lines.append(nmea(f"SDDPT,{d[i]:.2f},{off},"))
    path.write_text("\r\n".join(lines) + "\r\n")
    return path


def test_dpt_offset_gives_depth_below_the_waterline_once_per_fix(tmp_path, capsys):
    x, y, d = lawnmower(4, 40, 30.0, 12.0, 2.0, 3.0)
    src = nmea_survey(tmp_path / "echo.txt", x, y, d)
    rc, out, err = run(capsys, src, "-o", tmp_path / "n.map.npz", "--despike", "0", "--resolution", "0.2")
    assert rc == 0, err
    assert ("depth: 158 below the waterline (158 with the DPT transducer offset added), 2 below the transducer, "
            "1 keel offsets not applied; 159 duplicate depth sentences of the same fix dropped "
            "(kept DPT over DBS over DBT; kept: DBT 1, DPT 159)") in out
    assert "1 with a non-finite transducer offset" in out
    assert "skipped line 33: DPT: transducer offset 'inf' is not a finite number" in out
    assert "160 read" in out and "160 used" in out
    # the same survey with a zero offset: the grid is 0.4 m shallower
    ref = nmea_survey(tmp_path / "zero.txt", x, y, d, offset=0.0, damage=False)
    rc, out, err = run(capsys, ref, "-o", tmp_path / "z.map.npz", "--despike", "0", "--resolution", "0.2")
    assert rc == 0 and "0 below the waterline (0 with the DPT transducer offset added), 160 below" in out
    g, z = load_map(tmp_path / "n.map.npz")["depth"], load_map(tmp_path / "z.map.npz")["depth"]
    assert np.nanmedian(g) - np.nanmedian(z) == pytest.approx(0.4, abs=0.15)


def test_fov_window_and_max_cells_through_the_cli(tmp_path, capsys):
    x, y, d = lawnmower(4, 40, 60.0, 30.0, 4.0, 6.0)
    src = nmea_survey(tmp_path / "w.log", x, y, d, damage=False)
    cover = {}
    for fov, window in (("10", []), ("40", ["--window", "none"])):  # the 300 m default holds it all too
        rc, out, err = run(capsys, src, "-o", tmp_path / f"f{fov}.map.npz", "--fov", fov, "--resolution", "1", *window)
        assert rc == 0, err
        assert f"; {fov} deg cone;" in out and "0 outside the window, 160 used" in out
        cover[fov] = float(out.split("coverage ")[1].split(" m^2")[0])
    assert cover["40"] > 1.2 * cover["10"]
    rc, out, err = run(capsys, src, "-o", tmp_path / "w.map.npz", "--window", "20", "--resolution", "1")
    assert rc == 0, err
    n_out = int(out.split(" outside the window")[0].rsplit(", ", 1)[1])
    assert 80 < n_out < 160
    rc, out, err = run(capsys, src, "-o", tmp_path / "x.map.npz", "--resolution", "0.2", "--max-cells", "1000000")
    assert rc == cli.EXIT_INPUT and "Traceback" not in err
    assert "over the limit of 1000000; use coarser cells (--resolution " in err
    assert "or more), a smaller window (--window " in err and "a larger limit (--max-cells " in err
    coarser = err.split("(--resolution ")[1].split(" ")[0]
    window = err.split("(--window ")[1].split(" ")[0]
    cells = err.split("(--max-cells ")[1].split(" ")[0]
    assert float(coarser) > 0.2 and 10 <= float(window) < 60 and int(cells) > 1000000
    for fix in (["--resolution", coarser], ["--resolution", "0.2", "--window", window]):
        rc, out, err = run(capsys, src, "-o", tmp_path / "ok.map.npz", "--max-cells", "1000000", *fix)
        assert rc == 0, (fix, err)


def test_straight_only_drops_the_turns_from_the_heading_or_the_track(tmp_path, capsys):
    # east 40 m, a half-circle turn of radius 5 m, west 40 m: one sounding a second at 1 m/s
    s = np.arange(0.0, 40.0)
    a = np.linspace(-math.pi / 2, math.pi / 2, 16)[1:-1]
    x = np.concatenate([s, 40 + 5 * np.cos(a), 40 - s])
    y = np.concatenate([np.zeros(40), 5 + 5 * np.sin(a), np.full(40, 10.0)])
    compass = np.concatenate([np.full(40, 90.0), 90 - np.degrees(a + math.pi / 2), np.full(40, 270.0)])
    d = 3.0 + 0.05 * x
    n_turn = 14
    src = write_en(tmp_path / "turn.csv", x, y, d, heading=compass, comments=False)
    rc, out, err = run(capsys, src, "-o", tmp_path / "t.map.npz", "--resolution", "1")
    assert rc == 0 and "straight segments: off (--straight-only drops the turns)" in out
    rc, out, err = run(capsys, src, "-o", tmp_path / "t.map.npz", "--resolution", "1", "--straight-only")
    assert rc == 0, err
    removed = int(out.split("straight segments (from the recorded heading")[1].split("): ")[1].split(" ")[0])
    assert n_turn <= removed <= n_turn + 6
    log = nmea_survey(tmp_path / "turn.log", x, y, d, damage=False)  # no heading sentence: from the track
    rc, out, err = run(capsys, log, "-o", tmp_path / "l.map.npz", "--resolution", "1", "--straight-only")
    assert rc == 0, err
    removed = int(out.split("straight segments (from the course over ground (no heading in the file)")[1]
                  .split("): ")[1].split(" ")[0])
    assert n_turn - 4 <= removed <= n_turn + 8


@pytest.mark.parametrize("flag, value, msg", [
    ("--fov", "0", "in (0, 180)"), ("--fov", "wide", "in (0, 180)"),
    ("--resolution", "fine", "a cell size in metres > 0 or 'auto'"), ("--window", "-3", "or 'none'"),
    ("--max-cells", "0", "a positive integer"),
])
def test_bad_grid_options_are_usage_errors(tmp_path, capsys, flag, value, msg):
    with pytest.raises(SystemExit) as e:
        cli.main(["terrain", str(tmp_path), "-o", str(tmp_path / "x.npz"), flag, value])
    assert e.value.code == cli.EXIT_USAGE and msg in capsys.readouterr().err


def test_window_and_straight_only_apply_to_a_humminbird_recording_from_its_heading(tmp_path, capsys, shared_data):
    rec = shared_data / "humminbird-lake-powell"
    rc, out, err = run(capsys, rec, "-o", tmp_path / "x.map.npz", "--window", "50", "--straight-only")
    assert rc == 0, err
    assert "straight segments (from the recorded heading" in out
    assert re.search(r"\d+ outside the window", out)
