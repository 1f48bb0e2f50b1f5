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
