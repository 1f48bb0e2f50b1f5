"""The jaxfusion log format: round trips, appends, windowed reads, validation and atomicity."""

import json
import math
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from jaxfusion.io import log as L
from jaxfusion.io.atomic import TMP_PREFIX


def _write_demo(path, *, row_group_rows=4, **kw):
    """A small log holding every table; returns what was written."""
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(5 + i, 3)).astype(np.float32) for i in range(6)]
    images = [rng.uniform(0.0, 4.0, size=(3, 4)).astype(np.float32) for _ in range(3)]
    echoes = [rng.uniform(size=7 + i).astype(np.float32) for i in range(4)]
    t = np.arange(12) * 0.5 + 100.0
    with L.LogWriter(path, metadata={"robot": "r1", "site": "lab"},
                     row_group_rows=row_group_rows, **kw) as w:
        w.add_sensor("sonar0", "sonar", x=0.2, y=0.1, z=0.05, yaw=0.3, pitch=-0.1)
        w.add_sensor("us1", "ultrasound", x=-0.2, y=0.0, yaw=math.pi)
        w.add_sensor("cam", "camera", x=0.3, y=0.0, z=0.5, pitch=0.2, roll=0.01)
        w.write_ranges(t, np.where(np.arange(12) % 2 == 0, "sonar0", "us1"),
                       np.linspace(0.5, 3.0, 12), min_range=0.1, max_range=4.0, fov=0.5)
        w.write_ranges([106.0], "sonar0", [np.inf], min_range=0.1, max_range=4.0, fov=0.5)
        w.write_poses(t, t - 100.0, 2.0 * (t - 100.0), 0.1 * t)
        w.write_poses([106.0], 1.0, 2.0, 0.5, z=0.25)
        for i, c in enumerate(clouds):
            w.write_cloud(100.0 + i, "cam", c)
        for i, d in enumerate(images):
            w.write_depth_image(100.0 + 2 * i, "cam", d, fx=500.0, fy=501.0, cx=2.0, cy=1.5)
        for i, s in enumerate(echoes):
            w.write_echo(100.0 + i, "sonar0", s, spacing=0.05 * (i + 1))
        w.write_gps([100.0, 101.0], [48.1, 48.2], [11.5, 11.6])
    return dict(t=t, clouds=clouds, images=images, echoes=echoes)


def test_round_trip_every_table(tmp_path):
    path = tmp_path / "run"
    src = _write_demo(path)
    log = L.open_log(path)
    s = log.sensors
    assert list(s.sensor_id) == ["sonar0", "us1", "cam"]
    assert list(s.type) == ["sonar", "ultrasound", "camera"]
    assert s.pose("sonar0") == (0.2, 0.1, 0.05, 0.3, -0.1, 0.0)
    assert s.pose("cam")[5] == 0.01
    r = log.read("ranges")
    assert len(r) == 13 and r.range.dtype == np.float32 and r.t.dtype == np.float64
    np.testing.assert_array_equal(r.t[:12], src["t"])
    np.testing.assert_array_equal(r.range[:12], np.linspace(0.5, 3.0, 12).astype(np.float32))
    assert r.range[12] == np.inf and list(r.sensor_id[:2]) == ["sonar0", "us1"]
    np.testing.assert_array_equal(r.fov, np.float32(0.5))
    p = log.read("poses")
    np.testing.assert_array_equal(p.x[:12], src["t"] - 100.0)
    np.testing.assert_array_equal(p.yaw[:12], 0.1 * src["t"])
    assert p.z[12] == 0.25 and p.z[0] == 0.0
    c = log.read("clouds")
    assert len(c) == 6 and c.points.dtype == np.float32
    for i, want in enumerate(src["clouds"]):
        np.testing.assert_array_equal(c.cloud(i), want)
    d = log.read("depth_images")
    for i, want in enumerate(src["images"]):
        np.testing.assert_array_equal(d.image(i), want)
    assert (d.fx[0], d.fy[0], d.cx[0], d.cy[0]) == (500.0, 501.0, 2.0, 1.5)
    e = log.read("echoes")
    for i, want in enumerate(src["echoes"]):
        np.testing.assert_array_equal(e.profile(i), want)
    np.testing.assert_allclose(e.spacing, 0.05 * np.arange(1, 5))
    g = log.read("gps")
    np.testing.assert_array_equal(g.lat, [48.1, 48.2])
    assert log.time_range() == (100.0, 106.0)


