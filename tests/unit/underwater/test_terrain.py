"""Terrain and occupied points from a 3D grid."""

import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.underwater import terrain as T


def test_terrain_and_occupied_points_on_a_hand_made_grid(column_grid):
    g, L = column_grid
    top, obs = T.terrain_from_grid(g, L, threshold=0.5)
    assert top[0, 0] == pytest.approx(-0.25) and top[1, 1] == pytest.approx(-0.75)
    assert np.isnan(top[0, 1]) and obs.sum() == 2
    hi, _ = T.terrain_from_grid(g, L, threshold=0.7)
    assert np.isnan(hi[1, 1])
    w, _ = T.terrain_from_grid(g, L, method="weighted")
    assert -0.75 < w[0, 0] < -0.25
    pts = T.occupied_points(g, L, threshold=0.5)
    assert len(pts) == 3


@pytest.mark.parametrize("args, kw, match", [
    ("2d", {}, "grid must be 3D"),
    ("3d", dict(method="mean"), "method"),
    ("3d", dict(threshold=1.0), "threshold"),
])
def test_terrain_errors_name_the_argument(args, kw, match):
    if args == "2d":
        g, L = jf.make_grid((0.0, 0.0), 0.5, (2, 2)), np.zeros((2, 2))
    else:
        g, L = jf.make_grid((0.0, 0.0, 0.0), 0.5, (2, 2, 2)), np.zeros((2, 2, 2))
    with pytest.raises(ValueError, match=match):
        T.terrain_from_grid(g, L, **kw)
