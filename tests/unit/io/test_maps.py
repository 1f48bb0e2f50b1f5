"""Tests of the map files (jaxfusion.io.maps): the ``.npz`` round trip, the costmap and
map_server exports read back by independent readers, and the error paths of ``load_map``."""

import json
import pathlib
import tempfile
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

import jaxfusion as jf
from jaxfusion import io as jio

CODES = np.array([jf.FREE_COST, jf.LETHAL, jf.NO_INFORMATION], np.uint8)


def _costmap(seed, shape):
    return np.random.default_rng(seed).choice(CODES, size=shape)


def _files(folder):
    return sorted(p.name for p in pathlib.Path(folder).iterdir())


def _map_server_yaml(text):
    """The flat ``key: value`` YAML map_server reads (numbers, ``[a, b, c]`` lists, strings)."""
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        value = value.strip()
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def _map_server_occupancy(pgm_path, meta):
    """map_server's ``trinary`` load (map_io's loadMapFromFile), written out: a pixel's
    occupancy is ``p = (255 - v) / 255`` (``negate: 0``), 100 above ``occupied_thresh``, 0 below
    ``free_thresh``, -1 between; image row 0 is the map's top row (largest y)."""
    with Image.open(pgm_path) as img:
        assert img.format == "PPM" and img.mode == "L"  # Pillow reads PGM through its PPM plugin
        v = np.asarray(img, np.float64)
    assert meta["negate"] == 0 and meta["mode"] == "trinary"
    p = (255.0 - v) / 255.0
    occ = np.where(p > meta["occupied_thresh"], 100, np.where(p < meta["free_thresh"], 0, -1))
    return occ[::-1]  # OccupancyGrid data starts at the lower-left cell


# ------------------------------------------------------------------------------ save_map / load_map


@settings(max_examples=15, deadline=None)
@given(h=st.integers(1, 6), w=st.integers(1, 6), seed=st.integers(0, 2**16),
       origin=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
       resolution=st.floats(1e-3, 10.0))
def test_save_map_then_load_map_gives_back_every_array(h, w, seed, origin, resolution):
    rng = np.random.default_rng(seed)
    cost = _costmap(seed, (h, w))
    prob = rng.uniform(0.0, 1.0, (h, w)).astype(np.float32)
    elev = rng.normal(size=(h, w)).astype(np.float32)
    with tempfile.TemporaryDirectory() as d:
        path = jf.save_map(pathlib.Path(d) / "m.map.npz", costmap=cost, origin=origin, resolution=resolution,
                           us_prob=prob, elevation=elev, crs="EPSG:32612")
        assert path == pathlib.Path(d) / "m.map.npz" and _files(d) == ["m.map.npz"]  # no temporary left
        m = jf.load_map(path)
    assert set(m) == {"costmap", "origin", "resolution", "us_prob", "elevation", "crs"}
    assert m["costmap"].dtype == np.uint8 and m["us_prob"].dtype == np.float32
    assert m["origin"].dtype == np.float64 and m["elevation"].dtype == np.float32
    np.testing.assert_array_equal(m["costmap"], cost)
    np.testing.assert_array_equal(m["us_prob"], prob)
    np.testing.assert_array_equal(m["elevation"], elev)
    np.testing.assert_array_equal(m["origin"], np.asarray(origin, np.float64))
    assert float(m["resolution"]) == resolution and str(m["crs"]) == "EPSG:32612"


def test_save_map_writes_only_the_given_optional_arrays(tmp_path):
    path = jf.save_map(tmp_path / "m.npz", costmap=np.zeros((2, 3), np.uint8), origin=(0.0, 0.0), resolution=0.05)
    assert set(jf.load_map(path)) == {"costmap", "origin", "resolution"}


def test_save_map_replaces_an_existing_map(tmp_path):
    path = tmp_path / "m.npz"
    jf.save_map(path, costmap=np.zeros((2, 2), np.uint8), origin=(0.0, 0.0), resolution=0.1)
    jf.save_map(path, costmap=np.full((3, 1), jf.LETHAL, np.uint8), origin=(1.0, 2.0), resolution=0.2)
    m = jf.load_map(path)
    assert m["costmap"].shape == (3, 1) and np.all(m["costmap"] == jf.LETHAL)
    assert tuple(m["origin"]) == (1.0, 2.0) and _files(tmp_path) == ["m.npz"]