def test_manifest_is_versioned_json_with_units_and_metadata(tmp_path):
    path = tmp_path / "run"
    _write_demo(path)
    m = json.loads((path / "manifest.json").read_text())
    assert m["format"] == "jaxfusion-log" and m["version"] == 1
    assert m["units"]["range"] == "m" and m["units"]["yaw"] == "rad"
    assert m["metadata"] == {"robot": "r1", "site": "lab"}
    assert m["tables"]["ranges"]["parts"][0]["rows"] == 13
    log = L.open_log(path)
    assert log.version == 1 and log.metadata["site"] == "lab"
    # every file is Parquet or JSON: nothing else (no pickle) is written
    assert {f.suffix for f in path.iterdir()} == {".parquet", ".json"}


def test_writer_writes_row_groups(tmp_path):
    path = tmp_path / "run"
    _write_demo(path, row_group_rows=4)
    md = pq.ParquetFile(path / "ranges-00000.parquet").metadata
    assert md.num_row_groups == 4 and md.num_rows == 13


def test_append_then_read(tmp_path):
    path = tmp_path / "run"
    _write_demo(path)
    with L.LogWriter(path, mode="a", metadata={"session": 2}) as w:
        w.add_sensor("us2", "ultrasound", x=0.0, y=0.2, yaw=1.0)
        w.write_ranges([107.0, 108.0], ["us1", "us2"], 1.0, min_range=0.1, max_range=4.0, fov=0.5)
        w.write_poses([107.0], 3.0, 4.0, 0.0)
    log = L.open_log(path)
    r = log.read("ranges")
    assert len(r) == 15 and list(r.sensor_id[-2:]) == ["us1", "us2"]
    assert list(log.sensors.sensor_id) == ["sonar0", "us1", "cam", "us2"]
    assert log.metadata == {"robot": "r1", "site": "lab", "session": 2}
    parts = [p["file"] for p in log.manifest["tables"]["ranges"]["parts"]]
    assert parts == ["ranges-00000.parquet", "ranges-00001.parquet"]
    assert len(log.read("clouds")) == 6  # untouched tables stay as they were
    assert sorted(f.name for f in path.glob("sensors-*")) == ["sensors-00001.parquet"]


def test_append_going_back_in_time_is_refused(tmp_path):
    path = tmp_path / "run"
    _write_demo(path)
    before = (path / "manifest.json").read_bytes()
    with pytest.raises(L.LogError, match=r"ranges-00001\.parquet, field 't', row 0: timestamps "
                                         r"go backwards in table 'ranges': t=50\.0 after t=106\.0"):
        with L.LogWriter(path, mode="a") as w:
            w.write_ranges([50.0], "us1", 1.0, min_range=0.1, max_range=4.0, fov=0.5)
    assert (path / "manifest.json").read_bytes() == before
    assert not list(path.glob("*00001*")) and not list(path.glob(".*"))


def test_read_window_is_half_open_and_reads_only_overlapping_row_groups(tmp_path, monkeypatch):
    path = tmp_path / "run"
    src = _write_demo(path, row_group_rows=3)
    log = L.open_log(path)
    calls = []
    orig = pq.ParquetFile.read_row_group

    def counting(self, i, *a, **k):
        calls.append(i)
        return orig(self, i, *a, **k)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", counting)
    r = log.read("ranges", 101.0, 102.5)
    np.testing.assert_array_equal(r.t, [101.0, 101.5, 102.0])
    assert len(calls) == 2  # row groups [100, 101], [101.5, 102.5] of five
    ch = log.read_window(101.0, 103.0, tables=["clouds", "gps"])
    assert list(ch.clouds.t) == [101.0, 102.0] and list(ch.gps.t) == [101.0]
    assert len(ch.ranges) == 0 and ch.t0 == 101.0
    np.testing.assert_array_equal(ch.clouds.cloud(1), src["clouds"][2])


