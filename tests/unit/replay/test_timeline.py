import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from jaxfusion.replay.timeline import build_timeline


def _args(**kw):
    a = dict(dt=0.1, pose_time=[0.0, 0.05, 0.15, 0.25], pose=[[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]],
             us_time=[0.01, 0.02, 0.12, 0.26], us_pose=np.arange(12).reshape(4, 3), us_range=[1.0, 2.0, 3.0, 4.0],
             us_min_range=0.02, us_max_range=5.0, us_fov=0.6)
    a.update(kw)
    return a


def test_readings_land_in_their_bins_padded_with_ignored_beams():
    obs, info = build_timeline(**_args())
    assert info.n_steps == 3 and info.max_beams == 2
    r = np.asarray(obs.beams.range)
    np.testing.assert_array_equal(r[0], [1.0, 2.0])
    assert r[1, 0] == 3.0 and np.isnan(r[1, 1])
    assert r[2, 0] == 4.0
    np.testing.assert_array_equal(np.asarray(obs.beams.x)[1, :1], [6.0])
    # robot pose: last sample at or before each step's end (0.1, 0.2, 0.3)
    np.testing.assert_array_equal(np.asarray(obs.robot)[:, 0], [1.0, 2.0, 3.0])


def test_two_frames_in_one_bin_become_two_steps():
    pts = np.ones((3, 4, 3), np.float32)
    obs, info = build_timeline(**_args(), cam_time=[0.03, 0.04, 0.21], cam_points=pts * np.arange(1, 4)[:, None, None],
                               cam_mask=np.ones((3, 4), bool), cam_pose=np.zeros((3, 5)))
    assert info.n_steps == 4
    np.testing.assert_array_equal(np.asarray(obs.has_frame), [True, True, False, True])
    c = np.asarray(obs.cloud)
    assert c[0, 0, 0] == 1 and c[1, 0, 0] == 2 and c[3, 0, 0] == 3
    r = np.asarray(obs.beams.range)
    assert r[0, 0] == 1.0 and np.all(np.isnan(r[1]))  # readings go to the bin's first step


def test_timeline_says_how_many_readings_each_step_holds_apart_from_padding():
    _, info = build_timeline(**_args(us_range=[1.0, np.nan, 3.0, 4.0]), max_beams=5)
    np.testing.assert_array_equal(info.readings_per_step, [2, 1, 1])  # a NaN reading is a reading
    _, info = build_timeline(**_args(), cam_time=[0.03, 0.04], cam_points=np.ones((2, 1, 3)),
                             cam_mask=np.ones((2, 1), bool), cam_pose=np.zeros((2, 5)))
    np.testing.assert_array_equal(info.readings_per_step, [2, 0, 1, 1])  # the bin's second frame step


def test_points_beyond_max_points_are_counted():
    obs, info = build_timeline(**_args(), cam_time=[0.03], cam_points=np.ones((1, 6, 3)), cam_mask=np.ones((1, 6), bool),
                               cam_pose=np.zeros((1, 5)), max_points=4)
    assert obs.cloud.shape[1:] == (4, 3) and info.points_cut == 2


@pytest.mark.parametrize("kw, match", [
    (dict(dt=0.0), "dt must be > 0"),
    (dict(us_time=[0.01, 0.02, 0.01, 0.26]), "us_time goes backwards at index 2"),
    (dict(pose=[[0, 0, 0]]), r"pose must have shape \(4, 3\)"),
    (dict(max_beams=1), "max_beams=1 is too small: step 0"),
    (dict(us_fov=[0.6, 0.6]), r"us_fov must be a scalar or have shape \(4,\)"),
])
def test_build_timeline_rejects_bad_logs(kw, match):
    with pytest.raises(ValueError, match=match):
        build_timeline(**_args(**kw))


def test_frame_every_keeps_every_kth_frame_of_each_camera():
    from jaxfusion.replay.timeline import observations_from_simlog
    from jaxfusion.sim.scenarios import run_scenario

    log = run_scenario("scenario1", 0, duration=2.0)
    _, all_info = observations_from_simlog(log)
    _, half = observations_from_simlog(log, frame_every=2)
    per_cam = np.bincount(log.cam_camera)
    assert all_info.n_frames == len(log.cam_time)
    assert half.n_frames == int(sum((n + 1) // 2 for n in per_cam))  # frames 0, 2, 4, ... of each camera
    with pytest.raises(ValueError, match="every_k must be an int >= 1"):
        observations_from_simlog(log, frame_every=0)


@given(st.integers(1, 10**7))
def test_static_sizes_pad_at_most_an_eighth_and_keep_their_order(n):
    from jaxfusion.replay.driver import static_size

    m = static_size(n)
    assert m >= n and (m == 8 if n <= 8 else 8 * m <= 9 * n)
    assert static_size(m) == m and static_size(n + 1) >= m  # a size is its own bucket; monotone
