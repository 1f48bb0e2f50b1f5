"""Tests of the PNG map figures (jaxfusion.viz.png)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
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


# ------------------------------------------------------------------------------ cone_polygon


@settings(max_examples=20)
@given(x=st.floats(-5, 5), y=st.floats(-5, 5), yaw=st.floats(-math.pi, math.pi), fov=st.floats(0.05, 3.0),
       r=st.floats(0.05, 10.0), n=st.integers(1, 24))
def test_cone_polygon_is_a_closed_fan_from_the_apex(x, y, yaw, fov, r, n):
    c = viz.cone_polygon(x, y, yaw, fov, r, n)
    assert c.shape == (n + 3, 2) and c.dtype == np.float64
    np.testing.assert_array_equal(c[0], [x, y])
    np.testing.assert_array_equal(c[-1], [x, y])
    arc = c[1:-1] - [x, y]
    np.testing.assert_allclose(np.hypot(arc[:, 0], arc[:, 1]), r, rtol=1e-12)
    ang = np.unwrap(np.arctan2(arc[:, 1], arc[:, 0]) - yaw)
    ang -= 2 * np.pi * np.round(ang[n // 2] / (2 * np.pi))
    np.testing.assert_allclose(ang, np.linspace(-fov / 2, fov / 2, n + 1), atol=1e-9)


# ------------------------------------------------------------------------------ render_map

# cells of 0.1 m from (0.1, 0.1): no whole metre inside the map, so no grid line covers a cell
GRID = jf.make_grid((0.1, 0.1), 0.1, (4, 5))


def _cell_rgb(img, iy, ix, scale):
    """The colour at the middle of cell ``(iy, ix)`` of a north-up figure."""
    v = _viz.HEADER_PX + (GRID.shape[0] - 1 - iy) * scale + scale // 2
    return tuple(int(c) for c in np.asarray(img)[v, ix * scale + scale // 2])


@pytest.mark.parametrize("scale", [1, 2, 5])
def test_figure_size_is_the_map_in_pixels_plus_the_header(scale):
    assert _viz.figure_size(GRID, scale) == (5 * scale, 4 * scale + _viz.HEADER_PX)
    assert viz.render_map(GRID, np.zeros((4, 5), bool), scale=scale).size == _viz.figure_size(GRID, scale)


def test_render_map_colours_each_layer():
    occ = np.zeros((4, 5), bool)
    known = np.ones((4, 5), bool)
    truth = np.zeros((4, 5), bool)
    occ[0, 0] = True  # occupied, no truth
    occ[1, 1] = truth[1, 1] = True  # occupied on truth
    truth[2, 2] = True  # truth only
    known[3, 4] = False  # unknown
    img = viz.render_map(GRID, occ, known=known, truth=truth, scale=4)
    assert img.mode == "RGB"
    C = _viz.COLOURS
    assert _cell_rgb(img, 0, 0, 4) == C["occupied"]
    assert _cell_rgb(img, 1, 1, 4) == C["hit"]
    assert _cell_rgb(img, 2, 2, 4) == C["truth"]
    assert _cell_rgb(img, 3, 4, 4) == C["unknown"]
    assert _cell_rgb(img, 3, 0, 4) == C["free"]


def test_render_map_defaults_to_every_cell_known_and_no_truth():
    img = viz.render_map(GRID, np.zeros((4, 5), bool), legend=False, scale=2)
    body = np.asarray(img)[_viz.HEADER_PX:]
    assert np.all(body == _viz.COLOURS["free"])
    assert np.all(np.asarray(img)[:_viz.HEADER_PX, -1] == _viz.COLOURS["header"])


def test_render_map_draws_a_line_at_every_whole_metre():
    grid = jf.make_grid((-0.5, 0.2), 0.25, (2, 4))  # x in [-0.5, 0.5]: one line, at x = 0; y in [0.2, 0.7]: none
    img = np.asarray(viz.render_map(grid, np.zeros((2, 4), bool), legend=False, scale=4))
    body = img[_viz.HEADER_PX:]
    assert not np.any(np.all(body == _viz.COLOURS["grid"], axis=(1, 2)))  # no horizontal line
    cols = np.nonzero(np.all(body == _viz.COLOURS["grid"], axis=(0, 2)))[0]
    np.testing.assert_array_equal(cols, [8])  # x = 0 is pixel column 0.5 m / 0.25 m * 4


def test_render_map_draws_the_path_and_the_cones():
    occ = np.zeros((4, 5), bool)
    path = np.array([[0.15, 0.15, 0.0], [0.45, 0.25, 0.0], [0.55, 0.45, 1.0]])
    cone = viz.cone_polygon(0.2, 0.3, 0.0, 0.6, 0.25)
    img = np.asarray(viz.render_map(GRID, occ, trajectory=path, cones=[cone], scale=8))
    body = img[_viz.HEADER_PX:]
    assert np.any(np.all(body == _viz.COLOURS["path"], axis=-1))
    assert np.any(np.all(body == _viz.COLOURS["cone"], axis=-1))
    plain = np.asarray(viz.render_map(GRID, occ, scale=8))[_viz.HEADER_PX:]
    assert not np.any(np.all(plain == _viz.COLOURS["path"], axis=-1))
    assert not np.any(np.all(plain == _viz.COLOURS["cone"], axis=-1))


def test_render_map_accepts_a_one_point_path_with_or_without_yaw():
    occ = np.zeros((4, 5), bool)
    with_yaw = np.asarray(viz.render_map(GRID, occ, trajectory=[[0.3, 0.3, 0.5]], scale=8))
    without = np.asarray(viz.render_map(GRID, occ, trajectory=[[0.3, 0.3]], scale=8))
    assert np.any(np.all(with_yaw == _viz.COLOURS["path"], axis=-1))  # the final pose's arrow
    assert not np.any(np.all(without[_viz.HEADER_PX:] == _viz.COLOURS["path"], axis=-1))  # no segment, no yaw


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(truth=np.zeros((4, 5), np.int64)), TypeError, "truth must be a bool array, got dtype int64"),
    (dict(truth=np.zeros((4, 4), bool)), ValueError, r"truth must have shape \(4, 5\), got \(4, 4\)"),
    (dict(known=np.ones((4, 5), np.float32)), TypeError, "known must be a bool array, got dtype float32"),
    (dict(scale=1.5), ValueError, r"scale must be an int >= 1, got 1.5"),
    (dict(scale=True), ValueError, r"scale must be an int >= 1, got True"),
    (dict(scale=-2), ValueError, r"scale must be an int >= 1, got -2"),
    (dict(trajectory=np.zeros((3, 4))), ValueError,
     r"trajectory must be \(P, 2\) or \(P, 3\) with P >= 1, got shape \(3, 4\)"),
    (dict(trajectory=np.zeros((0, 2))), ValueError, r"trajectory must be .* got shape \(0, 2\)"),
    (dict(trajectory=np.zeros(3)), ValueError, r"trajectory must be .* got shape \(3,\)"),
    (dict(cones=[np.zeros((4, 3))]), ValueError, r"each cone must be a \(K, 2\) polyline, got shape \(4, 3\)"),
    (dict(cones=[np.zeros(6)]), ValueError, r"each cone must be a \(K, 2\) polyline, got shape \(6,\)"),
])
def test_render_map_rejects_bad_arguments_naming_them(kwargs, error, match):
    with pytest.raises(error, match=match):
        viz.render_map(GRID, np.zeros((4, 5), bool), **kwargs)


def test_render_map_rejects_a_3d_grid():
    grid = jf.make_grid((0.0, 0.0, 0.0), 0.1, (2, 3, 4))
    with pytest.raises(ValueError, match="grid must be a 2D Grid"):
        viz.render_map(grid, np.zeros((3, 4), bool))
    with pytest.raises(ValueError, match="grid must be a 2D Grid"):
        viz.render_map((3, 4), np.zeros((3, 4), bool))


# ------------------------------------------------------------------------------ files


def test_write_map_png_writes_the_rendered_figure_atomically(tmp_path):
    occ = np.zeros((4, 5), bool)
    occ[1, 2] = True
    path = viz.write_map_png(tmp_path / "m.png", GRID, occ, title="t", scale=3)
    assert path == str(tmp_path / "m.png") and sorted(p.name for p in tmp_path.iterdir()) == ["m.png"]
    with Image.open(path) as img:
        assert img.format == "PNG"
        np.testing.assert_array_equal(np.asarray(img.convert("RGB")),
                                      np.asarray(viz.render_map(GRID, occ, title="t", scale=3)))


def test_save_png_replaces_an_existing_file(tmp_path):
    path = tmp_path / "m.png"
    path.write_bytes(b"old")
    viz.save_png(viz.render_map(GRID, np.zeros((4, 5), bool)), path)
    with Image.open(path) as img:
        assert img.format == "PNG" and img.size == _viz.figure_size(GRID)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.png"]


@pytest.mark.parametrize("cells", [5, 214, 1300])
def test_default_figure_is_at_least_1200_px_wide_at_two_px_per_cell_or_more(cells):
    grid = jf.make_grid((0.0, 0.0), 0.03, (4, cells))
    w, h = _viz.figure_size(grid)
    assert w >= _viz.MIN_WIDTH_PX and _viz.default_scale(grid) >= 2
    assert _viz.default_scale(grid) == 2 or (_viz.default_scale(grid) - 1) * cells < _viz.MIN_WIDTH_PX  # the least


def test_a_wide_enough_figure_has_a_1_m_scale_bar_of_1_m():
    grid = jf.make_grid((0.0, 0.0), 0.05, (40, 60))  # 3 x 2 m
    img = np.asarray(viz.render_map(grid, np.zeros((40, 60), bool), legend=False))
    scale = _viz.default_scale(grid)
    black = np.all(img[_viz.HEADER_PX:] == _viz.COLOURS["text"], axis=-1)
    rows = np.nonzero(black.sum(axis=1) > 0)[0]
    counts = np.bincount([int(black[r].sum()) for r in rows])
    bar = int(np.argmax(counts)) - 2  # the bar's rows: the bar and the two sides of its box
    assert abs(bar - 1.0 / 0.05 * scale) <= 1  # the bar is 1 m long
