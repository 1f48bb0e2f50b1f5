"""``jaxfusion terrain`` on echo-sounder files as users export them (issue 15 points 6, 8, 9),
each a small synthetic fixture built here with exactly the property under test."""

import numpy as np
import pytest
from _terrain_cli_helpers import ddmm, nmea, run

from jaxfusion import cli
from jaxfusion.io.maps import load_map

LAT0, LON0 = 59.9, 10.7
M_PER_DEG_LAT = 111_320.0


def harbour_track(n=400, seed=0):
    """A lawnmower survey of a 30 x 30 m harbour basin 0.5-3.8 m deep (east to west slope plus a
    channel), 2 cm noise: ``(lat, lon, depth)``."""
    rng = np.random.default_rng(seed)
    lines = 8
    per = n // lines
    x = np.concatenate([np.linspace(0, 30, per)[:: 1 if i % 2 == 0 else -1] for i in range(lines)])
    y = np.repeat(np.linspace(0, 30, lines), per)
    depth = 0.5 + 3.3 * (x / 30) ** 1.5 * (0.7 + 0.3 * np.cos(y / 30 * np.pi)) + rng.normal(0, 0.02, len(x))
    depth = np.clip(depth, 0.5, 3.8)
    lat = LAT0 + y / M_PER_DEG_LAT
    lon = LON0 + x / (M_PER_DEG_LAT * np.cos(np.radians(LAT0)))
    return lat, lon, depth


def with_spikes(depth, frac=0.05, seed=1):
    rng = np.random.default_rng(seed)
    d = depth.copy()
    at = rng.choice(len(d), int(frac * len(d)), replace=False)
    d[at] = rng.uniform(26, 33, len(at))
    return d, np.sort(at)


def dm(v, hemi):
    """``59°54.1234'N`` with the degree sign."""
    deg = int(abs(v))
    return f"{deg}\u00b0{(abs(v) - deg) * 60:.5f}'{hemi}"


def write_csv(path, lat, lon, depth, flags=None, *, header=True, time="constant"):
    """Latin-1 bytes (a degree sign), CRLF, semicolons, a constant time field."""
    rows = ["Time;Latitude;Longitude;Depth (m);Quality"] if header else []
    for i, (a, b, d) in enumerate(zip(lat, lon, depth)):
        q = "A" if flags is None or flags[i] else "V"
        t = "2024-05-01T10:00:00" if time == "constant" else f"{i}"
        rows.append(f"{t};{dm(a, 'N')};{dm(b, 'E')};{d:.2f};{q}")
    path.write_bytes(("\r\n".join(rows) + "\r\n").encode("latin-1"))
    return path


@pytest.fixture(scope="module")
def track():
    return harbour_track()


def test_spikes_never_reach_the_grid_and_the_summary_counts_them(tmp_path, capsys, track):
    lat, lon, clean = track
    spiky, at = with_spikes(clean)
    flags = np.ones(len(clean), bool)
    flags[[3, 4]] = False
    spiky[3] = 0.0  # a flagged sounding's depth is never read
    spiky[[7, 8]] = 0.0  # depth 0: no reading
    src = write_csv(tmp_path / "harbour.csv", lat, lon, spiky, flags)
    rc, out, err = run(capsys, src, "-o", tmp_path / "h.map.npz")
    assert rc == 0, err
    n_spikes = len(set(at.tolist()) - {3, 4, 7, 8})
    assert f"400 read, 2 flagged no-bottom, 2 zero (no reading), 0 gated (> 200 m), {n_spikes} despiked" in out
    assert "time: row order (time column is constant)" in out
    assert "format: table (;-separated, latin-1)" in out
    spiked_grid = load_map(tmp_path / "h.map.npz")["depth"]
    d = spiked_grid[np.isfinite(spiked_grid)]
    assert d.max() < 4.5, d.max()
    # the same track without spikes (same flags, same zeros) gives the same grid
    ref = clean.copy()
    ref[[3, 7, 8]] = 0.0
    src2 = write_csv(tmp_path / "clean.csv", lat, lon, ref, flags)
    assert run(capsys, src2, "-o", tmp_path / "c.map.npz")[0] == 0
    clean_grid = load_map(tmp_path / "c.map.npz")["depth"]
    assert clean_grid.shape == spiked_grid.shape
    both = np.isfinite(clean_grid) & np.isfinite(spiked_grid)
    assert both.sum() > 0.95 * np.isfinite(clean_grid).sum()
    assert np.median(np.abs(clean_grid[both] - spiked_grid[both])) < 0.05


