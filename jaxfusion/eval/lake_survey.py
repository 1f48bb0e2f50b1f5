"""Tables 3 and 4 of Lee et al. on a simulated lake: the harness behind
``python -m experiments.lake_survey`` and ``jaxfusion experiment lake_survey``.

The paper: Lee et al., "Development of Advanced Sonar Sensor Model for Underwater Terrain
Mapping based on Occupancy Grids".

:func:`run_experiment` drives a surface vehicle along a lawnmower route over a seeded lake
(:mod:`jaxfusion.sim.lake`: 1-10 m deep, tilted toward the centre, features, clay / sandstone /
granite bottoms) with a mechanically scanned 1.8 x 20 deg pencil beam (2.4 deg steps, 0.013 s
per degree), maps the pings (:func:`jaxfusion.underwater.pipeline.survey_terrain`: pings from
the turns dropped, ``p_confidence`` from each ping's echo profile, the 3D occupancy grid with
the paper's model, the occupied cells as the grid terrain), judges raw points and grid as
Table 4 does (:func:`jaxfusion.eval.terrain.depth_std_and_coverage`) and writes, under
``out_dir``:

* ``lake_survey.json``: ``raw_std_m``, ``grid_std_m``, ``raw_coverage_m2``,
  ``grid_coverage_m2``, their ratios and the run's settings (the dict it returns);
* ``lake_raw_<angle>.png`` and ``lake_grid_<angle>.png`` for view angles 0, 30, 50, 70, 90 deg
  (Table 3; 90 deg looks straight down, 0 deg from the side; points coloured by depth);
* ``lake_survey.rrd``: a rerun recording with its own layout (the terrain so far in 3D and as a
  top-down depth map with its colour scale, the raw soundings so far, the vehicle's path, the
  depth std and coverage over the batches; depth on one viridis scale; see
  :func:`jaxfusion.eval.lake_survey.record_survey`).

:func:`format_table4` renders the returned dict as the table the experiment prints.  Every file
is written atomically (:mod:`jaxfusion.io.atomic`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np

from jaxfusion.io.atomic import atomic_path, atomic_write

#: Lee et al.'s Table 4, for comparison.
PAPER_TABLE4 = {"raw_std_m": 0.7115, "grid_std_m": 0.464, "raw_coverage_m2": 231, "grid_coverage_m2": 135}

#: View elevations (deg) of the Table 3 figures.
VIEW_ANGLES = (0, 30, 50, 70, 90)


#: viridis at nine stops (Matplotlib's table, 0 to 1): the depth colour scale, deep purple to
#: shallow yellow
_VIRIDIS = np.array([[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
                     [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], np.float64)


def depth_colours(depth, lo, hi):
    """``(K, 3)`` uint8 colours of depths (m, positive down) on one perceptual scale (viridis):
    ``lo`` (shallow) yellow, ``hi`` (deep) dark purple; NaN takes the deep end."""
    d = np.asarray(depth, np.float64)
    t = 1.0 - np.clip((np.nan_to_num(d, nan=hi) - lo) / max(hi - lo, 1e-6), 0, 1)
    x = t * (len(_VIRIDIS) - 1)
    i = np.minimum(np.floor(x).astype(np.int64), len(_VIRIDIS) - 2)
    f = (x - i)[..., None]
    return np.round(_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)



def render_view(points, angle_deg, *, size=(1280, 960), centre=None, span=None, depth_range=None, title=None,
                dot: int = 2):
    """Orthographic view of ``(K, 3)`` points (m) from elevation ``angle_deg`` (90 = top), as a
    PIL image; farther points are drawn first, each ``dot`` x ``dot`` pixels, coloured by depth
    (:func:`depth_colours`) with the colour scale on the right and ``title`` (default
    ``"view <angle> deg"``) on top."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.new("RGB", size, (255, 255, 255))
    W, H = size
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p):
        lo, hi = depth_range or (np.nanmin(-p[:, 2]), np.nanmax(-p[:, 2]))
    else:
        lo, hi = depth_range or (0.0, 1.0)
    if len(p):
        c = np.nanmean(p, axis=0) if centre is None else np.asarray(centre)
        q = p - c
        el = math.radians(angle_deg)
        az = math.radians(-30.0)
        # rotate about z by the azimuth, then tilt the camera down by the elevation
        x1 = q[:, 0] * math.cos(az) - q[:, 1] * math.sin(az)
        y1 = q[:, 0] * math.sin(az) + q[:, 1] * math.cos(az)
        u = x1
        v = y1 * math.sin(el) + q[:, 2] * math.cos(el) * 1.5  # depth exaggerated 1.5x, as usual for bathymetry
        depth_key = -y1 * math.cos(el) + q[:, 2] * math.sin(el)
        s = span or max(np.ptp(u), np.ptp(v), 1e-6)
        px = W * 0.45 + u / s * (W * 0.65)
        py = H / 2 - v / s * (W * 0.65)
        col = depth_colours(-p[:, 2], lo, hi)
        order = np.argsort(depth_key)
        buf = np.asarray(img).copy()
        for dy in range(int(dot)):
            for dx in range(int(dot)):
                ix = np.round(px[order]).astype(np.int64) + dx
                iy = np.round(py[order]).astype(np.int64) + dy
                ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
                buf[iy[ok], ix[ok]] = col[order][ok]  # nearer points come later, drawn over farther ones
        img = Image.fromarray(buf)
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=max(12, W // 64))
    small = ImageFont.load_default(size=max(10, W // 80))
    d.text((12, 10), f"view {angle_deg} deg" if title is None else title, fill=(0, 0, 0), font=font)
    # the depth colour scale: shallow at the top
    x0, y0, y1 = W - W // 10, H // 8, H - H // 8
    bar = depth_colours(np.linspace(lo, hi, y1 - y0), lo, hi)
    for k, rgb in enumerate(bar):
        d.line([(x0, y0 + k), (x0 + W // 60, y0 + k)], fill=tuple(int(c) for c in rgb))
    d.rectangle([x0, y0, x0 + W // 60, y1], outline=(0, 0, 0))
    d.text((x0 - W // 40, y0 - 2 * small.size), "depth (m)", fill=(0, 0, 0), font=small)
    for t in np.linspace(lo, hi, 5):
        yy = y0 + (t - lo) / max(hi - lo, 1e-6) * (y1 - y0)
        d.line([(x0 + W // 60, yy), (x0 + W // 60 + 6, yy)], fill=(0, 0, 0))
        d.text((x0 + W // 60 + 9, yy - small.size / 2), f"{t:.1f}", fill=(0, 0, 0), font=small)
    return img


def terrain_mesh(grid, elevation):
    """Vertices ``(N, 3)`` (m) and triangles ``(M, 3)`` of the terrain surface (cells with a value)."""
    H, W = elevation.shape
    o = np.asarray(grid.origin, np.float64)
    r = grid.resolution
    iy, ix = np.mgrid[0:H, 0:W]
    verts = np.stack([o[0] + (ix + 0.5) * r, o[1] + (iy + 0.5) * r, np.nan_to_num(elevation)], -1).reshape(-1, 3)
    ok = np.isfinite(elevation)
    quad = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
    jy, jx = np.nonzero(quad)
    a = jy * W + jx
    b, c, d = a + 1, a + W, a + W + 1
    tris = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])
    return verts.astype(np.float32), tris.astype(np.uint32)


def survey_blueprint(shape, extent_m=None, max_depth_m: float = 10.0):
    """The lake recording's layout: the 3D terrain (with the vehicle and its path), the top-down
    depth map with its colour scale, the raw soundings so far (every batch up to the cursor),
    and the depth std and coverage over the batches.  ``shape``: the depth map's ``(H, W)``."""
    import rerun.blueprint as rrb

    h, w = (int(v) for v in shape)
    ex, ey = (float(w), float(h)) if extent_m is None else (float(extent_m[0]), float(extent_m[1]))
    # both 3D views look at the lake's centre from above its south-west corner, not at the vehicle
    eye = rrb.EyeControls3D(position=[-0.35 * ex, -0.55 * ey, 0.9 * max(ex, ey)],
                            look_target=[ex / 2, ey / 2, -max_depth_m / 2], eye_up=[0.0, 0.0, 1.0])
    so_far = rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.infinite(),
                                  end=rrb.TimeRangeBoundary.cursor_relative())
    legend = rrb.PlotLegend(corner="LeftTop", visible=True)
    top = rrb.Horizontal(
        rrb.Spatial3DView(name="terrain (grid map, coloured by depth)", origin="world",
                          contents=["world/terrain", "world/vehicle/**"], eye_controls=eye),
        rrb.Spatial2DView(name="depth map from above (m; north up)", origin="depth_map",
                          visual_bounds=rrb.VisualBounds2D(x_range=[0.0, w * 1.3], y_range=[0.0, float(h)])),
        rrb.Spatial3DView(name="raw soundings so far (coloured by depth)", origin="world",
                          contents=["world/pings", "world/vehicle/path"], time_ranges=so_far, eye_controls=eye),
        column_shares=[3, 2, 3])
    plots = rrb.Horizontal(
        rrb.TimeSeriesView(name="depth std per 1 m column (m)", contents=["metrics/depth_std/**"], plot_legend=legend),
        rrb.TimeSeriesView(name="coverage (m²)", contents=["metrics/coverage/**"], plot_legend=legend))
    return rrb.Blueprint(rrb.Vertical(top, plots, row_shares=[3, 2]), collapse_panels=True)


def _depth_legend(rec, shape, lo, hi):
    """A static colour scale beside the depth map (``depth_map/legend``): a bar from ``lo`` to
    ``hi`` m with five labelled ticks, and a 5 m scale bar under the map."""
    import rerun as rr

    h, w = shape
    bar_w = max(2, w // 20)
    d = np.linspace(lo, hi, h)
    bar = np.repeat(depth_colours(d, lo, hi)[:, None, :], bar_w, axis=1)  # row 0 (top) shallow
    x0 = w * 1.04
    rec.log("depth_map/outline", rr.LineStrips2D([[(0, 0), (w, 0), (w, h), (0, h), (0, 0)]], colors=[(150, 150, 150)],
                                                 radii=rr.Radius.ui_points(1.0)), static=True)
    rec.log("depth_map/legend", rr.Transform3D(translation=[x0, 0.0, 0.0]), static=True)
    rec.log("depth_map/legend", rr.Image(np.ascontiguousarray(bar)), static=True)
    ticks = np.linspace(lo, hi, 5)
    rec.log("depth_map/legend/ticks", rr.Points2D([[bar_w + 2.0, (t - lo) / max(hi - lo, 1e-6) * (h - 1) + 0.5]
                                                   for t in ticks], radii=0.5, colors=[(200, 200, 200)],
                                                  labels=[f"{t:.1f} m" for t in ticks], show_labels=True), static=True)


class SurveyRecorder:
    """The lake survey's rerun recording, saved to ``path`` (see :func:`record_survey`): call
    :meth:`log_batch` after each batch of pings (``survey_terrain``'s ``on_batch``), then
    :meth:`close`.

    Args:
        path: the ``.rrd`` file (written in place: pass a temporary path and move it).
        lake, route, pings: the survey (:mod:`jaxfusion.sim.lake`).
        shape: the depth map's ``(H, W)`` (the 3D grid's columns).
        resolution, threshold: the grid's cell (m) and the terrain's occupancy threshold.
    """

    #: the vehicle and the soundings are logged every this many pings
    PING_STEP = 256

    def __init__(self, path, lake, route, pings, *, shape, resolution: float, threshold: float):
        import rerun as rr

        self.lake, self.route, self.pings = lake, route, pings
        self.res, self.threshold = float(resolution), float(threshold)
        self.lo, self.hi = lake.d_min, lake.d_max
        self.shape = tuple(int(v) for v in shape)
        from jaxfusion.viz.record import batcher

        self.rec = rr.RecordingStream("jaxfusion_lake", batcher_config=batcher())
        self.rec.save(str(path))
        self.rec.send_blueprint(survey_blueprint(self.shape, (lake.width, lake.height), lake.d_max))
        _depth_legend(self.rec, self.shape, self.lo, self.hi)
        for name, label, rgb in (("depth_std/raw", "raw soundings", (230, 120, 20)),
                                 ("depth_std/grid", "grid terrain", (40, 120, 220)),
                                 ("coverage/raw", "raw soundings", (230, 120, 20)),
                                 ("coverage/grid", "grid terrain", (40, 120, 220)),
                                 ("coverage/grid_1a", "grid within IHO Order 1a", (40, 160, 40))):
            self.rec.log(f"metrics/{name}", rr.SeriesLines(colors=[rgb], names=[label], widths=[2.0]), static=True)
        self.t0 = float(route.t[0])
        self._truth = _true_depth(lake, self.shape, self.res)
        self._raw: list[np.ndarray] = []

    def log_batch(self, i, grid, L, sl) -> None:
        """Batch ``i``: ``grid`` and ``L`` the 3D map so far, ``sl`` the batch's ping indices."""
        import rerun as rr

        from jaxfusion.eval.terrain import depth_std_and_coverage, judge_depth_grid
        from jaxfusion.underwater.scan import raw_points
        from jaxfusion.underwater.terrain import terrain_from_grid

        rec, route, pings, lo, hi = self.rec, self.route, self.pings, self.lo, self.hi
        sl = np.asarray(sl)
        ext = (self.lake.width, self.lake.height)
        # the vehicle and the soundings every PING_STEP pings, the map once per batch (at its last ping)
        for piece in np.array_split(sl, max(1, -(-len(sl) // self.PING_STEP))):
            last = int(piece[-1])
            rec.set_time("ping", sequence=last)
            rec.set_time("time", duration=float(route.t[last]) - self.t0)
            path = np.stack([route.x_gps[:last + 1], route.y_gps[:last + 1], np.zeros(last + 1)], -1)
            rec.log("world/vehicle/path", rr.LineStrips3D([path.astype(np.float32)], colors=[(230, 60, 60)],
                                                          radii=rr.Radius.ui_points(1.5)))
            rec.log("world/vehicle", rr.Points3D(path[-1:].astype(np.float32), radii=0.2, colors=[(230, 60, 60)]))
            r = np.where(np.isfinite(pings.range_m[piece]), pings.range_m[piece], np.nan)
            pts = raw_points(pings.bx[piece], pings.by[piece], pings.bz[piece], pings.yaw[piece], pings.pitch[piece], r)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            self._raw.append(pts)
            rec.log("world/pings", rr.Points3D(pts.astype(np.float32), radii=self.res / 2,
                                               colors=depth_colours(-pts[:, 2], lo, hi)))
            rs = depth_std_and_coverage(np.concatenate(self._raw), column_m=1.0, extent_xy=ext)
            for name, v in (("depth_std/raw", rs.std_mean_m), ("coverage/raw", rs.coverage_m2)):
                if np.isfinite(v):
                    rec.log(f"metrics/{name}", rr.Scalars(float(v)))
        rec.set_time("batch", sequence=int(i))
        elev, _ = terrain_from_grid(grid, np.asarray(L), threshold=self.threshold)
        verts, tris = terrain_mesh(grid, elev)
        if len(tris):
            rec.log("world/terrain", rr.Mesh3D(vertex_positions=verts, triangle_indices=tris,
                                               vertex_colors=depth_colours(-verts[:, 2], lo, hi)))
        ok = np.isfinite(elev)
        rgba = np.zeros(elev.shape + (4,), np.uint8)
        rgba[ok, :3] = depth_colours(-elev[ok], lo, hi)
        rgba[ok, 3] = 255
        rec.log("depth_map/image", rr.Image(np.ascontiguousarray(rgba[::-1]), color_model="RGBA"))
        gs = depth_std_and_coverage(verts[ok.reshape(-1)], column_m=1.0, extent_xy=ext)
        j = judge_depth_grid(-elev, self._truth, cell_m=self.res, orders=("1a",)).as_dict()
        for name, v in (("depth_std/grid", gs.std_mean_m), ("coverage/grid", gs.coverage_m2),
                        ("coverage/grid_1a", j["orders"]["1a"]["compliant_m2"])):
            if np.isfinite(v):
                rec.log(f"metrics/{name}", rr.Scalars(float(v)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def record_survey(tmp, lake, route, pings, scan, *, resolution, threshold, batch):
    """Map the survey while a rerun recording saved to ``tmp`` logs, every
    :attr:`SurveyRecorder.PING_STEP` pings (timelines ``ping``, the last ping's index, and
    ``time``, seconds of the survey at it), the vehicle and its path so far and those pings' raw
    soundings (``world/pings``; the blueprint shows all of them up to the cursor), and after
    each batch of pings (also on the ``batch`` timeline) the terrain so far as a mesh (``world/terrain``) and as a
    top-down depth image (``depth_map/image``, north up), the depth std and coverage so far
    (``metrics/depth_std/{raw,grid}``, ``metrics/coverage/{raw,grid,grid_1a}``, the last the grid's
    columns within IHO S-44 Order 1a of the true bed), all coloured on one depth scale
    (:func:`depth_colours`, with a legend beside the depth map); returns the survey map."""
    from jaxfusion.underwater.pipeline import survey_terrain

    shape = (math.ceil(lake.height / resolution), math.ceil(lake.width / resolution))  # as survey_terrain's grid
    sr = SurveyRecorder(tmp, lake, route, pings, shape=shape, resolution=resolution, threshold=threshold)
    try:
        m = survey_terrain(pings, scan, heading=route.heading_meas, t=route.t, extent_xy=(lake.width, lake.height),
                           max_depth_m=lake.d_max, resolution=resolution, threshold=threshold, batch=batch,
                           on_batch=sr.log_batch)
    finally:
        sr.close()
    return m


#: Gridding methods judged beside the occupancy grid, with the cell size each runs at: the
#: per-cell mean and median at Lee et al.'s 1 m columns and the median and CUBE at 0.5 m.
BASELINES = (("mean", 1.0), ("median", 1.0), ("median", 0.5), ("cube", 0.5))


def _subset(pings, mask):
    """The pings where ``mask`` is True (every per-ping field sliced)."""
    n = len(mask)
    kw = {f.name: getattr(pings, f.name)[mask] for f in dataclasses.fields(pings)
          if isinstance(getattr(pings, f.name), np.ndarray) and getattr(pings, f.name).shape[:1] == (n,)}
    return dataclasses.replace(pings, **kw)


def _true_depth(lake, grid_shape, cell_m):
    H, W = grid_shape
    cx, cy = np.meshgrid((np.arange(W) + 0.5) * cell_m, (np.arange(H) + 0.5) * cell_m)
    return lake.depth(cx, cy)


def _baseline(method, points, cell_m, shape, sigma_h_m, order):
    from jaxfusion.reference.gridding import cube_grid, mean_grid, median_grid

    if method == "mean":
        return mean_grid(points, cell_m=cell_m, shape=shape)
    if method == "median":
        return median_grid(points, cell_m=cell_m, shape=shape)
    return cube_grid(points, cell_m=cell_m, shape=shape, sigma_h_m=sigma_h_m, order=order).depth


def surface_area(depth, cell_m) -> float:
    """3D area (m^2) of the triangulated surface through the column centres of a depth grid
    (quads whose four corners hold a depth), the "area of the terrain surface"."""
    z = -np.asarray(depth, np.float64)
    ok = np.isfinite(z)
    quad = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
    zz = np.nan_to_num(z)
    a, b, c, d = zz[:-1, :-1], zz[:-1, 1:], zz[1:, :-1], zz[1:, 1:]

    def tri(z0, z1, z2, z3):  # triangle (0,0,z0), (h,0,z1), (h,h,z3) split as the mesh does
        u = np.stack([np.full_like(z0, cell_m), np.zeros_like(z0), z1 - z0], -1)
        v = np.stack([np.full_like(z0, cell_m), np.full_like(z0, cell_m), z3 - z0], -1)
        return 0.5 * np.linalg.norm(np.cross(u, v), axis=-1)

    area = tri(a, b, c, d) + tri(a, c, b, d)
    return float(area[quad].sum())


def judge_survey(lake, route, pings, m, scan, *, resolution: float, threshold: float, sigma_h_m: float,
                 orders=("special", "1a", "2"), batch: int = 2048) -> dict:
    """The truth-based judgement of a survey map (:func:`jaxfusion.eval.terrain.judge_depth_grid`
    against the simulated bed): the occupancy grid's terrain and each of :data:`BASELINES` on the
    same soundings (the raw points of the pings the straight-segment filter kept), and, when the
    route has a crossing line set, the crossing-line differences: a grid built from the first
    line set only, at the second set's soundings, against the raw soundings' own differences
    where the two sets meet (within one grid cell)."""
    from jaxfusion.eval.terrain import judge_depth_grid
    from jaxfusion.underwater.pipeline import survey_terrain

    H, W = m.terrain.shape
    out = {"grid": {"cell_m": resolution, **judge_depth_grid(-m.terrain, _true_depth(lake, (H, W), resolution),
                                                             cell_m=resolution, orders=orders).as_dict()}}
    raw = m.raw
    order = route.t[m.keep]
    ok = np.all(np.isfinite(raw), axis=1)
    raw, order = raw[ok], order[ok]
    for method, cell in BASELINES:
        shape = (int(round(lake.height / cell)), int(round(lake.width / cell)))
        dep = _baseline(method, raw, cell, shape, sigma_h_m, order)
        out[f"{method}_{cell:g}m"] = {"cell_m": cell, **judge_depth_grid(dep, _true_depth(lake, shape, cell),
                                                                           cell_m=cell, orders=orders).as_dict()}
    if route.line is None or route.line.max() < 1:
        return {"methods": out}
    # crossing lines: the x lines are 0 .. n1 - 1, the y lines from n1 (lawnmower(crossing=True))
    along = np.where(route.line >= 0, np.abs(np.cos(route.heading)) > 0.5, False)
    cross = (route.line >= 0) & ~along
    if not cross.any():
        return {"methods": out}
    first = _subset(pings, along | (route.line < 0) & (np.cumsum(cross) == 0))
    sel = along | (route.line < 0) & (np.cumsum(cross) == 0)
    ma = survey_terrain(first, scan, heading=route.heading_meas[sel], t=route.t[sel],
                        extent_xy=(lake.width, lake.height), max_depth_m=lake.d_max, resolution=resolution,
                        threshold=threshold, batch=batch)
    kept = np.nonzero(m.keep)[0]
    ka, kb = along[kept], cross[kept]
    pa, pb = m.raw[ka], m.raw[kb]
    pa, pb = pa[np.all(np.isfinite(pa), 1)], pb[np.all(np.isfinite(pb), 1)]
    # grid of set A at each of set B's soundings
    ix = np.floor(pb[:, 0] / resolution).astype(int)
    iy = np.floor(pb[:, 1] / resolution).astype(int)
    inb = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    g = np.full(len(pb), np.nan)
    g[inb] = -ma.terrain[iy[inb], ix[inb]]
    gd = g - (-pb[:, 2])
    gd = gd[np.isfinite(gd)]
    # raw against raw: set B's soundings against set A's soundings in the same cell
    from jaxfusion.reference.gridding import median_grid

    shape = (H, W)
    a_med = median_grid(pa, cell_m=resolution, shape=shape)
    rd = np.full(len(pb), np.nan)
    rd[inb] = a_med[iy[inb], ix[inb]] - (-pb[inb, 2])
    rd = rd[np.isfinite(rd)]

    def stats(v):
        return {"n": int(len(v)), "median_abs_m": float(np.median(np.abs(v))) if len(v) else float("nan"),
                "rms_m": float(np.sqrt(np.mean(v * v))) if len(v) else float("nan")}

    return {"methods": out, "crossing": {"grid_vs_soundings": stats(gd), "raw_vs_raw": stats(rd),
                                         "cell_m": resolution}}


def format_truth(result: dict) -> str:
    """The truth-based table the experiment prints (IHO S-44 Order 1a, and the crossing lines)."""
    t = result.get("truth")
    if not t:
        return ""
    lines = ["Against the true bed (IHO S-44 6th ed., TVU at 95 %; each method at its own cell size)",
             f"{'method':14s} {'cell m':>6s} {'mapped m^2':>10s} {'1a ok m^2':>10s} {'1a ok %':>7s} "
             f"{'special %':>9s} {'bias m':>7s} {'rms m':>6s} {'p95 |e| m':>9s}"]
    for name, j in t["methods"].items():
        o = j["orders"]
        lines.append(f"{name:14s} {j['cell_m']:6g} {j['mapped_m2']:10.1f} {o['1a']['compliant_m2']:10.1f} "
                     f"{100 * o['1a']['fraction']:7.1f} {100 * o['special']['fraction']:9.1f} {j['bias_m']:7.3f} "
                     f"{j['rms_m']:6.3f} {j['p95_abs_m']:9.3f}")
    c = t.get("crossing")
    if c:
        g, r = c["grid_vs_soundings"], c["raw_vs_raw"]
        lines.append(f"crossing lines: grid of the x lines at the y lines' soundings median |d| {g['median_abs_m']:.3f} m "
                     f"(rms {g['rms_m']:.3f}, {g['n']} soundings); raw x-line median at the same soundings "
                     f"{r['median_abs_m']:.3f} m (rms {r['rms_m']:.3f}, {r['n']})")
    return "\n".join(lines)


def run_experiment(out_dir="out", quick: bool = False, seed: int = 0, realistic: bool = False) -> dict:
    """Run the lake survey and write its files (see the module docs).

    Args:
        out_dir: folder to write into (created if needed).
        quick: a 20 x 20 m lake instead of 30 x 30 m, both at 0.1 m.
        seed: seeds the lake, the route's noise and the pings.
        realistic: the survey with :meth:`jaxfusion.sim.lake.SurveyErrors.realistic` (heave,
            roll, a wandering 1 m GNSS error, a 1.5 % sound-speed error) and a crossing line set,
            so that the crossing-line differences are computed as on real data.

    Returns:
        what ``lake_survey.json`` holds: Table 4 (``raw_std_m``, ``grid_std_m``,
        ``raw_coverage_m2``, ``grid_coverage_m2``), ``std_reduction`` (1 - grid / raw std),
        ``coverage_ratio`` (grid / raw), ping and point counts, the settings and ``paper``
        (:data:`PAPER_TABLE4`); ``paper_table4`` (the paper's two numbers as its text defines
        them: the depth standard deviation over the terrain points, the area of the terrain
        surface); ``truth`` (:func:`judge_survey`: the grid and the baselines against the true
        bed under IHO S-44, and the crossing lines when ``realistic``).
    """
    from jaxfusion.eval.terrain import depth_std_and_coverage
    from jaxfusion.sim.lake import SurveyErrors, lawnmower, make_lake, simulate_pings
    from jaxfusion.underwater.scan import MechanicalScan

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    size = 20.0 if quick else 30.0
    res, column_m, threshold = 0.1, 1.0, 0.7
    lake = make_lake(seed, size, size)
    errors = SurveyErrors.realistic() if realistic else None
    route = lawnmower(lake, spacing_m=3.0, seed=seed, crossing=realistic, errors=errors)
    scan = MechanicalScan()
    pings = simulate_pings(lake, route, scan, seed=seed, sound_speed_error=errors.sound_speed if errors else 0.0)

    with atomic_path(out / "lake_survey.rrd") as tmp:  # the recording streams to disk as the survey is mapped
        m = record_survey(tmp, lake, route, pings, scan, resolution=res, threshold=threshold, batch=2048)

    lo_hi = (lake.d_min, lake.d_max)
    centre = np.array([lake.width / 2, lake.height / 2, -lake.d_max / 2])
    for ang in VIEW_ANGLES:
        for name, pts in (("raw", m.raw), ("grid", m.grid_points)):
            what = "raw sonar points" if name == "raw" else "grid terrain"
            img = render_view(pts, ang, centre=centre, span=size * 1.1, depth_range=lo_hi,
                              title=f"{what} ({size:g} x {size:g} m lake, seed {seed}), view {ang} deg")
            atomic_write(out / f"lake_{name}_{ang}.png", lambda tmp, img=img: img.save(tmp, format="PNG"))

    ext = (lake.width, lake.height)
    rs = depth_std_and_coverage(m.raw, column_m=column_m, extent_xy=ext)
    gs = depth_std_and_coverage(m.grid_points, column_m=column_m, extent_xy=ext)
    result = {
        "raw_std_m": rs.std_mean_m, "grid_std_m": gs.std_mean_m,
        "raw_coverage_m2": rs.coverage_m2, "grid_coverage_m2": gs.coverage_m2,
        "std_reduction": 1.0 - gs.std_mean_m / rs.std_mean_m,
        "coverage_ratio": gs.coverage_m2 / rs.coverage_m2,
        "n_pings": int(len(route.t)), "n_pings_kept": int(m.keep.sum()),
        "n_raw_points": rs.n_points, "n_grid_points": gs.n_points,
        "lake_m": [lake.width, lake.height], "resolution_m": res, "column_m": column_m,
        "threshold": threshold, "seed": seed, "quick": bool(quick),
        "paper": dict(PAPER_TABLE4),
        "errors": dataclasses.asdict(errors) if errors else None, "crossing_lines": bool(realistic),
        "paper_table4": {"terrain_depth_std_m": float(np.nanstd(-m.terrain)),
                         "raw_depth_std_m": float(np.std(-m.raw[np.all(np.isfinite(m.raw), 1), 2])),
                         "terrain_surface_m2": surface_area(-m.terrain, res)},
    }
    sigma_h = math.hypot(errors.gnss_m if errors else 0.0, 0.05)
    result["truth"] = judge_survey(lake, route, pings, m, scan, resolution=res, threshold=threshold, sigma_h_m=sigma_h)
    atomic_write(out / "lake_survey.json", lambda tmp: pathlib.Path(tmp).write_text(json.dumps(result, indent=2)))
    return result


def format_table4(result: dict, elapsed_s: float | None = None) -> str:
    """The lines the experiment prints for a :func:`run_experiment` result: Table 4 beside the
    paper's values, and the two bars (grid std at least 35 % below raw, grid coverage at least
    85 % of raw), with the run time if ``elapsed_s`` is given."""
    rs_std, gs_std = result["raw_std_m"], result["grid_std_m"]
    rs_cov, gs_cov = result["raw_coverage_m2"], result["grid_coverage_m2"]
    took = f"; {elapsed_s:.1f} s" if elapsed_s is not None else ""
    return "\n".join([
        "Table 4 (simulated lake; paper's values in brackets)",
        f"{'':28s} {'raw sonar data':>18s} {'grid map result':>18s}",
        f"{'depth std average (m)':28s} {rs_std:11.4f} [0.7115] {gs_std:11.4f} [0.464]",
        f"{'coverage (m^2)':28s} {rs_cov:11.1f} [231]    {gs_cov:11.1f} [135]",
        f"std reduction {100 * result['std_reduction']:.1f} % (bar: >= 35 %), coverage kept "
        f"{100 * result['coverage_ratio']:.1f} % of raw (bar: >= 85 %){took}",
    ])


__all__ = ["PAPER_TABLE4", "VIEW_ANGLES", "BASELINES", "depth_colours", "survey_blueprint", "SurveyRecorder",
           "record_survey", "render_view", "terrain_mesh", "surface_area", "judge_survey", "format_truth",
           "run_experiment", "format_table4"]
