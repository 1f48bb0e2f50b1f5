"""Humminbird .DAT / .SON / .IDX reader: real Lake Powell recording, damaged copies, errors."""

import functools
import shutil
import struct

import numpy as np
import pytest

from jaxfusion.io import humminbird as H

HB = "humminbird-lake-powell"


@functools.lru_cache(maxsize=1)
def _read(folder):
    return H.read_recording(folder)


@pytest.fixture
def recording(shared_data):
    return _read(shared_data / HB)  # parsed once per session (about 2 s)


@pytest.fixture
def son_copy(shared_data, tmp_path):
    dst = tmp_path / "B001.SON"
    shutil.copyfile(shared_data / HB / "B001.SON", dst)
    return dst


def test_reads_both_beams_with_documented_ping_counts(recording):
    b0, b1 = recording.beams["B000"], recording.beams["B001"]
    assert (b0.n_pings, b1.n_pings) == (1726, 1727)
    assert (b0.name, b1.name) == ("down_low", "down_high")
    assert set(np.unique(b0.frequency_hz)) == {83000} and set(np.unique(b1.frequency_hz)) == {200000}
    assert b0.skipped == [] and b1.skipped == []


def test_navigation_is_in_documented_ranges(recording):
    b = recording.beams["B001"]
    assert b.depth_m.min() == pytest.approx(1.0) and b.depth_m.max() == pytest.approx(6.6)
    assert b.time_s[0] == 0.0 and b.time_s[-1] == pytest.approx(150.617)
    assert 36.877 < b.latitude_deg.min() < b.latitude_deg.max() < 36.8789
    assert -111.5171 < b.longitude_deg.min() < b.longitude_deg.max() < -111.5142
    assert 1.4 <= b.speed_m_s.min() and b.speed_m_s.max() <= 3.0
    assert np.all((b.heading_rad >= 0) & (b.heading_rad < 2 * np.pi))
    # positions are quantised to 1 m, so compare over every 50th ping (~4 s): the track length
    # from positions agrees with speed x time (293 m) and the course with the heading, which
    # checks the Mercator inversion and the speed / heading units
    from jaxfusion.io.geo import to_local_metres
    x, y, _ = to_local_metres(b.latitude_deg[::50], b.longitude_deg[::50])
    dist = np.sum(np.hypot(np.diff(x), np.diff(y)))
    assert dist == pytest.approx(np.sum(b.speed_m_s[1:] * np.diff(b.time_s)), rel=0.03)
    cog = np.arctan2(np.diff(x), np.diff(y)) % (2 * np.pi)
    err = np.angle(np.exp(1j * (cog - b.heading_rad[::50][1:])))
    assert np.median(np.abs(err)) < np.radians(6)


def test_profiles_are_padded_with_a_mask(recording):
    b = recording.beams["B000"]
    assert b.amplitude.shape == (b.n_pings, int(b.n_samples.max()))
    assert b.amplitude.dtype == np.uint8
    np.testing.assert_array_equal(b.mask.sum(axis=1), b.n_samples)
    assert np.all(b.amplitude[~b.mask] == 0)
    assert set(np.unique(b.n_samples)) <= {1479, 1495, 1550}


def test_sample_spacing_estimate_puts_bottom_echo_at_reported_depth(recording):
    for b in recording.beams.values():
        assert b.spacing_estimated
        assert 0.015 < b.sample_spacing_m < 0.02
        rows = np.arange(b.n_pings)
        amp = b.amplitude.astype(float)

        def rise(spacing):
            idx = np.rint(b.depth_m / spacing).astype(int)
            return np.mean(amp[rows, idx + 1] - amp[rows, idx - 3])
        best = rise(b.sample_spacing_m)
        assert best > 5  # 0-255 amplitude units, mean over pings
        assert best > rise(0.9 * b.sample_spacing_m) and best > rise(1.1 * b.sample_spacing_m)


def test_record_offsets_match_the_idx_index(recording, shared_data):
    for stem, b in recording.beams.items():
        t_ms, off = H.read_idx(shared_data / HB / f"{stem}.IDX")
        np.testing.assert_array_equal(off, b.offset)
        np.testing.assert_array_equal(t_ms, np.rint(b.time_s * 1000).astype(np.int64))


