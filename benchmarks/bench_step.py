"""Benchmark of one fusion step (issue: camera layer, gate, filter, merge, rolling window).

A 640 x 480 depth frame (a synthetic room: a wall 3 m ahead, a box, the floor cut by the
voxel layer's obstacle heights) goes through Fig. 6's pre-processing, each stage timed on its
own with the pipeline's settings (:mod:`jaxfusion.indoor.defaults`): temporal down-sampling
(``keep_frame``), the voxel grid, statistical outlier removal.  Then one pipeline step -
rolling-window recentre, the voxel grid and outlier removal of the frame, voxel marking and
ray-trace clearing, the camera layer, 8 ultrasound beams through the A/B/C gate - and the
merge, on the frame cut to 20,000 points at 0.03 m (what replay does to a large frame), with
the pre-processing on (the default) and off.  Also a 100-step ``lax.scan`` with a frame
every step, pre-processing on.  The last line is one JSON object ``{"ms_per_step": ...,
"ms_per_step_no_preprocess": ..., "ms_per_step_scan": ..., "ms_temporal": ..., "ms_voxel_grid": ...,
"ms_outlier_removal": ...}``.

    python benchmarks/bench_step.py [--quick]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import last_line, machine, peak_rss_mib, table, timed

import jaxfusion as jf
from jaxfusion.indoor import preprocess as cam

FX = FY = 570.0
CX, CY = 319.5, 239.5
MAX_POINTS = 20_000


def synthetic_depth(rng) -> np.ndarray:
    """Optical-frame depth (m) of a camera 0.5 m above the floor looking at a wall 3 m away."""
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    ray_y = (v - CY) / FY  # optical y points down
    wall = np.full((480, 640), 3.0)
    floor = np.where(ray_y > 1e-6, 0.5 / np.maximum(ray_y, 1e-6), np.inf)
    box = np.where((np.abs(u - 420) < 60) & (v > 200), 1.6, np.inf)
    d = np.minimum(np.minimum(wall, floor), box)
    d = d + rng.normal(0, 1.2e-3, d.shape) * d**2
    return d.astype(np.float32)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    params = jf.fusion_params()
    state = jf.init_state(params, centre=(0.0, 0.0))
    depth = synthetic_depth(rng)

    pp = params.preprocess
    reps = 3 if args.quick else 7
    raw, raw_mask = jax.jit(lambda d: cam.depth_to_points_kernel(d, FX, FY, CX, CY, 1))(jnp.asarray(depth))
    comp_t, temporal_s, _ = timed(jax.jit(lambda i: cam.keep_frame(i, 3)), jnp.arange(640), repeats=reps)
    inv = jnp.full(3, 1 / pp.leaf_size, jnp.float32)
    vox = jax.jit(lambda p, m: cam.voxel_downsample_kernel(p, m, inv, pp.max_voxels))
    comp_v, voxel_s, _ = timed(vox, raw, raw_mask, repeats=reps)
    vpts, vmask, n_vox, n_over = vox(raw, raw_mask)
    sor = jax.jit(lambda p, m: cam.statistical_outlier_removal_kernel(p, m, pp.mean_k, jnp.float32(pp.std_mul))[0])
    comp_o, sor_s, _ = timed(sor, vpts, vmask, repeats=reps)
    n_kept = int(np.asarray(sor(vpts, vmask)).sum())

    @jax.jit
    def preprocess(depth):  # the old path: the frame cut to MAX_POINTS at 0.03 m, no outlier removal
        pts, mask = cam.depth_to_points_kernel(depth, FX, FY, CX, CY, 1)
        return cam.voxel_downsample_kernel(pts, mask, jnp.full(3, 1 / 0.03, jnp.float32), MAX_POINTS)

    comp_pre, pre_s, _ = timed(preprocess, jnp.asarray(depth), repeats=reps)
    pts, pmask, _, _ = preprocess(jnp.asarray(depth))
    mounts = np.array([[0.2, 0.1 * i - 0.35, np.radians(-60 + 17 * i)] for i in range(8)])
    robot = np.array([0.05, 0.02, 0.0])
    beams = jf.beams_from_mounts(robot, mounts, rng.uniform(0.3, 2.9, 8), min_range=0.02, max_range=3.0,
                                 fov=np.radians(35))
    obs = jf.make_observation(robot, beams, np.asarray(pts), np.asarray(pmask), (robot[0], robot[1], 0.5, 0.0, 0.0))
    off = jf.fusion_params(voxel_grid=False, outlier_removal=False)

    def one(state, obs, p=params):
        s, info = jf.step(p, state, obs)
        return s, jf.merged(p, s).costmap

    one_j = jax.jit(one)
    comp_step, step_s, _ = timed(one_j, state, obs, repeats=5 if args.quick else 21)
    off_j = jax.jit(lambda s, o: one(s, o, off))
    comp_off, off_s, _ = timed(off_j, state, obs, repeats=5 if args.quick else 21)

    T = 20 if args.quick else 100
    stacked = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (T,) + a.shape), obs)
    poses = jnp.stack([jnp.linspace(0.0, 1.0, T), jnp.zeros(T), jnp.zeros(T)], axis=1)
    stacked = jf.Observation(robot=poses, beams=stacked.beams, cloud=stacked.cloud, cloud_mask=stacked.cloud_mask,
                             camera_pose=stacked.camera_pose, has_frame=stacked.has_frame)
    run_j = jax.jit(lambda s, o: jf.run(params, s, o)[0].us_logodds)
    comp_scan, scan_s, _ = timed(run_j, state, stacked, repeats=3)
    npre = int(np.asarray(pmask).sum())
    rows = [
        dict(stage="Fig. 6 temporal: keep_frame, 640 frames", points=640, compile_s=comp_t, ms=temporal_s * 1e3),
        dict(stage=f"Fig. 6 voxel grid {pp.leaf_size} m, 640x480", points=int(n_vox), compile_s=comp_v,
             ms=voxel_s * 1e3),
        dict(stage=f"Fig. 6 outlier removal k={pp.mean_k}, {pp.max_voxels} slots", points=n_kept, compile_s=comp_o,
             ms=sor_s * 1e3),
        dict(stage="old cut: 640x480 -> 20k voxels at 0.03 m", points=npre, compile_s=comp_pre, ms=pre_s * 1e3),
        dict(stage="step + merge, Fig. 6 chain on", points=npre, compile_s=comp_step, ms=step_s * 1e3, hz=1 / step_s),
        dict(stage="step + merge, chain off", points=npre, compile_s=comp_off, ms=off_s * 1e3, hz=1 / off_s),
        dict(stage=f"{T}-step scan, per step", points=int(np.asarray(pmask).sum()), compile_s=comp_scan,
             ms=scan_s / T * 1e3, hz=T / scan_s),
    ]
    print(f"machine: {machine()}")
    print(f"window {state.grid.shape[1]}x{state.grid.shape[0]} at 0.03 m, {params.voxels.z_voxels} z voxels; "
          f"{int(n_vox)} voxels at {pp.leaf_size} m from the frame ({int(n_over)} over the {pp.max_voxels} slots), "
          f"{n_kept} kept by the outlier filter")
    print(table(rows, ["stage", "points", "compile_s", "ms", "hz"]))
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    last_line({"ms_per_step": round(step_s * 1e3, 2), "ms_per_step_no_preprocess": round(off_s * 1e3, 2),
               "ms_per_step_scan": round(scan_s / T * 1e3, 2), "ms_temporal": round(temporal_s * 1e3, 3),
               "ms_voxel_grid": round(voxel_s * 1e3, 2), "ms_outlier_removal": round(sor_s * 1e3, 2)})


if __name__ == "__main__":
    main()
