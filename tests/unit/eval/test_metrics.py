"""Tests of the map metrics (jaxfusion.eval.metrics) on hand-made maps with known answers."""

import numpy as np
import pytest

from jaxfusion.core.grid import make_grid
from jaxfusion.eval import metrics as M
from jaxfusion.sim import indoor as I

RES = 0.1
GRID = make_grid((0.0, 0.0), RES, (40, 50))  # 5 x 4 m, H=40 rows (y), W=50 columns (x)


def _world():
    """A 0.99 m pane along y at x = 2.05 (column 20, rows 10-19), a wall along x at y = 3.05
    (row 30, columns 5-44) and a 0.4 x 0.4 m box (columns 35-39, rows 10-14); no vertex on a
    cell boundary."""
    return I.make_world([I.pane("pane", (2.05, 1.005), (2.05, 1.995)),
                         I.wall("wall", [(0.505, 3.05), (4.495, 3.05)]),
                         I.box("box", (3.72, 1.22), (0.4, 0.4))])


def test_rasterise_outline_marks_the_cells_a_segment_crosses():
    m = M.rasterise_outline(GRID, [(2.05, 1.005), (2.05, 1.995)])
    assert m.sum() == 10 and np.all(m[10:20, 20]) and m.shape == (40, 50)
    diag = M.rasterise_outline(GRID, [(0.05, 0.05), (0.95, 0.95)])
    assert np.all(np.diag(diag)[:10]) and diag.sum() >= 10
    out = M.rasterise_outline(GRID, [(-1.0, 0.05), (0.25, 0.05)])  # clipped at the grid edge
    assert out.sum() == 3 and np.all(out[0, :3])


def test_rasterise_filled_box_and_its_outline():
    gt = M.ground_truth(_world(), GRID)
    box, outline = gt.mask("box"), gt.outlines[gt.index("box")]
    assert box[10:15, 35:40].all() and box.sum() == 25
    assert outline.sum() == 16 and not outline[11:14, 36:39].any()  # the ring, not the inside
    np.testing.assert_array_equal(gt.outlines[gt.index("pane")], gt.mask("pane"))


def test_dilate_matches_a_brute_force_chebyshev_distance():
    rng = np.random.default_rng(0)
    m = rng.random((17, 23)) < 0.05
    iy, ix = np.nonzero(m)
    yy, xx = np.mgrid[:17, :23]
    for k in (0, 1, 2):
        d = np.min(np.maximum(np.abs(yy[..., None] - iy), np.abs(xx[..., None] - ix)), axis=-1)
        np.testing.assert_array_equal(M.dilate(m, k), d <= k)


def test_detection_counts_object_cells_with_an_occupied_cell_within_one_cell():
    gt = M.ground_truth(_world(), GRID)
    occ = np.zeros(GRID.shape, bool)
    occ[10:16, 21] = True  # one column off, alongside 6 of the pane's 10 cells (rows 9-16 near)
    det = M.detection(occ, gt)
    assert det["pane"] == pytest.approx(0.7)  # rows 10-16 are within one cell of rows 10-15
    assert det["wall"] == 0.0 and det["box"] == 0.0
    occ2 = np.zeros(GRID.shape, bool)
    occ2[10:20, 22] = True  # two columns off: not detected
    assert M.detection(occ2, gt)["pane"] == 0.0
    assert M.detection(gt.any, gt) == {"pane": 1.0, "wall": 1.0, "box": 1.0}


def test_detection_within_a_mask_counts_only_the_cells_inside_it():
    gt = M.ground_truth(_world(), GRID)
    occ = np.zeros(GRID.shape, bool)
    occ[30, 5:15] = True  # the wall's first 10 of 40 cells
    within = np.zeros(GRID.shape, bool)
    within[:, :15] = True
    det = M.detection(occ, gt, within=within)
    assert M.detection(occ, gt)["wall"] == pytest.approx(11 / 40)
    assert det["wall"] == 1.0 and np.isnan(det["box"])  # no box cell inside: NaN


def test_false_positives_are_occupied_observed_cells_more_than_two_cells_from_objects():
    gt = M.ground_truth(_world(), GRID)
    occ = np.zeros(GRID.shape, bool)
    obs = np.zeros(GRID.shape, bool)
    obs[:, :25] = True  # 1000 observed cells
    occ[15, 22] = True  # two cells from the pane: not a false positive
    occ[15, 23] = True  # three cells: a false positive
    occ[2, 2] = True  # far from everything: a false positive
    occ[2, 40] = True  # far, but not observed
    count, frac = M.false_positives(occ, obs, gt)
    assert count == 2 and frac == pytest.approx(2 / 1000)
    assert M.false_positives(occ, np.zeros(GRID.shape, bool), gt) == (0, 0.0)