def test_dat_header_decodes_start_time_and_position(recording):
    h = recording.header
    assert h["water_type"] == "fresh" and h["name"] == "R01224.SON"
    assert h["unix_time_s"] == 1382657324  # 2013-10-24 UTC
    b = recording.beams["B001"]
    assert h["latitude_deg"] == pytest.approx(b.latitude_deg[0], abs=1e-9)
    assert h["length_ms"] == 150617


def test_latlon_conversion_inverts_spherical_mercator():
    lat, lon = H.humminbird_to_latlon(0.0, 0.0)
    assert (float(lat), float(lon)) == (0.0, 0.0)
    lon_x = np.radians(-111.5) * H.HUMMINBIRD_RADIUS_M
    assert float(H.humminbird_to_latlon(lon_x, 0.0)[1]) == pytest.approx(-111.5)


def test_corrupt_header_is_skipped_and_counted_with_offset(son_copy, shared_data):
    b = bytearray(son_copy.read_bytes())
    _, off = H.read_idx(shared_data / HB / "B001.IDX")
    bad = int(off[10])
    b[bad + 4] = 0x07  # tag byte replaced by an unknown tag
    son_copy.write_bytes(bytes(b))
    beam = H.read_son(son_copy, sample_spacing_m=0.0178)
    assert beam.n_pings == 1726
    assert len(beam.skipped) == 1 and beam.skipped[0][0] == bad
    assert "unknown tag" in beam.skipped[0][1]
    assert bad not in set(beam.offset.tolist())


def test_wrong_sample_count_is_skipped_and_walk_resumes(son_copy, shared_data):
    b = bytearray(son_copy.read_bytes())
    _, off = H.read_idx(shared_data / HB / "B001.IDX")
    bad = int(off[20])
    b[bad + 62:bad + 66] = struct.pack(">I", 10)  # A0 count no longer reaches the next record
    son_copy.write_bytes(bytes(b))
    beam = H.read_son(son_copy, sample_spacing_m=0.0178)
    assert beam.n_pings == 1726
    assert beam.skipped == [(bad, "record length does not reach the next record")]


def test_truncated_last_record_is_skipped_and_counted(son_copy, shared_data):
    _, off = H.read_idx(shared_data / HB / "B001.IDX")
    data = son_copy.read_bytes()
    son_copy.write_bytes(data[:int(off[-1]) + 200])
    beam = H.read_son(son_copy, sample_spacing_m=0.0178)
    assert beam.n_pings == 1726
    assert len(beam.skipped) == 1 and beam.skipped[0][0] == int(off[-1])
    assert beam.skipped[0][1].startswith("truncated record")


def test_garbage_before_first_record_is_reported(son_copy):
    son_copy.write_bytes(b"\x00" * 7 + son_copy.read_bytes())
    beam = H.read_son(son_copy, sample_spacing_m=0.0178)
    assert beam.n_pings == 1727 and beam.skipped == [(0, "7 bytes before the first record")]


def test_unparsable_files_raise_naming_file_and_offset(tmp_path):
    empty = tmp_path / "E.SON"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"E\.SON: empty file.*offset 0"):
        H.read_son(empty)
    junk = tmp_path / "J.SON"
    junk.write_bytes(b"hello world" * 10)
    with pytest.raises(ValueError, match=r"J\.SON: no Humminbird record magic .* offset 0"):
        H.read_son(junk)
    broken = tmp_path / "K.SON"
    broken.write_bytes(b"\x00\x00" + H.MAGIC + b"\x80\x00\x00")
    with pytest.raises(ValueError, match=r"K\.SON: no decodable Humminbird record; first failure at offset 2"):
        H.read_son(broken)
    dat = tmp_path / "x.DAT"
    dat.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match=r"x\.DAT: not a Humminbird \.DAT header at offset 0"):
        H.read_dat(dat)
    idx = tmp_path / "x.IDX"
    idx.write_bytes(b"\x00" * 5)
    with pytest.raises(ValueError, match=r"x\.IDX: no complete \(time, offset\) entry at offset 0"):
        H.read_idx(idx)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="path .*empty has no .SON files"):
        H.read_recording(tmp_path / "empty")
    with pytest.raises(ValueError, match="path .*missing does not exist"):
        H.read_recording(tmp_path / "missing")


