"""Soundings reduced to a datum: depth + draft - tide(t), linear in the table, nothing
extrapolated; NMEA times of day put on the tide table's day."""

import numpy as np
import pytest

from jaxfusion.io.tide import TideTable
from jaxfusion.underwater import datum as DT

T0 = 1_714_543_200.0  # 2024-05-01T06:00:00Z


def table(t_rel, h, path="tide.csv"):
    return TideTable(path=path, time_s=T0 + np.asarray(t_rel, float), height_m=np.asarray(h, float), n_lines=len(h),
                     skipped=[], header=None)


def test_reduction_matches_a_numpy_reference_and_refuses_outside_the_span():
    tide = table([0, 3600, 7200], [1.0, 2.5, 1.0])
    t = T0 + np.array([-1.0, 0.0, 1800.0, 3600.0, 5400.0, 7200.0, 7201.0])
    d = np.full(7, 4.0)
    r = DT.reduce_to_datum(d, t, draft_m=0.4, tide=tide)
    ref = 4.0 + 0.4 - np.interp(t[1:-1], tide.time_s, tide.height_m)
    np.testing.assert_allclose(r.depth[1:-1], ref)
    assert r.inside.tolist() == [False, True, True, True, True, True, False]
    assert r.n_outside == 2 and np.isnan(r.depth[[0, -1]]).all()  # never extrapolated
    assert r.settings["tide_points"] == 3 and r.settings["tide_span"] == "2024-05-01T06:00:00Z to 2024-05-01T08:00:00Z"
    assert DT.describe(r.settings) == ("reduced to datum: draft 0.4 m, tide tide.csv (3 points, "
                                       "2024-05-01T06:00:00Z to 2024-05-01T08:00:00Z)")


def test_the_tide_offset_shifts_the_tables_clock():
    tide = table([0, 3600], [0.0, 1.0])
    r = DT.reduce_to_datum(np.array([5.0]), np.array([T0 + 3600.0]), tide=tide, tide_offset_s=1800.0)
    np.testing.assert_allclose(r.depth, [5.0 - 0.5])
    assert "clock shifted +1800 s" in DT.describe(r.settings)


def test_draft_alone_and_nothing_at_all():
    r = DT.reduce_to_datum(np.array([1.0, 2.0]), draft_m=0.5)
    np.testing.assert_allclose(r.depth, [1.5, 2.5])
    assert DT.describe(r.settings) == "depths below the waterline: draft 0.5 m added (no tide table)"
    r = DT.reduce_to_datum(np.array([1.0]))
    assert DT.describe(r.settings) == "depths below the transducer (no draft, no tide table)"


def test_bad_arguments_name_themselves():
    tide = table([0, 60], [0.0, 1.0])
    with pytest.raises(ValueError, match="draft_m must be a finite number >= 0, got -0.1"):
        DT.reduce_to_datum(np.ones(2), draft_m=-0.1)
    with pytest.raises(ValueError, match="tide_offset_s must be finite"):
        DT.reduce_to_datum(np.ones(2), tide_offset_s=float("nan"))
    with pytest.raises(ValueError, match="t must be given with a tide table"):
        DT.reduce_to_datum(np.ones(2), tide=tide)
    with pytest.raises(ValueError, match=r"t must have depth's shape \(2,\)"):
        DT.reduce_to_datum(np.ones(2), np.ones(3), tide=tide)
    with pytest.raises(ValueError, match="depth must be 1D"):
        DT.reduce_to_datum(np.ones((2, 2)))


def test_times_of_day_go_on_the_one_day_of_the_table_and_pass_midnight():
    tide = table([-7 * 3600, 12 * 3600], [0.0, 1.0])  # 2024-04-30T23:00Z to 2024-05-01T18:00Z
    tod = np.array([23.5 * 3600, 86399.0, 10.0, 3600.0])  # 23:30 on, past midnight
    t, day = DT.time_of_day_to_unix(tod, tide)
    assert day == "2024-04-30"
    np.testing.assert_allclose(np.diff(t), [86399 - 23.5 * 3600, 11.0, 3590.0])
    assert t[0] == pytest.approx(T0 - 6.5 * 3600)


def test_times_of_day_that_fit_no_day_or_several_are_refused():
    tide = table([0, 3600], [0.0, 1.0])
    with pytest.raises(ValueError, match=r"path a.nmea holds UTC times of day only \(12:00:00 to 12:00:10\) and no day"):
        DT.time_of_day_to_unix(np.array([43200.0, 43210.0]), tide, what="path a.nmea")
    week = table([0, 7 * 86400], [0.0, 1.0])
    with pytest.raises(ValueError, match="spans 7 days that could hold them.*cut the table to the survey's day"):
        DT.time_of_day_to_unix(np.array([43200.0]), week)
    with pytest.raises(ValueError, match="holds no time of day"):
        DT.time_of_day_to_unix(np.array([np.nan]), week)
