"""Benchmark of one fusion step (issue: camera layer, gate, filter, merge, rolling window).

A 640 x 480 depth frame (a synthetic room: a wall 3 m ahead, a box, the floor cut by the
voxel layer's obstacle heights) goes through Fig. 6's pre-processing, each stage timed on its
own with the pipeline's settings (:mod:`jaxfusion.indoor.defaults`): temporal down-sampling
(``keep_frame``), the voxel grid, statistical outlier removal (the exact grid k-NN search at the
default voxel slots, with how many points each of its tiers settled, and at ``SOR_SLOTS`` slots
against the old brute-force search, A/B alternated 3 times in this process).  Then one pipeline
step - rolling-window recentre, the voxel grid and outlier removal of the frame, voxel marking
and ray-trace clearing, the camera layer, 8 ultrasound beams through the A/B/C gate - and the
merge, on the frame cut to 20,000 points at 0.03 m (what replay does to a large frame), with
the default chain (voxel grid on, outlier removal off), the chain off, and the full Fig. 6
chain (voxel grid and outlier removal on).  Also a 100-step ``lax.scan`` with a frame every
step, default chain; and each stage of a step jitted and timed on its own
(:func:`stage_shares`: recentre, pre-processing, camera marking with Bresenham clearing and the
camera layer, ultrasound update, the gate as the gated update's extra time, filter, merge) with
its share of their sum, for the default and the full chain.  ``ms`` is the median wall time,
``cpu_ms`` the median process CPU time per call (all threads; the figure to compare on a shared
machine).  The last line is one JSON object ``{"ms_per_step": ..., "ms_per_step_no_preprocess":
..., "ms_per_step_scan": ..., "ms_temporal": ..., "ms_voxel_grid": ..., "ms_outlier_removal":
..., "ms_outlier_removal_bruteforce": ..., "ms_outlier_removal_grid": ...,
"cpu_ms_outlier_removal_bruteforce": [...], "cpu_ms_outlier_removal_grid": [...],
"knn_counts": {...}, "ms_per_step_outlier_removal": ..., "cpu_ms_per_step": ...,
"cpu_ms_per_step_outlier_removal": ..., "stage_share_pct": {...},
"stage_share_pct_outlier_removal": {...}, "stage_share_pct_cpu": {...},
"stage_share_pct_outlier_removal_cpu": {...}}`` (shares by wall and by CPU time; each share dict also splits
``preprocess`` into ``preprocess_voxel_grid`` and ``preprocess_outlier_removal``, the chain's
time less the voxel grid's alone) (``ms_outlier_removal``: the grid search at the
default slots; the ``_bruteforce`` / ``_grid`` pair at ``SOR_SLOTS``).

    python benchmarks/bench_step.py [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import last_line, machine, peak_rss_mib, table, timed

import jaxfusion as jf
from jaxfusion.core.update import batched_update
from jaxfusion.indoor import preprocess as cam
from jaxfusion.indoor import voxel_layer as vl
from jaxfusion.indoor.fusion import merge
from jaxfusion.indoor.gate import fused_update, neighbour_filter

FX = FY = 570.0
CX, CY = 319.5, 239.5
MAX_POINTS = 20_000
SOR_SLOTS = 4096  # voxel slots of the A/B of the outlier filter (the brute force is quadratic in them)


def cpu_ms(fn, *args, repeats: int = 5) -> float:
    """Median process CPU time (ms, all threads) of a warm, blocked call."""
    jax.block_until_ready(fn(*args))
    runs = []
    for _ in range(repeats):
        t = time.process_time()
        jax.block_until_ready(fn(*args))
        runs.append(time.process_time() - t)
    return statistics.median(runs) * 1e3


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


def stage_shares(params, state, obs, reps: int, label: str):
    """Each stage of one step (as :func:`jaxfusion.step` chains them) jitted and timed on its
    own, on the step's inputs: rows with each stage's ms and its share of their sum."""
    from jaxfusion.indoor.fusion import _move
    moved = jax.jit(lambda s, r: _move(params, s, r))(state, obs.robot)
    grid = moved.grid
    pre_j = jax.jit(lambda c, m: cam.preprocess_kernel(c, m, params.preprocess)[:2])
    pts, msk = pre_j(obs.cloud, obs.cloud_mask)
    # the voxel grid alone (the outlier filter's share is the chain's time less this)
    vg_only = dataclasses.replace(params.preprocess, outlier_removal=False)
    vg_j = jax.jit(lambda c, m: cam.preprocess_kernel(c, m, vg_only)[:2])
    mark_j = jax.jit(lambda v, p, m: vl.update_kernel(v, grid, p, m, obs.camera_pose, params.voxels)[0])
    vox = mark_j(moved.voxels, pts, msk)
    layer_j = jax.jit(lambda v: vl.camera_layer_kernel(v, params.voxels))
    cam_occ = layer_j(vox) == 254
    L = moved.us_logodds
    us_j = jax.jit(lambda b, L: batched_update(params.update, grid, params.model, b, L, chunk=params.chunk)[0])
    gated_j = jax.jit(lambda b, L, c: fused_update(params.update, grid, params.model, b, L, c, chunk=params.chunk)[0])
    filt_j = jax.jit(lambda L: neighbour_filter(jax.nn.sigmoid(L), params.threshold))
    merge_j = jax.jit(lambda lay, L, seen: merge(lay, L, seen, params.threshold).costmap)
    lay = layer_j(vox)
    stages = [
        ("rolling window recentre", jax.jit(lambda s, r: _move(params, s, r).us_logodds), (state, obs.robot)),
        ("Fig. 6 pre-processing of the frame", pre_j, (obs.cloud, obs.cloud_mask)),
        ("  of which the voxel grid", vg_j, (obs.cloud, obs.cloud_mask)),
        ("camera marking + Bresenham clearing", mark_j, (moved.voxels, pts, msk)),
        ("camera layer (voxel columns)", layer_j, (vox,)),
        ("ultrasound update, no gate", us_j, (obs.beams, L)),
        ("ultrasound update with the A/B/C gate", gated_j, (obs.beams, L, cam_occ)),
        ("4-neighbour filter", filt_j, (L,)),
        ("merge (filter included)", merge_j, (lay, L, moved.us_observed)),
    ]
    out = []
    for name, f, a in stages:
        comp, med, _ = timed(f, *a, repeats=reps)
        out.append(dict(stage=f"  {label}: {name}", points=None, compile_s=comp, ms=med * 1e3,
                        cpu_ms=cpu_ms(f, *a, repeats=reps)))
    def share(col):
        ms = {r["stage"].split(": ", 1)[1]: r[col] for r in out}
        gate_ms = max(ms["ultrasound update with the A/B/C gate"] - ms["ultrasound update, no gate"], 0.0)
        pre_ms = ms["Fig. 6 pre-processing of the frame"]
        vg_ms = pre_ms if not params.preprocess.outlier_removal else min(ms["  of which the voxel grid"], pre_ms)
        parts = {"recentre": ms["rolling window recentre"], "preprocess": pre_ms,
                 "camera_marking": ms["camera marking + Bresenham clearing"] + ms["camera layer (voxel columns)"],
                 "ultrasound": ms["ultrasound update, no gate"], "gate": gate_ms,
                 "filter": ms["4-neighbour filter"],
                 "merge": max(ms["merge (filter included)"] - ms["4-neighbour filter"], 0.0)}
        total = sum(parts.values())
        res = {k: round(100 * v / total, 1) for k, v in parts.items()}
        # the pre-processing's split (its two parts add up to its share)
        res["preprocess_voxel_grid"] = round(100 * vg_ms / total, 1)
        res["preprocess_outlier_removal"] = round(100 * (pre_ms - vg_ms) / total, 1)
        return res, total

    shares, total = share("ms")
    cpu_shares, _ = share("cpu_ms")  # the shares to read on a shared machine
    for r in out:
        key = r["stage"].split(": ", 1)[1]
        r["share_pct"] = None
        for k, name in (("preprocess", "Fig. 6 pre-processing of the frame"), ("recentre", "rolling window recentre"),
                        ("preprocess_voxel_grid", "  of which the voxel grid"),
                        ("camera_marking", "camera marking + Bresenham clearing"),
                        ("ultrasound", "ultrasound update, no gate")):
            if key == name:
                r["share_pct"] = shares[k]
    return out, shares, total, cpu_shares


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
    cell = cam.KNN_CELL_LEAVES * pp.leaf_size
    sor = jax.jit(lambda p, m: cam.statistical_outlier_removal_kernel(p, m, pp.mean_k, jnp.float32(pp.std_mul),
                                                                      256, cell)[0])
    brute = jax.jit(lambda p, m: cam.statistical_outlier_removal_kernel(p, m, pp.mean_k, jnp.float32(pp.std_mul))[0])
    comp_o, sor_s, _ = timed(sor, vpts, vmask, repeats=reps)  # the grid search at the default slots
    sor_cpu = cpu_ms(sor, vpts, vmask, repeats=reps)
    n_kept = int(np.asarray(sor(vpts, vmask)).sum())
    vvalid = vmask & jnp.all(jnp.isfinite(vpts), axis=-1)
    knn = jax.jit(lambda p, m: cam.grid_knn_mean_distance_kernel(p, m, pp.mean_k, cell, cap=cam.KNN_CAP)[1])
    counts = {k: int(v) for k, v in vars(knn(vpts, vvalid)).items()}
    # A/B at SOR_SLOTS voxels (the frame's first ones): the brute force (quadratic) against the
    # grid search, alternated 3 times, and whether they keep the same points
    spts, smask, _, _ = jax.jit(lambda p, m: cam.voxel_downsample_kernel(p, m, inv, SOR_SLOTS))(raw, raw_mask)
    same = bool(np.array_equal(np.asarray(brute(spts, smask)), np.asarray(sor(spts, smask))))
    ab = {"bruteforce": [], "grid": []}
    ab_wall = {"bruteforce": [], "grid": []}
    for _ in range(3):
        for name, f in (("bruteforce", brute), ("grid", sor)):
            ab[name].append(cpu_ms(f, spts, smask, repeats=3))
            ab_wall[name].append(timed(f, spts, smask, repeats=3)[1] * 1e3)
    comp_b = timed(brute, spts, smask, repeats=1)[0]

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
    step_cpu = cpu_ms(one_j, state, obs)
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
        dict(stage=f"Fig. 6 outlier removal k={pp.mean_k}, grid k-NN, {pp.max_voxels} slots", points=n_kept,
             compile_s=comp_o, ms=sor_s * 1e3, cpu_ms=sor_cpu),
        dict(stage=f"  outlier removal, brute force, {SOR_SLOTS} slots (A/B, 3x)", points=SOR_SLOTS,
             compile_s=comp_b, ms=statistics.median(ab_wall["bruteforce"]), cpu_ms=statistics.median(ab["bruteforce"])),
        dict(stage=f"  outlier removal, grid k-NN, {SOR_SLOTS} slots (A/B, 3x)", points=SOR_SLOTS,
             ms=statistics.median(ab_wall["grid"]), cpu_ms=statistics.median(ab["grid"])),
        dict(stage="old cut: 640x480 -> 20k voxels at 0.03 m", points=npre, compile_s=comp_pre, ms=pre_s * 1e3),
        dict(stage="step + merge, default chain (voxel grid)", points=npre, compile_s=comp_step, ms=step_s * 1e3,
             hz=1 / step_s, cpu_ms=step_cpu),
        dict(stage="step + merge, chain off", points=npre, compile_s=comp_off, ms=off_s * 1e3, hz=1 / off_s,
             cpu_ms=cpu_ms(off_j, state, obs)),
        dict(stage=f"{T}-step scan, per step", points=int(np.asarray(pmask).sum()), compile_s=comp_scan,
             ms=scan_s / T * 1e3, hz=T / scan_s),
    ]
    sh_rows, shares, sum_ms, cpu_sh = stage_shares(params, state, obs, reps, "default chain")
    on = jf.fusion_params(outlier_removal=True)
    on_state = jf.init_state(on, centre=(0.0, 0.0))
    sor_rows, sor_shares, sor_sum, sor_cpu_sh = stage_shares(on, on_state, obs, 3, "full chain (outlier removal on)")
    on_j = jax.jit(lambda s, o: one(s, o, on))
    comp_on, on_s, _ = timed(on_j, on_state, obs, repeats=3)
    on_cpu = cpu_ms(on_j, on_state, obs, repeats=3)
    rows += [dict(stage="step + merge, full chain (voxel grid + outlier removal)", points=npre,
                  compile_s=comp_on, ms=on_s * 1e3, hz=1 / on_s, cpu_ms=on_cpu)]
    rows += sh_rows + sor_rows
    print(f"machine: {machine()}")
    print(f"window {state.grid.shape[1]}x{state.grid.shape[0]} at 0.03 m, {params.voxels.z_voxels} z voxels; "
          f"{int(n_vox)} voxels at {pp.leaf_size} m from the frame ({int(n_over)} over the {pp.max_voxels} slots), "
          f"{n_kept} kept by the outlier filter; its k-NN tiers: {counts}; brute force and grid keep the same "
          f"points at {SOR_SLOTS} slots: {same}")
    print(table(rows, ["stage", "points", "compile_s", "ms", "cpu_ms", "hz", "share_pct"]))
    print(f"stage shares, default chain (% of the {sum_ms:.1f} ms the stages take alone): "
          + ", ".join(f"{k} {v}" for k, v in shares.items()))
    print(f"stage shares, full chain with outlier removal (% of {sor_sum:.1f} ms): "
          + ", ".join(f"{k} {v}" for k, v in sor_shares.items()))
    print("stage shares by CPU time, default chain: " + ", ".join(f"{k} {v}" for k, v in cpu_sh.items()))
    print("stage shares by CPU time, full chain: " + ", ".join(f"{k} {v}" for k, v in sor_cpu_sh.items()))
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    last_line({"ms_per_step": round(step_s * 1e3, 2), "ms_per_step_no_preprocess": round(off_s * 1e3, 2),
               "ms_per_step_scan": round(scan_s / T * 1e3, 2), "ms_temporal": round(temporal_s * 1e3, 3),
               "ms_voxel_grid": round(voxel_s * 1e3, 2), "ms_outlier_removal": round(sor_s * 1e3, 2),
               "ms_outlier_removal_bruteforce": round(statistics.median(ab_wall["bruteforce"]), 2),
               "ms_outlier_removal_grid": round(statistics.median(ab_wall["grid"]), 2),
               "cpu_ms_outlier_removal_bruteforce": [round(v, 1) for v in ab["bruteforce"]],
               "cpu_ms_outlier_removal_grid": [round(v, 1) for v in ab["grid"]],
               "outlier_removal_same_keep": same, "knn_counts": counts,
               "ms_per_step_outlier_removal": round(on_s * 1e3, 2), "cpu_ms_per_step": round(step_cpu, 2),
               "cpu_ms_per_step_outlier_removal": round(on_cpu, 2), "stage_share_pct": shares,
               "stage_share_pct_outlier_removal": sor_shares, "stage_share_pct_cpu": cpu_sh,
               "stage_share_pct_outlier_removal_cpu": sor_cpu_sh})


if __name__ == "__main__":
    main()