def test_bad_arguments_raise_naming_the_argument(son_copy):
    with pytest.raises(ValueError, match="sample_spacing_m must be a positive number"):
        H.read_son(son_copy, sample_spacing_m=-1.0)
    with pytest.raises(ValueError, match="depth_m needs at least two pings"):
        H.estimate_sample_spacing(np.array([0.0, np.nan]), np.zeros((2, 10)), np.ones((2, 10), bool))
    with pytest.raises(ValueError, match="depth_m does not fit inside the profiles"):
        H.estimate_sample_spacing(np.array([100.0, 200.0]), np.zeros((2, 10)), np.ones((2, 10), bool))


# ---- synthetic recordings with the damage real ones carry (no shared data needed) -------------

def _record(num, t_ms, depth_dm=50, n=64):
    """One .SON ping record in the 900-series layout (see the reader's module docs)."""
    tags = [(0x80, struct.pack(">i", num)), (0x81, struct.pack(">i", t_ms)),
            (0x82, struct.pack(">i", -12_380_000)), (0x83, struct.pack(">i", 4_430_000 + num)),
            (0x84, struct.pack(">hh", 1, 900)), (0x87, struct.pack(">i", depth_dm)),
            (0x50, bytes([1])), (0x92, struct.pack(">i", 200_000)), (0xA0, struct.pack(">I", n))]
    head = H.MAGIC + b"".join(bytes([t]) + v for t, v in tags) + b"\x21"
    prof = np.zeros(n, np.uint8)
    prof[40:44] = 200
    return head + prof.tobytes()


def _son(tmp_path, records, name="B001.SON"):
    data = b"".join(_record(*r) for r in records)
    p = tmp_path / name
    p.write_bytes(data)
    offs, pos = [], 0
    for r in records:
        offs.append(pos)
        pos += len(_record(*r))
    return p, offs


def test_records_out_of_order_are_dropped_and_listed_with_their_offset(tmp_path):
    # found by fuzzing: record numbers 3666 then 3660 (time going back) were read silently
    recs = [(3648 + 6 * k, 100 * k) for k in range(6)]
    recs.insert(4, (3660, 250))  # a copy of an earlier record, out of place
    p, offs = _son(tmp_path, recs)
    beam = H.read_son(p, sample_spacing_m=0.02)
    assert beam.n_pings == 6 and beam.amplitude.shape[0] == beam.mask.shape[0] == 6
    assert beam.record_number.tolist() == [3648, 3654, 3660, 3666, 3672, 3678]
    assert beam.skipped == [(offs[4], "out of order: record 3660 at 250 ms after record 3666 at 300 ms (dropped)")]
    assert beam.gaps == [] and beam.n_missing_records == 0


def test_a_hole_in_the_record_numbers_is_counted_as_missing_records(tmp_path):
    # found by fuzzing: a gap 3654 -> 3666 (one record cut out) gave skipped=[]
    recs = [(3642, 0), (3648, 100), (3654, 200), (3666, 400), (3672, 500), (3690, 800)]
    p, offs = _son(tmp_path, recs)
    beam = H.read_son(p, sample_spacing_m=0.02)
    assert beam.n_pings == 6 and beam.skipped == []
    assert beam.gaps == [(offs[3], "1 record(s) missing between record 3654 and 3666 (usual step 6)"),
                         (offs[5], "2 record(s) missing between record 3672 and 3690 (usual step 6)")]
    assert beam.n_missing_records == 3


def test_the_idx_beside_a_son_is_checked_against_its_records(tmp_path):
    recs = [(6 * k, 100 * k) for k in range(5)]
    p, offs = _son(tmp_path, recs)
    # an index with one time wrong, one entry pointing at no record, one record missing
    idx = [(0, offs[0]), (100, offs[1]), (999, offs[2]), (300, offs[3]), (400, offs[3] + 7)]
    (tmp_path / "B001.IDX").write_bytes(b"".join(struct.pack(">II", t, o) for t, o in idx))
    rec = H.read_recording(tmp_path, sample_spacing_m=0.02)
    assert rec.beams["B001"].index_problems == sorted([
        (offs[2], "the .IDX gives 999 ms, the record 200 ms"),
        (offs[3] + 7, "the .IDX lists a record here (400 ms) that was not read"),
        (offs[4], "a record the .IDX does not list")])