def test_save_map_creates_the_folder(tmp_path):
    path = jf.save_map(tmp_path / "a" / "b" / "m.npz", costmap=np.zeros((1, 1), np.uint8), origin=(0, 0),
                       resolution=1.0)
    assert path.is_file()


def test_load_map_rejects_a_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.npz: no such map file"):
        jf.load_map(tmp_path / "nope.npz")


def test_load_map_rejects_a_file_that_is_not_an_npz(tmp_path):
    bad = tmp_path / "m.npz"
    bad.write_text("costmap = 0\n")
    with pytest.raises(ValueError, match=r"m\.npz: not a readable map \.npz"):
        jf.load_map(bad)


def test_load_map_rejects_a_folder(tmp_path):
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(ValueError, match=r"d\.npz: is a directory, not a map \.npz"):
        jf.load_map(tmp_path / "d.npz")


def test_load_map_rejects_an_empty_file(tmp_path):
    # found by fuzzing: numpy's EOFError reached the user as a traceback
    (tmp_path / "m.npz").write_bytes(b"")
    with pytest.raises(ValueError, match=r"m\.npz: not a readable map \.npz \(empty file\)"):
        jf.load_map(tmp_path / "m.npz")


def test_load_map_rejects_a_truncated_npz(tmp_path):
    np.savez_compressed(tmp_path / "m.npz", costmap=np.zeros((20, 20), np.uint8), origin=np.zeros(2),
                        resolution=np.asarray(0.1))
    data = (tmp_path / "m.npz").read_bytes()
    (tmp_path / "m.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"m\.npz: not a readable map \.npz"):
        jf.load_map(tmp_path / "m.npz")


@pytest.mark.parametrize("key, value, match", [
    ("resolution", np.asarray(np.nan), r"resolution must be one finite number > 0, got nan"),
    ("resolution", np.asarray([0.1, 0.2]), r"resolution must be one finite number > 0"),
    ("resolution", np.asarray(-1.0), r"resolution must be one finite number > 0, got -1.0"),
    ("origin", np.asarray([np.inf, 0.0]), r"origin must hold a finite \(x, y\)"),
    ("origin", np.asarray([1.0]), r"origin must hold a finite \(x, y\), got \[1.0\]"),
])
def test_load_map_rejects_a_bad_resolution_or_origin(tmp_path, key, value, match):
    arrays = dict(costmap=np.zeros((2, 2), np.uint8), origin=np.zeros(2), resolution=np.asarray(0.1))
    arrays[key] = value
    np.savez(tmp_path / "m.npz", **arrays)
    with pytest.raises(ValueError, match=match):
        jf.load_map(tmp_path / "m.npz")


def test_load_map_refuses_pickled_arrays(tmp_path):
    bad = tmp_path / "m.npz"
    np.savez(bad, costmap=np.zeros((2, 2), np.uint8), origin=np.zeros(2), resolution=np.asarray(0.1),
             extra=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"m\.npz: not a readable map \.npz \(.*allow_pickle"):
        jf.load_map(bad)


@pytest.mark.parametrize("missing", ["costmap", "origin", "resolution"])
def test_load_map_names_the_missing_array(tmp_path, missing):
    arrays = dict(costmap=np.zeros((2, 2), np.uint8), origin=np.zeros(2), resolution=np.asarray(0.1))
    del arrays[missing]
    np.savez(tmp_path / "m.npz", **arrays)
    with pytest.raises(ValueError, match=rf"m\.npz: map file has no '{missing}' array"):
        jf.load_map(tmp_path / "m.npz")


@pytest.mark.parametrize("shape", [(4,), (2, 2, 2)])
def test_load_map_rejects_a_costmap_that_is_not_2d(tmp_path, shape):
    np.savez(tmp_path / "m.npz", costmap=np.zeros(shape, np.uint8), origin=np.zeros(2), resolution=np.asarray(0.1))
    with pytest.raises(ValueError, match=r"m\.npz: costmap must be 2D, got shape"):
        jf.load_map(tmp_path / "m.npz")


# ------------------------------------------------------------------------------ export_costmap


def test_export_costmap_writes_the_costmap_and_its_metadata(tmp_path):
    cost = _costmap(3, (4, 7))
    m = dict(costmap=cost, origin=np.array([-1.25, 2.5, 0.0]), resolution=np.asarray(0.05))
    paths = jf.export_costmap(m, tmp_path / "out" / "run1")
    assert paths == [tmp_path / "out" / "run1.npy", tmp_path / "out" / "run1.json"]
    assert _files(tmp_path / "out") == ["run1.json", "run1.npy"]
    back = np.load(paths[0], allow_pickle=False)
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, cost)
    meta = json.loads(paths[1].read_text())
    assert meta["resolution"] == 0.05 and meta["origin"] == [-1.25, 2.5] and meta["shape"] == [4, 7]
    assert meta["convention"].startswith("costmap_2d: 0 free, 254 lethal, 255 unknown")