def test_iter_chunks_covers_the_log_once(tmp_path):
    path = tmp_path / "run"
    src = _write_demo(path, row_group_rows=3)
    log = L.open_log(path)
    chunks = list(log.iter_chunks(1.25))
    assert chunks[0].t0 == 100.0 and chunks[-1].t0 <= 106.0 < chunks[-1].t1
    for name in L.TIMED_TABLES:
        full = log.read(name)
        got = np.concatenate([getattr(c, name).t for c in chunks])
        np.testing.assert_array_equal(got, full.t)
    for a, b in zip(chunks, chunks[1:]):
        assert a.t1 == b.t0
    clouds = [c.clouds.cloud(i) for c in chunks for i in range(len(c.clouds))]
    for got, want in zip(clouds, src["clouds"], strict=True):
        np.testing.assert_array_equal(got, want)
    sub = list(log.iter_chunks(1.0, t0=102.0, t1=104.0, tables=["poses"]))
    assert [c.t0 for c in sub] == [102.0, 103.0]
    assert np.concatenate([c.poses.t for c in sub]).tolist() == [102.0, 102.5, 103.0, 103.5]
    with pytest.raises(ValueError, match="duration"):
        list(log.iter_chunks(0.0))


# ----------------------------------------------------------------------------------------------
# refusals on load


def _tamper(path, table, edit):
    f = path / f"{table}-00000.parquet"
    tab = pq.read_table(f)
    pq.write_table(edit(tab), f)
    return f


def _set(tab, name, values, type_=None):
    i = tab.schema.get_field_index(name)
    return tab.set_column(i, pa.field(name, type_ or tab.schema.field(name).type),
                          pa.array(values, type_ or tab.schema.field(name).type))


@pytest.fixture
def demo(tmp_path):
    path = tmp_path / "run"
    _write_demo(path)
    return path


def test_missing_column_is_refused(demo):
    f = _tamper(demo, "ranges", lambda t: t.drop_columns(["fov"]))
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet, field 'fov': missing column") as e:
        L.open_log(demo)
    assert e.value.file == str(f) and e.value.field == "fov" and e.value.row is None


def test_extra_column_is_refused(demo):
    _tamper(demo, "poses", lambda t: t.append_column("speed", pa.array(np.zeros(len(t)))))
    with pytest.raises(L.LogError, match=r"poses-00000\.parquet, field 'speed': unexpected column"):
        L.open_log(demo)


def test_wrong_column_type_is_refused(demo):
    _tamper(demo, "gps", lambda t: _set(t, "t", ["a", "b"], pa.string()))
    with pytest.raises(L.LogError, match=r"gps-00000\.parquet, field 't': column has type string, "
                                         r"expected double"):
        L.open_log(demo)


def test_nan_pose_is_refused_naming_the_row(demo):
    def edit(t):
        x = t.column("x").to_numpy().copy()
        x[5] = np.nan
        return _set(t, "x", x)

    _tamper(demo, "poses", edit)
    with pytest.raises(L.LogError, match=r"poses-00000\.parquet, field 'x', row 5: robot pose must "
                                         r"be finite") as e:
        L.open_log(demo)
    assert e.value.row == 5


def test_nan_mounting_pose_is_refused(demo):
    def edit(t):
        return _set(t, "pitch", [0.0, np.nan, 0.0])

    _tamper(demo, "sensors", edit)
    with pytest.raises(L.LogError, match=r"sensors-00000\.parquet, field 'pitch', row 1: mounting "
                                         r"pose must be finite"):
        L.open_log(demo)


def test_timestamps_going_backwards_are_refused(demo):
    def edit(t):
        v = t.column("t").to_numpy().copy()
        v[7] = 100.0
        return _set(t, "t", v)

    _tamper(demo, "ranges", edit)
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet, field 't', row 7: timestamps go "
                                         r"backwards in table 'ranges': t=100\.0 after t=103\.0"):
        L.open_log(demo)


def test_sensor_without_mounting_pose_is_refused(demo):
    def edit(t):
        ids = t.column("sensor_id").to_pylist()
        ids[3] = "ghost"
        return _set(t, "sensor_id", ids)

    _tamper(demo, "ranges", edit)
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet, field 'sensor_id', row 3: sensor "
                                         r"'ghost' has no mounting pose"):
        L.open_log(demo)


