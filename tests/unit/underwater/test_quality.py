"""The echo-sounder quality step: the despiker and the flags, zero and depth-gate counts."""

import numpy as np
import pytest

from jaxfusion.underwater import quality as Q


def harbour(n=400, seed=0):
    """A harbour track 0.5-3.8 m deep (slow slopes, 2 cm noise)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n)
    return 2.15 + 1.6 * np.sin(2 * np.pi * 1.5 * s) + rng.normal(0, 0.02, n)


def test_a_step_in_the_true_depth_is_kept():
    d = np.r_[np.full(30, 2.0), np.full(30, 6.0)] + np.random.default_rng(1).normal(0, 0.02, 60)
    assert not Q.despike(d).any()
    ramp = np.linspace(1.0, 30.0, 100)  # a steep slope is not a spike either
    assert not Q.despike(ramp).any()


def test_isolated_spikes_are_removed_and_counted_exactly():
    d = harbour()
    at = np.array([5, 50, 51, 120, 250, 399, 0])  # incl. a pair and both ends
    d[at] = np.random.default_rng(2).uniform(26, 33, len(at))
    found = Q.despike(d)
    assert sorted(np.nonzero(found)[0].tolist()) == sorted(at.tolist())
    shallow = harbour()
    shallow[100] = 0.05  # a fish under the boat: a spike upward
    assert np.nonzero(Q.despike(shallow))[0].tolist() == [100]


def test_clean_soundings_counts_each_reason_once():
    d = harbour(200)
    d[[10, 20]] = 0.0            # no reading
    d[30] = np.nan               # no reading
    d[[40, 41]] = 30.0           # spikes
    d[60] = 500.0                # beyond the gate
    valid = np.ones(200, bool)
    valid[[70, 71, 72]] = False  # flagged no bottom: the depth there is never used
    d[71] = 0.0
    q = Q.clean_soundings(d, valid=valid)
    assert q.counts == {"read": 200, "no_bottom": 3, "zero": 3, "gated": 1, "despiked": 2, "used": 191}
    assert q.reason[71] == "no_bottom" and q.reason[60] == "gated" and q.reason[40] == "despiked"
    assert q.keep.sum() == 191 and np.all(np.isfinite(d[q.keep]))
    off = Q.clean_soundings(d, valid=valid, max_depth_m=None, despike_window=0)
    assert off.counts["used"] == 194 and off.counts["gated"] == off.counts["despiked"] == 0
    assert off.settings == {"despike_window": 0, "despike_k": 5.0, "max_depth_m": None}


def test_clean_track_is_left_alone():
    q = Q.clean_soundings(harbour(1000, seed=3))
    assert q.counts["used"] == 1000


@pytest.mark.parametrize("kw, match", [
    (dict(window=4), "window must be an odd integer >= 3, got 4"),
    (dict(window=1), "window must be an odd integer >= 3"),
    (dict(k=-1.0), "k must be a finite number >= 0"),
    (dict(floor_m=float("nan")), "floor_m must be"),
    (dict(rel=-0.1), "rel must be"),
])
def test_despike_errors_name_the_argument(kw, match):
    with pytest.raises(ValueError, match=match):
        Q.despike(np.ones(20), **kw)


def test_despike_and_clean_input_errors():
    with pytest.raises(ValueError, match="depth must be 1D"):
        Q.despike(np.ones((2, 3)))
    with pytest.raises(ValueError, match="depth must be finite"):
        Q.despike(np.array([1.0, np.nan, 1.0]))
    with pytest.raises(ValueError, match="depth must be 1D"):
        Q.clean_soundings(np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"valid must have depth's shape \(3,\)"):
        Q.clean_soundings(np.ones(3), valid=np.ones(2, bool))
    with pytest.raises(ValueError, match="max_depth_m must be a positive number or None, got 0"):
        Q.clean_soundings(np.ones(3), max_depth_m=0)
    assert Q.despike(np.zeros(0)).shape == (0,)
