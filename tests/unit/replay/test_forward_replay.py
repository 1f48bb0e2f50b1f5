"""The forward-model map of a logged run (:mod:`jaxfusion.replay.forward`): the readings it
gathers from a log, the padding that keeps shapes stable, and the mapper argument's checks."""

import dataclasses

import numpy as np
import pytest

from jaxfusion import cli
from jaxfusion.codes import IGNORED
from jaxfusion.core.beams import classify_readings, make_beams
from jaxfusion.io.log import LogWriter
from jaxfusion.replay import FileLogSource
from jaxfusion.replay.forward import MAPPERS, check_mapper, log_readings, pad_readings


def _seven(path):
    # 7 readings of one sensor mounted 0.1 m ahead of a robot that drives 0.1 m along +x in 0.5 s
    t = [0.01, 0.02, 0.03, 0.15, 0.25, 0.26, 0.45]
    r = [1.0, 1.2, np.nan, np.inf, -np.inf, 5.0, 2.0]
    with LogWriter(path) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges(t, "us0", r, min_range=0.05, max_range=4.0, fov=0.5)
        w.write_poses([0.0, 0.5], [0.0, 0.1], [0.0, 0.0], 0.0)
    return t, r


def test_log_readings_are_every_reading_of_the_log_in_order_without_padding(tmp_path):
    t, r = _seven(tmp_path / "seven.jflog")
    # chunks of 0.2 s: the readings span three chunks, each padded to the source's beams per step
    src = FileLogSource(tmp_path / "seven.jflog", dt=0.1, chunk_s=0.2)
    b = log_readings(src)
    np.testing.assert_array_equal(b.range, np.asarray(r, np.float32))
    np.testing.assert_allclose(b.fov, 0.5)
    np.testing.assert_allclose(b.max_range, 4.0)
    # in the map frame, at the time of each reading: the mount 0.1 m ahead of the robot's pose
    np.testing.assert_allclose(b.x, 0.1 + 0.2 * np.asarray(t), atol=1e-6)
    np.testing.assert_allclose(b.y, 0.0, atol=1e-6)


def test_padding_beams_are_ignored_readings_and_keep_the_sensor_interval():
    b = make_beams([0.0, 1.0], [0.0, 0.0], [0.0, 0.5], [1.0, 2.0], min_range=0.1, max_range=3.0, fov=0.3)
    p = pad_readings(b, bucket=8)
    assert p.x.shape == (8,)
    np.testing.assert_array_equal(p.range[:2], b.range)
    kind, _ = classify_readings(p.range, p.min_range, p.max_range)
    assert list(np.asarray(kind[2:])) == [IGNORED] * 6
    np.testing.assert_allclose(p.max_range, 3.0)
    # a batch already a multiple of the bucket is unchanged in size
    assert pad_readings(b, bucket=2).x.shape == (2,)


@pytest.mark.parametrize("bucket", [0, -3, 2.5, True])
def test_pad_readings_refuses_a_bucket_that_is_not_a_positive_int(bucket):
    b = make_beams([0.0], [0.0], [0.0], [1.0], min_range=0.1, max_range=3.0, fov=0.3)
    with pytest.raises(ValueError, match="bucket must be an int >= 1"):
        pad_readings(b, bucket=bucket)


def test_check_mapper_names_the_choices_and_refuses_forward_in_the_rolling_window():
    check_mapper("inverse", rolling=True)
    check_mapper("forward")
    with pytest.raises(ValueError, match=r"mapper must be one of \('inverse', 'forward'\), got 'thrun'"):
        check_mapper("thrun")
    with pytest.raises(ValueError, match="cannot map in the rolling window"):
        check_mapper("forward", rolling=True)


def test_the_cli_offers_the_librarys_mappers():
    assert cli.MAPPERS == MAPPERS


def test_a_log_without_ultrasound_readings_is_bad_input_for_the_forward_mapper(tmp_path):
    from jaxfusion.io.log import LogError
    from jaxfusion.replay.forward import forward_map_of_log

    _seven(tmp_path / "seven.jflog")
    src = FileLogSource(tmp_path / "seven.jflog", dt=0.1, chunk_s=0.2)
    src.chunk_steps = lambda i, steps, mb, mp, f=src.chunk_steps: dataclasses.replace(
        f(i, steps, mb, mp), readings=np.zeros(steps, np.int32))  # every beam of every step is padding
    grid = src.fixed_grid(0.03, 1.0)
    with pytest.raises(LogError, match="seven.jflog: the log has no ultrasound reading"):
        forward_map_of_log(src, grid, np.full(grid.shape, 0.5, np.float32))


def test_resume_redoes_a_forward_map_finished_under_another_fallback_rule(monkeypatch):
    import jaxfusion as jf
    from jaxfusion.indoor import defaults as D
    from jaxfusion.replay.jobs import resume_key

    p = jf.fusion_params()
    args = ("log", 0.1, 30.0, False, 1, p)
    inverse, forward = resume_key(*args, "inverse"), resume_key(*args, "forward")
    assert resume_key(*args, "forward") == forward and forward != inverse
    monkeypatch.setattr(D, "FORWARD_FALLBACK_FUSED", "inverse")  # the rule before the band became the default
    assert resume_key(*args, "forward") != forward
    assert resume_key(*args, "inverse") == inverse  # the pipeline's own map does not depend on it
    assert resume_key("log", 0.2, 30.0, False, 1, p, "inverse") != inverse