def test_duplicate_sensor_and_unknown_sensor_type_are_refused(tmp_path):
    a = tmp_path / "a"
    _write_demo(a)
    _tamper(a, "sensors", lambda t: _set(t, "sensor_id", ["sonar0", "us1", "sonar0"]))
    with pytest.raises(L.LogError, match=r"field 'sensor_id', row 2: sensor 'sonar0' is declared "
                                         r"twice"):
        L.open_log(a)
    b = tmp_path / "b"
    _write_demo(b)
    _tamper(b, "sensors", lambda t: _set(t, "type", ["sonar", "lidar", "camera"]))
    with pytest.raises(L.LogError, match=r"field 'type', row 1: sensor type must be one of"):
        L.open_log(b)


def test_null_value_is_refused(demo):
    _tamper(demo, "gps", lambda t: _set(t, "lat", [48.0, None]))
    with pytest.raises(L.LogError, match=r"gps-00000\.parquet, field 'lat', row 1: null value"):
        L.open_log(demo)


@pytest.mark.parametrize("version, match", [(2, r"unsupported log version 2 \(this library reads "
                                                 r"version 1\)"),
                                            ("1", r"version must be an int")])
def test_unknown_version_is_refused(demo, version, match):
    m = json.loads((demo / "manifest.json").read_text())
    m["version"] = version
    (demo / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(L.LogError, match=r"manifest\.json, field 'version': " + match):
        L.open_log(demo)


def test_not_a_log_is_refused(tmp_path, demo):
    with pytest.raises(L.LogError, match=r"manifest\.json is missing"):
        L.open_log(tmp_path)
    m = json.loads((demo / "manifest.json").read_text())
    m["format"] = "something-else"
    (demo / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(L.LogError, match=r"field 'format': not a jaxfusion log"):
        L.open_log(demo)
    (demo / "manifest.json").write_text("{not json")
    with pytest.raises(L.LogError, match=r"manifest\.json: corrupt manifest"):
        L.open_log(demo)


def test_bad_list_lengths_are_refused_on_read(demo):
    def bad_depth(t):
        i = t.schema.get_field_index("depth")
        rows = t.column("depth").to_pylist()
        rows[1] = rows[1][:-1]
        return t.set_column(i, t.schema.field("depth"), pa.array(rows, t.schema.field("depth").type))

    _tamper(demo, "depth_images", bad_depth)
    log = L.open_log(demo)
    with pytest.raises(L.LogError, match=r"depth_images-00000\.parquet, field 'depth', row 1: depth "
                                         r"holds 11 values, expected height \* width = 12"):
        log.read("depth_images")

    def bad_points(t):
        i = t.schema.get_field_index("points")
        rows = t.column("points").to_pylist()
        rows[4] = rows[4] + [1.0]
        return t.set_column(i, t.schema.field("points"), pa.array(rows, t.schema.field("points").type))

    _tamper(demo, "clouds", bad_points)
    with pytest.raises(L.LogError, match=r"clouds-00000\.parquet, field 'points', row 4: points "
                                         r"holds 28 values, not a multiple of 3"):
        L.open_log(demo).read("clouds")


def test_truncated_or_corrupt_parquet_file_names_the_file(demo):
    f = demo / "ranges-00000.parquet"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(L.LogError, match=re.escape(str(f)) + r": corrupt or truncated Parquet file"):
        L.open_log(demo)
    f.write_bytes(b"PAR1" + bytes(range(256)) * 4)
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet: corrupt or truncated"):
        L.open_log(demo)
    f.unlink()
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet: part file listed in the manifest "
                                         r"is missing"):
        L.open_log(demo)


# ----------------------------------------------------------------------------------------------
# refusals on write, and atomicity


def test_writer_refuses_bad_rows_naming_file_field_and_row(tmp_path):
    path = tmp_path / "run"
    with pytest.raises(L.LogError, match=r"poses-00000\.parquet, field 'y', row 2: robot pose must "
                                         r"be finite"):
        with L.LogWriter(path) as w:
            w.write_poses([0.0, 1.0], 0.0, 0.0, 0.0)
            w.write_poses([2.0, 3.0], 0.0, [np.nan, 0.0], 0.0)
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet, field 't', row 1: timestamps go "
                                         r"backwards"):
        with L.LogWriter(path) as w:
            w.add_sensor("s", "sonar", x=0.0, y=0.0)
            w.write_ranges([1.0, 0.5], "s", 1.0, min_range=0.1, max_range=2.0, fov=0.3)
    with pytest.raises(L.LogError, match=r"field 'type', row 0: sensor type must be one of"):
        with L.LogWriter(path) as w:
            w.add_sensor("s", "radar", x=0.0, y=0.0)
    with pytest.raises(L.LogError, match=r"field 'max_range', row 0: max_range must be finite and "
                                         r">= min_range"):
        with L.LogWriter(path) as w:
            w.add_sensor("s", "sonar", x=0.0, y=0.0)
            w.write_ranges([1.0], "s", 1.0, min_range=3.0, max_range=2.0, fov=0.3)
    assert not path.exists()


