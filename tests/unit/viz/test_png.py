"""Tests of the PNG map figures (jaxfusion.viz.png)."""

import numpy as np
import pytest
from PIL import Image

import jaxfusion as jf
from jaxfusion import viz
from jaxfusion.viz import png as _viz


def test_render_map_rejects_bad_masks():
    grid = jf.make_grid((0.0, 0.0), 0.1, (4, 5))
    with pytest.raises(TypeError, match="occupied must be a bool array"):
        viz.render_map(grid, np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="known must have shape"):
        viz.render_map(grid, np.zeros((4, 5), bool), known=np.zeros((5, 4), bool))
    with pytest.raises(ValueError, match="scale must be"):
        viz.render_map(grid, np.zeros((4, 5), bool), scale=0)


def test_render_map_is_north_up(tmp_path):
    grid = jf.make_grid((0.0, 0.0), 0.5, (4, 6))
    occ = np.zeros((4, 6), bool)
    occ[3, 0] = True  # the top-left cell (largest y)
    img = viz.render_map(grid, occ, legend=False, scale=3)
    assert img.size == _viz.figure_size(grid, 3)
    px = np.asarray(img)[_viz.HEADER_PX + 1, 1]
    assert tuple(px) == _viz.COLOURS["occupied"]
    path = viz.save_png(img, tmp_path / "sub" / "m.png")
    with Image.open(path) as back:
        assert back.size == img.size