def test_export_costmap_keeps_a_large_origin_exactly(tmp_path):
    m = dict(costmap=np.zeros((1, 1), np.uint8), origin=np.array([432101.2537, 4123456.789]), resolution=0.5)
    _, js = jf.export_costmap(m, tmp_path / "utm")
    assert json.loads(js.read_text())["origin"] == [432101.2537, 4123456.789]


# ------------------------------------------------------------------------------ export_occupancy_grid


def test_export_occupancy_grid_writes_pgm_and_yaml_beside_each_other(tmp_path):
    m = dict(costmap=_costmap(0, (3, 5)), origin=np.array([1.5, -2.0]), resolution=0.05)
    paths = jf.export_occupancy_grid(m, tmp_path / "map.png")  # the suffix is replaced
    assert paths == [tmp_path / "map.pgm", tmp_path / "map.yaml"]
    assert _files(tmp_path) == ["map.pgm", "map.yaml"]
    raw = paths[0].read_bytes()
    with Image.open(paths[0]) as img:
        pixels = np.asarray(img).tobytes()
    assert raw.startswith(b"P5\n") and raw.endswith(pixels)
    assert len(raw) - raw.index(b"\n255\n") - len(b"\n255\n") == 3 * 5  # one byte a cell after the header
    meta = _map_server_yaml(paths[1].read_text())
    assert meta == {"image": "map.pgm", "mode": "trinary", "resolution": 0.05, "origin": [1.5, -2.0, 0.0],
                    "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196}


def test_export_occupancy_grid_uses_map_server_pixel_values_top_row_first(tmp_path):
    cost = np.array([[jf.LETHAL, jf.FREE_COST], [jf.NO_INFORMATION, jf.LETHAL]], np.uint8)  # row 0: lowest y
    pgm, _ = jf.export_occupancy_grid(dict(costmap=cost, origin=(0.0, 0.0), resolution=1.0), tmp_path / "m")
    with Image.open(pgm) as img:
        assert img.size == (2, 2)
        np.testing.assert_array_equal(np.asarray(img), [[205, 0], [0, 254]])


@settings(max_examples=20, deadline=None)
@given(h=st.integers(1, 8), w=st.integers(1, 8), seed=st.integers(0, 2**16),
       occupied=st.floats(0.2, 0.99), free=st.floats(0.01, 0.19))
def test_map_server_reads_the_export_back_as_the_costmap(h, w, seed, occupied, free):
    # 0 / 254 / 205 are read as p = 1, 1/255 and 50/255 = 0.196...: any thresholds with
    # free_thresh in (1/255, 0.196) and occupied_thresh in (0.196, 1) give back the classes
    cost = _costmap(seed, (h, w))
    with tempfile.TemporaryDirectory() as d:
        pgm, ym = jf.export_occupancy_grid(dict(costmap=cost, origin=(0.0, 0.0), resolution=0.1),
                                           pathlib.Path(d) / "m", occupied_thresh=occupied, free_thresh=free)
        meta = _map_server_yaml(ym.read_text())
        assert meta["occupied_thresh"] == occupied and meta["free_thresh"] == free
        grid = _map_server_occupancy(pgm, meta)
    want = np.select([cost == jf.LETHAL, cost == jf.FREE_COST], [100, 0], -1)
    np.testing.assert_array_equal(grid, want)


def test_export_occupancy_grid_origin_is_the_lower_left_corner(tmp_path):
    grid = jf.make_grid(origin=(-3.0, 1.25), resolution=0.25, shape=(6, 4))
    m = dict(costmap=np.zeros(tuple(grid.shape), np.uint8), origin=np.asarray(grid.origin), resolution=grid.resolution)
    _, ym = jf.export_occupancy_grid(m, tmp_path / "m")
    meta = _map_server_yaml(ym.read_text())
    assert meta["origin"] == [-3.0, 1.25, 0.0] and meta["resolution"] == 0.25


def test_export_occupancy_grid_keeps_a_large_origin_to_the_millimetre(tmp_path):
    m = dict(costmap=np.zeros((2, 2), np.uint8), origin=np.array([432101.25, 4123456.75]), resolution=0.5)
    _, ym = jf.export_occupancy_grid(m, tmp_path / "m")
    x, y, _ = _map_server_yaml(ym.read_text())["origin"]
    assert abs(x - 432101.25) < 1e-3 and abs(y - 4123456.75) < 1e-3


# ------------------------------------------------------------------------------ terrain and GeoTIFF


def _terrain_result():
    depth = np.array([[1.0, np.nan, 2.5], [3.0, 4.0, np.nan]], np.float32)
    grid = types.SimpleNamespace(origin=np.array([-1.0, -0.5, -10.0]), resolution=0.5)
    return types.SimpleNamespace(grid=grid, depth=depth, offset=np.array([432100.0, 4123400.0]), epsg=32612,
                                 crs_wkt='PROJCS["WGS 84 / UTM zone 12N"]')


def test_save_terrain_writes_a_map_load_map_reads(tmp_path):
    res = _terrain_result()
    m = jf.load_map(jio.save_terrain(tmp_path / "t.npz", res))
    np.testing.assert_array_equal(m["depth"], res.depth)
    np.testing.assert_array_equal(m["costmap"], [[jf.FREE_COST, jf.NO_INFORMATION, jf.FREE_COST],
                                                 [jf.FREE_COST, jf.FREE_COST, jf.NO_INFORMATION]])
    np.testing.assert_array_equal(m["origin"], [432099.0, 4123399.5])  # offset plus the grid's corner
    assert float(m["resolution"]) == 0.5 and int(m["epsg"]) == 32612 and str(m["crs_wkt"]) == res.crs_wkt


def test_export_geotiff_writes_the_terrain_depth_north_up(tmp_path):
    import tifffile

    m = jf.load_map(jio.save_terrain(tmp_path / "t.npz", _terrain_result()))
    paths = jf.export_geotiff(m, tmp_path / "out" / "lake.png")
    assert paths == [tmp_path / "out" / "lake.tif"]
    assert _files(tmp_path / "out") == ["lake.prj", "lake.tfw", "lake.tif"]
    img = tifffile.imread(paths[0])
    want = np.where(np.isfinite(m["depth"]), m["depth"], -9999.0)[::-1]  # row 0: the north edge
    np.testing.assert_array_equal(img, want)
    assert (tmp_path / "out" / "lake.prj").read_text() == str(m["crs_wkt"])


@pytest.mark.parametrize("drop", ["depth", "epsg"])
def test_export_geotiff_needs_a_terrain_map(tmp_path, drop):
    m = jf.load_map(jio.save_terrain(tmp_path / "t.npz", _terrain_result()))
    del m[drop]
    with pytest.raises(ValueError, match=r"geotiff export needs a terrain map \(with 'depth' and 'epsg'\)"):
        jf.export_geotiff(m, tmp_path / "x")
    assert _files(tmp_path) == ["t.npz"]