def test_apparent_width_of_a_perfect_and_an_overestimated_pane():
    gt = M.ground_truth(_world(), GRID)
    occ = gt.mask("pane").copy()
    assert M.apparent_width(occ, gt) == pytest.approx(1.0)
    occ[20:25, 20] = True  # 5 cells spill past the top end, on the line
    occ[5:8, 19] = True  # 3 cells past the bottom end, beside the line, after a 2-cell gap
    assert M.apparent_width(occ, gt) == pytest.approx(2.0)  # rows 5-24, the gap bridged
    assert M.apparent_width(occ, gt, gap=1) == pytest.approx(1.5)  # the gap now splits runs
    far = gt.mask("pane").copy()
    far[15, 24] = True  # 0.4 m from the line: outside the 0.15 m band
    assert M.apparent_width(far, gt) == pytest.approx(1.0)
    assert M.apparent_width(np.zeros(GRID.shape, bool), gt) == 0.0


def test_apparent_width_takes_the_widest_run_not_the_span_of_fragments():
    gt = M.ground_truth(_world(), GRID)
    occ = np.zeros(GRID.shape, bool)
    occ[10:12, 20] = True
    occ[17:20, 20] = True  # two fragments 5 cells apart
    assert M.apparent_width(occ, gt) == pytest.approx(0.3)


def test_apparent_width_ignores_cells_explained_by_a_stand_but_bridges_them():
    world = I.make_world([I.pane("pane", (2.05, 1.0), (2.05, 1.99)),
                          I.box("stand", (2.05, 2.155), (0.29, 0.29))])  # rows 20-22 at the top
    gt = M.ground_truth(world, GRID)
    occ = gt.mask("pane") | gt.mask("stand")
    assert M.apparent_width(occ, gt) == pytest.approx(1.0)  # the stand adds nothing
    occ[23:27, 20] = True  # a spill past the stand still counts
    assert M.apparent_width(occ, gt) == pytest.approx(1.7)


def test_map_metrics_reports_every_metric():
    gt = M.ground_truth(_world(), GRID)
    occ = gt.any.copy()
    occ[2, 2] = True
    out = M.map_metrics(occ, np.ones(GRID.shape, bool), gt)
    assert out["detection"] == {"pane": 1.0, "wall": 1.0, "box": 1.0}
    assert out["false_positive_cells"] == 1 and out["observed_cells"] == 2000
    assert out["false_positive_fraction"] == pytest.approx(1 / 2000)
    assert out["occupied_cells"] == int(occ.sum())
    assert out["pane_width"] == pytest.approx(1.0) and out["pane_real_width"] == pytest.approx(0.99)
    assert "pane_width" not in M.map_metrics(occ, np.ones(GRID.shape, bool), gt, pane=None)


def test_metrics_accept_jax_arrays():
    import jax.numpy as jnp

    gt = M.ground_truth(_world(), GRID)
    assert M.detection(jnp.asarray(gt.any), gt)["pane"] == 1.0


def test_bad_arguments_raise_value_errors_naming_them():
    gt = M.ground_truth(_world(), GRID)
    good = np.zeros(GRID.shape, bool)
    with pytest.raises(ValueError, match="occupied must be a bool array"):
        M.detection(good.astype(np.uint8), gt)
    with pytest.raises(ValueError, match=r"occupied must have shape \(40, 50\)"):
        M.detection(np.zeros((3, 3), bool), gt)
    with pytest.raises(ValueError, match="observed must be a bool array"):
        M.false_positives(good, good.astype(float), gt)
    with pytest.raises(ValueError, match=r"within must have shape"):
        M.detection(good, gt, within=np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="no object named 'glass'"):
        M.apparent_width(good, gt, "glass")
    with pytest.raises(ValueError, match="band must be > 0"):
        M.apparent_width(good, gt, band=0.0)
    with pytest.raises(ValueError, match="reach must be >= 0"):
        M.apparent_width(good, gt, reach=-1.0)
    with pytest.raises(ValueError, match="gap must be a non-negative int"):
        M.apparent_width(good, gt, gap=-1)
    with pytest.raises(ValueError, match="grid must be a 2D Grid"):
        M.ground_truth(_world(), make_grid((0, 0, 0), 0.1, (2, 3, 4)))
    with pytest.raises(ValueError, match="world must have a non-empty objects"):
        M.ground_truth(object(), GRID)
    with pytest.raises(ValueError, match="vertices must be a finite"):
        M.rasterise_outline(GRID, [(0.0, 0.0)])
    with pytest.raises(ValueError, match="filled requires closed"):
        M.rasterise_outline(GRID, [(0, 0), (1, 0), (1, 1)], filled=True)
    with pytest.raises(ValueError, match="cells must be a non-negative int"):
        M.dilate(good, -1)
