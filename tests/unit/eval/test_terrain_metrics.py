"""Lee et al.'s Table 4 metrics: per-column depth spread and coverage of a point set."""

import numpy as np
import pytest

from jaxfusion.eval import terrain as E
from jaxfusion.underwater.terrain import occupied_points


def test_depth_std_and_coverage_of_a_hand_made_grid(column_grid):
    g, L = column_grid
    pts = occupied_points(g, L, threshold=0.5)
    st_ = E.depth_std_and_coverage(pts, column_m=0.5)
    assert st_.n_columns == 2 and st_.n_std_columns == 1
    assert st_.std_mean_m == pytest.approx(0.25) and st_.coverage_m2 == pytest.approx(0.5)


@pytest.mark.parametrize("points, column_m, match", [
    (np.zeros((3, 2)), 1.0, "points must have shape"),
    (np.zeros((3, 3)), 0.0, "column_m"),
])
def test_depth_std_and_coverage_errors_name_the_argument(points, column_m, match):
    with pytest.raises(ValueError, match=match):
        E.depth_std_and_coverage(points, column_m=column_m)


def test_tvu_follows_iho_s44_sixth_edition():
    from jaxfusion.eval.terrain import tvu

    assert tvu(0.0, "special") == pytest.approx(0.25)
    assert tvu(10.0, "1a") == pytest.approx(np.sqrt(0.5**2 + (0.013 * 10) ** 2))
    assert tvu(40.0, "2") == pytest.approx(np.sqrt(1.0 + (0.023 * 40) ** 2))
    with pytest.raises(ValueError, match=r"order must be one of .*got '3'"):
        tvu(1.0, "3")


def test_judge_depth_grid_counts_columns_within_each_orders_tvu():
    from jaxfusion.eval.terrain import judge_depth_grid

    true = np.full((2, 3), 10.0)
    # errors: 0, +0.2, -0.4, +0.6, +1.5, unmapped
    grid = np.array([[10.0, 10.2, 9.6], [10.6, 11.5, np.nan]])
    j = judge_depth_grid(grid, true, cell_m=0.5)
    assert j.n_columns == 5 and j.mapped_m2 == pytest.approx(1.25)
    assert j.bias_m == pytest.approx(np.mean([0, 0.2, -0.4, 0.6, 1.5]))
    assert j.max_abs_m == pytest.approx(1.5)
    # TVU at 10 m: special 0.261, 1a 0.516, 2 1.026
    assert j.orders["special"]["compliant_m2"] == pytest.approx(0.5)  # 0 and 0.2
    assert j.orders["1a"]["compliant_m2"] == pytest.approx(0.75) and j.orders["1a"]["fraction"] == pytest.approx(0.6)
    assert j.orders["2"]["non_compliant_m2"] == pytest.approx(0.25) and not j.orders["2"]["meets_order"]


def test_judge_depth_grid_rejects_grids_of_different_shapes():
    from jaxfusion.eval.terrain import judge_depth_grid

    with pytest.raises(ValueError, match="true_depth must have shape"):
        judge_depth_grid(np.zeros((2, 2)), np.zeros((2, 3)), cell_m=1.0)