def test_columns_map_on_a_headerless_file_with_an_unknown_suffix(tmp_path, capsys, track):
    lat, lon, depth = (v[:120] for v in track)
    src = tmp_path / "survey.xyz123"
    src.write_text("".join(f"{i},{a:.7f},{b:.7f},{d:.2f},1\n" for i, (a, b, d) in enumerate(zip(lat, lon, depth))))
    rc, out, err = run(capsys, src, "-o", tmp_path / "k.map.npz", "--columns", "time=0,lat=1,lon=2,depth=3,quality=4",
                       "--despike", "0", "--max-depth", "0")
    assert rc == 0, err
    assert "120 read" in out and "(gate off)" in out and "(despiker off)" in out and "120 used" in out
    assert "time: column" in out and "EPSG:32632" in out


def test_nmea_without_checksums_and_a_proprietary_sentence(tmp_path, capsys, track):
    lat, lon, depth = (v[:150] for v in track)
    spiky, at = with_spikes(depth, seed=4)
    lines = []
    for i, (a, b, d) in enumerate(zip(lat, lon, spiky)):
        body = f"GPGLL,{ddmm(a, 2)},N,{ddmm(b, 3)},E,10{i // 60:02d}{i % 60:02d},A"
        lines.append("$" + body if i % 2 else nmea(body))  # every other sentence has no checksum
        lines.append(nmea(f"SDDBT,,f,{d:.2f},M,,F") if i != 20 else nmea("SDDBT,,f,,M,,F"))
        if i % 50 == 0:
            lines.append("$PSMDST,1,2,3")
    src = tmp_path / "sounder.dat"  # not a suffix anything used to route on
    src.write_text("\n".join(lines) + "\n")
    rc, out, err = run(capsys, src, "-o", tmp_path / "n.map.npz")
    assert rc == 0, err
    assert "format: NMEA-0183" in out
    assert f"150 read, 1 flagged no-bottom, 0 zero (no reading), 0 gated (> 200 m), {len(at) - (20 in at)} despiked" in out
    assert "75 read without a checksum" in out and "proprietary skipped: PSMDST 3" in out
    d = load_map(tmp_path / "n.map.npz")["depth"]
    assert np.nanmax(d) < 4.5


def test_an_unknown_format_lists_the_formats_and_what_it_saw(tmp_path, capsys):
    src = tmp_path / "notes.csv"
    src.write_text("boat;skipper\nAurora;Ann\n")
    rc, out, err = run(capsys, src, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "Traceback" not in err
    assert "notes.csv: not a sounding format" in err and "first line 'boat;skipper'" in err
    assert "NMEA-0183 text log" in err and "Humminbird" in err and "--columns" in err
    blob = tmp_path / "blob.bin"
    blob.write_bytes(bytes(range(64)))
    rc, out, err = run(capsys, blob, "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "first bytes 00 01 02 03" in err


def test_bad_input_and_usage_errors(tmp_path, capsys):
    src = tmp_path / "t.csv"
    src.write_text("lat,lon,depth\n59.9,10.7,2\n")
    rc, _, err = run(capsys, src, "-o", tmp_path / "x.map.npz", "--columns", "lat=0,lon=0,depth=2")
    assert rc == cli.EXIT_INPUT and "columns uses a column twice" in err
    rc, _, err = run(capsys, tmp_path / "missing.csv", "-o", tmp_path / "x.map.npz")
    assert rc == cli.EXIT_INPUT and "missing.csv: no such recording" in err
    for bad in (["--despike", "4"], ["--max-depth", "-1"]):
        with pytest.raises(SystemExit) as e:
            cli.main(["terrain", str(src), "-o", str(tmp_path / "x.npz"), *bad])
        assert e.value.code == cli.EXIT_USAGE
    assert "odd number of soundings" in capsys.readouterr().err
