"""Seed 001 (Lee, Kim & Tokuta), Tables 3 and 4, on a simulated lake.

A surface vehicle drives a lawnmower route over a seeded lake (1-10 m deep, tilted toward the
centre, features, clay / sandstone / granite bottoms) with a mechanically scanned 1.8 x 20 deg
pencil beam (2.4 deg steps, 0.013 s per degree); pings from the turns are dropped; each ping's
echo profile gives ``p_confidence``; the pings update a 3D occupancy grid with seed 001's
model; the occupied cells form the grid terrain.

Prints Table 4 (depth standard deviation average and coverage, raw sonar points against the
grid map) and writes, under ``--out`` (default ``out/``):

* ``lake_survey.json``: ``raw_std_m``, ``grid_std_m``, ``raw_coverage_m2``,
  ``grid_coverage_m2``, their ratios and the run's settings;
* ``lake_raw_<angle>.png`` and ``lake_grid_<angle>.png`` for view angles 0, 30, 50, 70, 90 deg
  (Table 3; 90 deg looks straight down, 0 deg from the side; points coloured by depth);
* ``lake_survey.rrd``: a rerun recording (vehicle path, pings, the 3D grid evolving as points,
  the terrain as a mesh).

Expected (the issue's bar): grid std at least 35 % below raw, grid coverage at least 85 % of
raw.  ``--quick`` runs a 20 x 20 m lake at 0.1 m, the full run a 30 x 30 m lake.

    python -m experiments.lake_survey [--out out] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import time

import numpy as np

from jaxfusion.io.atomic import atomic_write


def _colour(depth, lo, hi):
    """Depth to RGB (shallow yellow -> deep blue)."""
    t = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)[:, None]
    a = np.array([250, 220, 60], np.float64)
    b = np.array([20, 40, 160], np.float64)
    return (a * (1 - t) + b * t).astype(np.uint8)


def render_view(points, angle_deg, *, size=(640, 480), centre=None, span=None, depth_range=None):
    """Orthographic view of ``(K, 3)`` points from elevation ``angle_deg`` (90 = top), as a
    PIL image; farther points are drawn first."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", size, (255, 255, 255))
    if len(points) == 0:
        return img
    p = np.asarray(points, np.float64)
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
    W, H = size
    px = W / 2 + u / s * (W * 0.8)
    py = H / 2 - v / s * (W * 0.8)
    lo, hi = depth_range or (np.nanmin(-p[:, 2]), np.nanmax(-p[:, 2]))
    col = _colour(-p[:, 2], lo, hi)
    order = np.argsort(depth_key)
    d = ImageDraw.Draw(img)
    for i in order:
        d.point((float(px[i]), float(py[i])), fill=tuple(int(k) for k in col[i]))
    d.text((8, 8), f"view {angle_deg} deg", fill=(0, 0, 0))
    return img