def test_a_matching_idx_gives_no_index_problems(tmp_path):
    recs = [(6 * k, 100 * k) for k in range(5)]
    p, offs = _son(tmp_path, recs)
    (tmp_path / "B001.IDX").write_bytes(b"".join(struct.pack(">II", 100 * k, o) for k, o in enumerate(offs)))
    assert H.read_recording(tmp_path, sample_spacing_m=0.02).beams["B001"].index_problems == []


def test_a_son_that_is_a_directory_is_a_value_error_naming_it(tmp_path):
    # found by fuzzing: IsADirectoryError reached the user as a traceback
    (tmp_path / "B001.SON").mkdir()
    with pytest.raises(ValueError, match=r"B001\.SON: not a file"):
        H.read_recording(tmp_path)


def test_records_dropped_out_of_order_leave_one_amplitude_row_per_ping(tmp_path):
    # found by fuzzing (benchmarks/fuzz_readers.py): the amplitude kept a row per record decoded,
    # so a dropped record left extra rows and the spacing estimate raised an IndexError
    recs = [(10 * k, 100 * k, 30 + 3 * (k % 7)) for k in range(8)]
    recs.insert(5, recs[2])  # a record repeated out of place
    p, _ = _son(tmp_path, recs)
    for spacing in (0.02, None):
        beam = H.read_son(p, sample_spacing_m=spacing)
        assert beam.n_pings == 8 and len(beam.skipped) == 1
        assert beam.amplitude.shape[0] == beam.mask.shape[0] == 8
        assert beam.mask.sum(1).tolist() == beam.n_samples.tolist()


def test_a_spacing_that_cannot_be_estimated_is_a_value_error_naming_the_file(tmp_path):
    # found by fuzzing: the estimator's ValueError did not say which file
    p, _ = _son(tmp_path, [(0, 0, 0), (10, 100, 0), (20, 200, 0)])  # no positive depth
    with pytest.raises(ValueError, match=r"B001\.SON: cannot estimate the sample spacing of its 3 records: depth_m"):
        H.read_son(p)


def test_a_dat_header_with_impossible_fields_lists_them_with_their_offsets(tmp_path):
    # found by fuzzing: a position off the map and a negative record count were read silently
    b = bytearray(64)
    b[0] = 0xC1
    b[20:32] = struct.pack(">iii", 1_500_000_000, -12_380_000, 2_100_000_000)
    b[44:52] = struct.pack(">ii", -5, 1000)
    (tmp_path / "x.DAT").write_bytes(bytes(b))
    h = H.read_dat(tmp_path / "x.DAT")
    assert [off for off, _ in h["problems"]] == [28, 44]
    assert h["problems"][0][1].startswith("northing 2100000000 m is off the map")
    assert h["problems"][1][1] == "record count -5 is negative"
    b[28:32] = struct.pack(">i", 4_430_000)
    b[44:48] = struct.pack(">i", 5)
    (tmp_path / "x.DAT").write_bytes(bytes(b))
    assert H.read_dat(tmp_path / "x.DAT")["problems"] == []


@pytest.mark.parametrize("tag, value, reason", [
    (0x82, struct.pack(">i", 2_100_000_000), "position 2100000000, 4430020 m is off the map"),
    (0x85, struct.pack(">hh", 1, 2500), "speed 250.0 m/s"),
    (0x87, struct.pack(">i", -30), "depth -3.0 m outside [0, 11000] m"),
    (0x87, struct.pack(">i", 200_000), "depth 20000.0 m outside [0, 11000] m"),
])
def test_a_record_whose_fields_no_recording_holds_is_dropped_and_listed(tmp_path, tag, value, reason):
    # found by fuzzing: a flipped byte in a record's easting or speed was read silently (the
    # records carry no checksum)
    recs = [_record(10 * k, 100 * k) for k in range(5)]
    if tag == 0x85:  # the builder writes no speed: add one after the magic
        recs[2] = H.MAGIC + bytes([tag]) + value + recs[2][4:]
    else:
        i = recs[2].index(bytes([tag]), 4)
        recs[2] = recs[2][:i + 1] + value + recs[2][i + 5:]
    (tmp_path / "B001.SON").write_bytes(b"".join(recs))
    beam = H.read_son(tmp_path / "B001.SON", sample_spacing_m=0.02)
    assert beam.record_number.tolist() == [0, 10, 30, 40]
    assert beam.skipped == [(len(recs[0]) * 2, f"implausible record: {reason} (dropped)")]
