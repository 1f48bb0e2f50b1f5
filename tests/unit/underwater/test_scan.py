"""The mechanically scanned pencil beam: scan angles and beam poses, raw points, ``p_confidence``."""

import math

import numpy as np
import pytest

from jaxfusion.underwater import scan as S


def test_scan_helper_steps_and_points_the_beam_across_track():
    scan = S.MechanicalScan()
    ang, t = S.scan_angles(scan, 60)
    np.testing.assert_allclose(np.diff(t), 2.4 * 0.013)
    steps = np.abs(np.degrees(np.diff(ang)))
    np.testing.assert_allclose(steps, 2.4, atol=1e-9)
    assert math.isclose(np.degrees(ang.min()), -30.0) and np.degrees(ang.max()) <= 30.0
    bx, by, bz, yaw, pitch = S.scan_beam_poses([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, math.radians(30)])
    ax = S.beam_axis(yaw, pitch)
    np.testing.assert_allclose(ax[0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(ax[1], [0, -0.5, -math.sqrt(3) / 2], atol=1e-12)  # heading +x: starboard is -y
    assert np.all(bz == -0.2)


def test_raw_point_lies_at_the_range_along_the_beam_axis():
    raw = S.raw_points([0.0], [0.0], [0.0], [0.0], [-math.pi / 2], [2.0])
    np.testing.assert_allclose(raw, [[0.0, 0.0, -2.0]], atol=1e-12)


def test_ping_confidence_is_low_for_a_weak_echo():
    rs = np.arange(200) * 0.05
    prof = np.stack([np.exp(-0.5 * ((rs - 5.0) / 0.06) ** 2), 0.1 * np.exp(-0.5 * ((rs - 5.0) / 0.06) ** 2)])
    p = math.sqrt(2 * math.pi) * 0.06 / 0.05
    c = np.asarray(S.ping_confidence(prof, [5.0, 5.0], spacing_m=0.05, bottom=1.0, source_level=p))
    assert c[0] > 0.9 and c[1] < 0.2


def test_scan_angles_rejects_a_negative_count():
    with pytest.raises(ValueError, match="n_pings"):
        S.scan_angles(S.MechanicalScan(), -1)


@pytest.mark.parametrize("kw, match", [
    (dict(half_sector_deg=90.0), "half_sector_deg"),
    (dict(min_range_m=20.0), "min_range_m"),
    (dict(step_deg=0.0), "step_deg"),
    (dict(mount_depth_m=-1.0), "mount_depth_m"),
])
def test_mechanical_scan_rejects_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        S.MechanicalScan(**kw)
