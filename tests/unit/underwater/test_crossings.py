"""Crossing statistics by line, not by time gap: soundings of different lines pair wherever
they meet (a constant time field does not hide them), same-line revisits are reported apart,
and each statistic says how many pairs and distinct crossings it rests on."""

import itertools

import numpy as np
import pytest

from jaxfusion.core.grid import make_grid
from jaxfusion.underwater import pipeline as T


def result(x, y, depth, line, t=None):
    """A TerrainResult around the soundings with a flat 2 m grid terrain (the grid is not what
    these tests are about)."""
    x, y, depth = (np.asarray(v, np.float64) for v in (x, y, depth))
    g = make_grid((-50.0, -50.0, -10.0), 0.5, (20, 200, 200))
    return T.TerrainResult(grid=g, logodds=np.zeros((20, 200, 200), np.float32),
                           depth=np.full((200, 200), 2.0, np.float32), x=x, y=y, raw_depth=depth,
                           t=np.zeros(len(x)) if t is None else np.asarray(t, np.float64),
                           confidence=np.ones(len(x)), offset=np.zeros(2), epsg=32632, crs_wkt="", coverage_m2=0.0,
                           raw_coverage_m2=0.0, line=np.asarray(line, np.int64), sources=("a", "b", "c")[:max(line) + 1])


def brute(x, y, line, r):
    return [(i, j) for i, j in itertools.combinations(range(len(x)), 2)
            if line[i] != line[j] and np.hypot(x[i] - x[j], y[i] - y[j]) <= r]


def lines_crossing():
    """Line 0 west to east along y = 0, line 1 south to north along x = 5 (crossing at (5, 0)),
    line 2 west to east along y = 10 (crossing line 1 at (5, 10), never near line 0); 0.3 m
    spacing, depths 2.0, 2.1 and 2.2 m, every time stamp the same."""
    s = np.arange(-20.0, 20.0, 0.3)
    x = np.concatenate([s, np.full(len(s), 5.0), s])
    y = np.concatenate([np.zeros(len(s)), s + 0.05, np.full(len(s), 10.0)])
    line = np.repeat([0, 1, 2], len(s))
    depth = np.repeat([2.0, 2.1, 2.2], len(s))
    return x, y, depth, line


def test_two_lines_with_a_constant_time_pair_only_at_their_crossing():
    x, y, depth, line = lines_crossing()
    sel = line < 2
    r = result(x[sel], y[sel], depth[sel], line[sel])
    c = T.track_crossings(r, radius_m=1.0, min_dt_s=30.0)
    ref = brute(x[sel], y[sel], line[sel], 1.0)
    assert c.between_lines.n_pairs == len(ref) > 0 and c.between_lines.n_crossings == 1
    pairs = T._close_pairs(r.x, r.y, r.t, 1.0, 30.0, line=r.line)
    assert sorted(map(tuple, pairs.tolist())) == ref
    mid = (r.x[pairs[:, 0]] + r.x[pairs[:, 1]]) / 2, (r.y[pairs[:, 0]] + r.y[pairs[:, 1]]) / 2
    assert np.all(np.hypot(mid[0] - 5.0, mid[1]) < 1.0)  # only at the crossing
    assert c.between_lines.raw_median_abs_m == pytest.approx(0.1)
    assert c.between_lines.grid_median_abs_m == pytest.approx(0.05)  # 2.0 and 2.1 against the 2 m grid
    assert c.revisits.n_pairs == 0 and c.n_pairs == len(ref)  # constant time: no revisit is ever 30 s apart
    # the old test, by time gap alone, finds nothing in such files
    assert len(T._close_pairs(r.x, r.y, r.t, 1.0, 30.0)) == 0


def test_three_lines_two_crossings_counted_as_constructed():
    x, y, depth, line = lines_crossing()
    c = T.track_crossings(result(x, y, depth, line), radius_m=1.0)
    assert c.between_lines.n_pairs == len(brute(x, y, line, 1.0))
    assert c.between_lines.n_crossings == 2  # (0, 1) at (5, 0) and (1, 2) at (5, 10); 0 and 2 never meet
    assert c.n_crossings == 2


def test_same_line_revisits_are_reported_apart_after_min_dt():
    # one line out and back along y = 0 (1 s per sounding, 0.5 m apart), the way back 0.2 m north
    # and 0.3 m deeper; a second line crossing it at x = 10
    s = np.arange(0.0, 20.0, 0.5)
    x = np.concatenate([s, s[::-1], np.full(20, 10.0)])
    y = np.concatenate([np.zeros(len(s)), np.full(len(s), 0.2), np.linspace(-5, 5, 20)])
    depth = np.concatenate([np.full(len(s), 3.0), np.full(len(s), 3.3), np.full(20, 3.0)])
    t = 1.7e9 + np.concatenate([np.arange(2 * len(s)), 500 + np.arange(20)])
    line = np.repeat([0, 1], [2 * len(s), 20])
    r = result(x, y, depth, line, t)
    c = T.track_crossings(r, radius_m=0.3, min_dt_s=10.0)
    rev = [(i, j) for i, j in itertools.combinations(range(len(x)), 2) if line[i] == line[j]
           and abs(t[i] - t[j]) >= 10 and np.hypot(x[i] - x[j], y[i] - y[j]) <= 0.3]
    assert c.revisits.n_pairs == len(rev) and c.revisits.n_crossings == 1  # one long run along the track
    assert c.revisits.raw_median_abs_m == pytest.approx(0.3)
    assert c.between_lines.n_pairs == len(brute(x, y, line, 0.3)) > 0
    assert c.n_pairs == c.revisits.n_pairs + c.between_lines.n_pairs
    assert T.track_crossings(r, radius_m=0.3, min_dt_s=10.0, revisits=False).revisits.n_pairs == 0


def test_a_pair_search_that_hits_its_limit_says_so():
    x, y, depth, line = lines_crossing()
    c = T.track_crossings(result(x, y, depth, line), radius_m=1.0, max_pairs=3)
    assert c.between_lines.n_pairs == 3 and c.between_lines.truncated


def test_no_pairs_give_nan_statistics():
    c = T.track_crossings(result([0.0, 30.0], [0.0, 0.0], [1.0, 1.0], [0, 1]))
    assert c.n_pairs == 0 and c.n_crossings == 0 and np.isnan(c.raw_median_abs_m)


@pytest.mark.parametrize("kw, match", [({"radius_m": 0.0}, "radius_m must be a finite number > 0"),
                                       ({"min_dt_s": -1.0}, "min_dt_s must be a finite number >= 0"),
                                       ({"max_pairs": 0}, "max_pairs must be a positive integer")])
def test_bad_settings_name_themselves(kw, match):
    with pytest.raises(ValueError, match=match):
        T.track_crossings(result([0.0], [0.0], [1.0], [0]), **kw)


def test_a_line_of_another_length_than_the_soundings_is_refused():
    with pytest.raises(ValueError, match=r"line must have x's shape \(2,\)"):
        result([0.0, 1.0], [0.0, 0.0], [1.0, 1.0], [0])