def test_writer_refuses_sensor_without_mounting_pose_at_close(tmp_path):
    path = tmp_path / "run"
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet, field 'sensor_id', row 1: sensor "
                                         r"'front' has no mounting pose"):
        with L.LogWriter(path) as w:
            w.add_sensor("rear", "ultrasound", x=-0.1, y=0.0, yaw=math.pi)
            w.write_ranges([1.0, 2.0], ["rear", "front"], 1.0, min_range=0.1, max_range=2.0, fov=0.3)
    assert not path.exists()


def test_existing_log_is_not_overwritten(demo):
    with pytest.raises(L.LogError, match=r"a log exists here already"):
        L.LogWriter(demo)


def test_writer_that_raises_midway_leaves_no_partial_file(tmp_path):
    path = tmp_path / "run"
    with pytest.raises(RuntimeError, match="boom"):
        with L.LogWriter(path, row_group_rows=2) as w:
            w.add_sensor("s", "sonar", x=0.0, y=0.0)
            w.write_ranges(np.arange(10.0), "s", 1.0, min_range=0.1, max_range=2.0, fov=0.3)
            assert any(path.iterdir())  # row groups are already on disk, under temporary names
            assert all(f.name.startswith(TMP_PREFIX) for f in path.iterdir())  # io/atomic's, beside the log's
            raise RuntimeError("boom")
    assert not path.exists()

    demo = tmp_path / "demo"
    _write_demo(demo)
    before = {f.name: f.read_bytes() for f in demo.iterdir()}
    with pytest.raises(RuntimeError, match="boom"):
        with L.LogWriter(demo, mode="a", row_group_rows=2) as w:
            w.add_sensor("new", "sonar", x=0.0, y=0.0)
            w.write_ranges(107.0 + np.arange(10.0), "new", 1.0, min_range=0.1, max_range=2.0,
                           fov=0.3)
            raise RuntimeError("boom")
    assert {f.name: f.read_bytes() for f in demo.iterdir()} == before
    assert len(L.open_log(demo).read("ranges")) == 13


def test_open_without_validation_uses_parquet_statistics(demo):
    log = L.open_log(demo, validate=False)
    np.testing.assert_array_equal(log.read("ranges", 101.0, 102.0).t, [101.0, 101.5])
    assert log.time_range() == (100.0, 106.0)


@pytest.mark.parametrize("table, field, row, value, match", [
    ("ranges", "t", 12, 1e30, r"ranges-00000\.parquet, field 't', row 12: timestamp must lie within \+/-1e\+10 s"),
    ("poses", "y", 3, -1e12, r"poses-00000\.parquet, field 'y', row 3: robot pose y must lie within \+/-2e\+07 m"),
    ("sensors", "yaw", 0, 3.4e38, r"sensors-00000\.parquet, field 'yaw', row 0: mounting pose yaw must lie within "
                                  r"\+/-100 rad"),
    ("sensors", "x", 1, 1e5, r"sensors-00000\.parquet, field 'x', row 1: mounting pose x must lie within \+/-100 m"),
])
def test_absurd_stamps_poses_and_mounts_are_refused_as_damage(demo, table, field, row, value, match):
    # found by fuzzing: a stamp at 1e30 s made replay walk empty chunks forever; a pose at
    # y = -1e12 m asked for 3e16 bytes of map; a mounting yaw of 3.4e38 rad was accepted
    def edit(t):
        v = t.column(field).to_numpy().copy()
        v[row] = value
        return _set(t, field, v)

    _tamper(demo, table, edit)
    with pytest.raises(L.LogError, match=match):
        L.open_log(demo)