def terrain_mesh(grid, elevation):
    """Vertices ``(N, 3)`` and triangles ``(M, 3)`` of the terrain surface (cells with a value)."""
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


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--quick", action="store_true", help="a 20 x 20 m lake (well under 2 minutes on 2 cores)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import rerun as rr

    from jaxfusion.underwater.scan import MechanicalScan
    from jaxfusion.underwater.terrain import occupied_points
    from jaxfusion.sim.lake import lawnmower, make_lake, map_survey, simulate_pings

    t0 = time.perf_counter()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = 20.0 if args.quick else 30.0
    res, column_m, threshold = 0.1, 1.0, 0.7
    lake = make_lake(args.seed, size, size)
    route = lawnmower(lake, spacing_m=3.0, seed=args.seed)
    scan = MechanicalScan()
    pings = simulate_pings(lake, route, scan, seed=args.seed)

    rrd = out / "lake_survey.rrd"
    tmp_rrd = rrd.with_name(rrd.name + ".tmp")
    rec = rr.RecordingStream("jaxfusion_lake")
    rec.save(str(tmp_rrd))
    path_xyz = np.stack([route.x_gps, route.y_gps, np.zeros_like(route.x_gps)], -1)
    rec.log("world/vehicle/path", rr.LineStrips3D([path_xyz.astype(np.float32)], colors=[[200, 60, 60]]), static=True)

    def on_batch(i, grid, L, sl):
        rec.set_time("batch", sequence=i)
        ax = np.stack([np.cos(pings.pitch[sl]) * np.cos(pings.yaw[sl]), np.cos(pings.pitch[sl]) * np.sin(pings.yaw[sl]),
                       np.sin(pings.pitch[sl])], -1)
        r = np.where(np.isfinite(pings.range_m[sl]), pings.range_m[sl], 0.0)[:, None]
        p0 = np.stack([pings.bx[sl], pings.by[sl], pings.bz[sl]], -1)
        rec.log("world/pings", rr.Points3D((p0 + r * ax).astype(np.float32), radii=0.03, colors=[[60, 60, 60]]))
        occ = occupied_points(grid, np.asarray(L), threshold=threshold)
        rec.log("world/grid/occupied", rr.Points3D(occ.astype(np.float32), radii=grid.resolution / 2,
                                                   colors=_colour(-occ[:, 2], lake.d_min, lake.d_max)))

    m = map_survey(lake, route, pings, scan, resolution=res, column_m=column_m, threshold=threshold, batch=2048,
                   on_batch=on_batch)
    verts, tris = terrain_mesh(m.grid, m.terrain)
    rec.log("world/terrain", rr.Mesh3D(vertex_positions=verts, triangle_indices=tris,
                                       vertex_colors=_colour(-verts[:, 2], lake.d_min, lake.d_max)), static=True)
    rec.flush()
    rec.disconnect()
    os.replace(tmp_rrd, rrd)

    lo_hi = (lake.d_min, lake.d_max)
    centre = np.array([lake.width / 2, lake.height / 2, -lake.d_max / 2])
    for ang in (0, 30, 50, 70, 90):
        for name, pts in (("raw", m.raw), ("grid", m.grid_points)):
            img = render_view(pts, ang, centre=centre, span=size * 1.1, depth_range=lo_hi)
            atomic_write(out / f"lake_{name}_{ang}.png", lambda tmp, img=img: img.save(tmp, format="PNG"))

    rs, gs = m.raw_stats, m.grid_stats
    result = {
        "raw_std_m": rs.std_mean_m, "grid_std_m": gs.std_mean_m,
        "raw_coverage_m2": rs.coverage_m2, "grid_coverage_m2": gs.coverage_m2,
        "std_reduction": 1.0 - gs.std_mean_m / rs.std_mean_m,
        "coverage_ratio": gs.coverage_m2 / rs.coverage_m2,
        "n_pings": int(len(route.t)), "n_pings_kept": int(m.keep.sum()),
        "n_raw_points": rs.n_points, "n_grid_points": gs.n_points,
        "lake_m": [lake.width, lake.height], "resolution_m": res, "column_m": column_m,
        "threshold": threshold, "seed": args.seed, "quick": bool(args.quick),
        "paper": {"raw_std_m": 0.7115, "grid_std_m": 0.464, "raw_coverage_m2": 231, "grid_coverage_m2": 135},
    }
    atomic_write(out / "lake_survey.json", lambda tmp: pathlib.Path(tmp).write_text(json.dumps(result, indent=2)))
    print("Table 4 (simulated lake; paper's values in brackets)")
    print(f"{'':28s} {'raw sonar data':>18s} {'grid map result':>18s}")
    print(f"{'depth std average (m)':28s} {rs.std_mean_m:11.4f} [0.7115] {gs.std_mean_m:11.4f} [0.464]")
    print(f"{'coverage (m^2)':28s} {rs.coverage_m2:11.1f} [231]    {gs.coverage_m2:11.1f} [135]")
    print(f"std reduction {100 * result['std_reduction']:.1f} % (bar: >= 35 %), coverage kept "
          f"{100 * result['coverage_ratio']:.1f} % of raw (bar: >= 85 %); {time.perf_counter() - t0:.1f} s")
    return result


if __name__ == "__main__":
    main()