def test_the_writer_refuses_an_absurd_stamp_before_writing_it(tmp_path):
    with pytest.raises(L.LogError, match=r"timestamp must lie within"):
        with L.LogWriter(tmp_path / "run") as w:
            w.add_sensor("us", "ultrasound", x=0.0, y=0.0, yaw=0.0)
            w.write_ranges([1e30], "us", [1.0], min_range=0.1, max_range=3.0, fov=0.5)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("key, value, match", [
    ("units", 5, r"manifest\.json, field 'units': 'units' must be an object, got 5"),
    ("metadata", [1], r"manifest\.json, field 'metadata': 'metadata' must be an object, got \[1\]"),
])
def test_a_manifest_field_of_the_wrong_type_is_a_log_error(demo, key, value, match):
    m = json.loads((demo / "manifest.json").read_text())
    m[key] = value
    (demo / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(L.LogError, match=match):
        L.open_log(demo)


def test_a_part_holding_more_rows_than_the_manifest_says_is_refused(demo):
    # found by fuzzing: a duplicated Parquet row was read silently (manifest 13 rows, 14 read)
    tab = pq.read_table(demo / "ranges-00000.parquet")
    pq.write_table(pa.concat_tables([tab, tab.slice(0, 1)]), demo / "ranges-00000.parquet")
    with pytest.raises(L.LogError, match=r"ranges-00000\.parquet: the manifest says 13 rows, the file holds 14"):
        L.open_log(demo)


def test_a_manifest_row_count_that_is_not_an_int_is_refused(demo):
    m = json.loads((demo / "manifest.json").read_text())
    m["tables"]["ranges"]["parts"][0]["rows"] = "13"
    (demo / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(L.LogError, match=r"'rows' must be an int >= 0, got '13'"):
        L.open_log(demo)


def test_a_part_whose_rows_no_longer_span_the_manifest_times_is_refused(demo):
    # found by fuzzing: the last row deleted and the manifest's row count edited to match was
    # read silently (the manifest's t_max still named the lost row)
    tab = pq.read_table(demo / "gps-00000.parquet")
    pq.write_table(tab.slice(0, 1), demo / "gps-00000.parquet")
    m = json.loads((demo / "manifest.json").read_text())
    m["tables"]["gps"]["parts"][0]["rows"] = 1
    (demo / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(L.LogError, match=r"gps-00000\.parquet, field 't': the manifest says this part spans "
                                         r"t=100\.0 to t=101\.0 s, it holds rows from t=100\.0 to t=100\.0 s"):
        L.open_log(demo)


@pytest.mark.parametrize("value", ["100", None, True, float("nan"), 10 ** 400])
def test_a_manifest_time_span_that_is_not_a_finite_number_is_refused(demo, value):
    m = json.loads((demo / "manifest.json").read_text())
    m["tables"]["poses"]["parts"][0]["t_min"] = value
    (demo / "manifest.json").write_text(json.dumps(m))
    if value is None:  # an absent span is not checked (logs may leave it out)
        L.open_log(demo)
        return
    with pytest.raises(L.LogError, match=r"manifest\.json, field 'tables\.poses': part 'poses-00000\.parquet': "
                                         r"'t_min' must be a finite number \(s\)"):
        L.open_log(demo)


def test_a_string_that_is_not_utf8_is_a_log_error_naming_the_row(demo):
    # found by fuzzing: a flipped byte in a sensor id page raised UnicodeDecodeError
    tab = pq.read_table(demo / "clouds-00000.parquet")
    ids = pa.array([b"cam"] * 2 + [b"c\xe3m"] + [b"cam"] * 3, pa.binary()).cast(pa.string(), safe=False)
    i = tab.schema.get_field_index("sensor_id")
    pq.write_table(tab.set_column(i, "sensor_id", ids), demo / "clouds-00000.parquet", row_group_size=4)
    with pytest.raises(L.LogError, match=r"clouds-00000\.parquet, field 'sensor_id', row 2: string is not UTF-8"):
        L.open_log(demo)


def test_a_part_whose_column_name_is_not_utf8_is_a_corrupt_parquet_log_error(demo):
    # found by fuzzing: a flipped byte in the footer's column name raised UnicodeDecodeError
    f = demo / "gps-00000.parquet"
    b = f.read_bytes()
    f.write_bytes(b.replace(b"lat", b"l\xc9t"))
    with pytest.raises(L.LogError, match=r"gps-00000\.parquet: corrupt or truncated Parquet file"):
        L.open_log(demo)
