"""The glass-pane experiment of Forouher et al., sections IV (scenarios 1-3, Figs. 8-10) and V
(failure cases), on the seeded indoor simulator: the library side of ``experiments/glass_panes.py``,
``jaxfusion demo`` and ``jaxfusion experiment glass_panes``.

Every scenario of :data:`jaxfusion.sim.scenarios.SCENARIO_NAMES` is simulated and mapped three
ways (:data:`KINDS`) on a fixed grid covering the room (:func:`run_scenario_maps`): **camera**
only, **ultrasound** only, and **fused** (the A/B/C gate, the 4-neighbour filter, the merge).
Each map is scored against the rasterised ground truth (:mod:`jaxfusion.eval.metrics`):
per-object detection, false-positive cells, and the pane's apparent width against its real
width (:func:`map_summary`).  On request (``kinds``, :data:`FORWARD_KINDS`) two more maps come from
the forward model of :mod:`jaxfusion.indoor.forward` (Thrun's maximum-likelihood map, started from
the ultrasound layer): ``forward`` (ultrasound only) and ``forward_fused`` (the camera's occupied
cells as fixed evidence); their metrics carry the solver's result codes, steps and
log-likelihoods under ``"forward"``.  :func:`run_experiment` runs the scenarios and writes, under its
``out_dir``:

* ``glass_panes_<scenario>_<kind>.png``: the map like Figs. 8-10 (ground truth grey, occupied
  yellow, unknown dark, the path, the last step's ultrasound cones, a 1 m grid);
* ``glass_panes.json``: every metric by scenario, map kind and object, with the settings;
* ``glass_panes_<scenario>.rrd``: a rerun recording: the fused costmap, camera layer and
  ultrasound layer every ``every`` steps, the robot pose, each step's cones coloured by gate
  case, the gate counts and the metrics of all three kinds as time series.

Settings (:data:`SETTINGS`): 0.1 s steps, a 0.03 m grid fixed over the room (not the default
rolling window: the metrics score the whole room), the project's two-Gaussian model of the
SRF08 (:class:`jaxfusion.ForouherGaussian`; the paper shows its shape, Fig. 3, but gives no
formula or numbers), the filter threshold and the Fig. 6 pre-processing of
:mod:`jaxfusion.indoor.defaults` (see :func:`kind_params`).  :func:`format_table` is the printed table, :func:`demo` what
``make demo`` shows (scenario 1 end to end).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import equinox as eqx
import jax
import numpy as np

from jaxfusion.core.models import ForouherGaussian, SensorModel
from jaxfusion.eval import metrics as M
from jaxfusion.indoor import camera_layer, voxel_layer_params
from jaxfusion.indoor import defaults as D
from jaxfusion.indoor.fusion import FusionParams, fusion_params, init_state, merged_jit
from jaxfusion.io.atomic import atomic_bytes
from jaxfusion.replay.driver import run_chunked
from jaxfusion.replay.timeline import observations_from_simlog
from jaxfusion.sim.scenarios import SCENARIO_NAMES, get_scenario, run_scenario

#: the map kinds: the camera layer alone, the ultrasound layer alone, and the gated fusion of both
KINDS = ("camera", "ultrasound", "fused")
#: the forward-model kinds (:mod:`jaxfusion.indoor.forward`, Thrun's maximum-likelihood map started
#: from the ultrasound layer): ultrasound only, and with the camera's occupied cells as fixed evidence
FORWARD_KINDS = ("forward", "forward_fused")
ALL_KINDS = KINDS + FORWARD_KINDS

#: the settings every map of the experiment uses (recorded in the JSON); ``prior`` is the
#: occupancy probability every cell starts from (:func:`jaxfusion.init_state`); the
#: resolution, the threshold and the pre-processing (``frame_every`` ... ``std_mul``) are the
#: pipeline's defaults (:mod:`jaxfusion.indoor.defaults`)
SETTINGS = {
    "resolution": D.RESOLUTION,
    "dt": 0.1,
    "threshold": D.THRESHOLD,
    "sigma_r": 0.04,
    "band_sigmas": 2.0,
    "min_obstacle_height": 0.05,
    "prior": 0.5,
    "every": 10,
    "forward_checkpoints": 4,
    "forward_orientation": "map",
    "forward_fallback": "auto",
    "frame_every": D.FRAME_EVERY,
    "voxel_grid": D.VOXEL_GRID,
    "leaf_size": D.LEAF_SIZE,
    "max_voxels": D.MAX_VOXELS,
    "outlier_removal": D.OUTLIER_REMOVAL,
    "mean_k": D.MEAN_K,
    "std_mul": D.STD_MUL,
}

#: the pre-processing keys of :data:`SETTINGS` (arguments of :func:`jaxfusion.fusion_params`)
PREPROCESS_KEYS = ("frame_every", "voxel_grid", "leaf_size", "max_voxels", "outlier_removal", "mean_k", "std_mul")


def kind_params(kind: str, settings: dict | None = None, model: SensorModel | None = None) -> FusionParams:
    """The :class:`FusionParams` of one map kind on a fixed (non-rolling) grid.

    The 4-neighbour filter's threshold is :data:`jaxfusion.indoor.defaults.THRESHOLD`, 0.9,
    measured on the seeded scenarios (the paper gives no number).  Case C beams (echoes the camera cannot explain) paint the whole 35 deg arc;
    away from the cone's axis the arc's cells reach only 0.6-0.9, and off a flat wall the arc
    bends away from it by ``R (1 - cos 17.5 deg)`` (5 cm at 1.1 m), so at 0.6 the arcs'
    ends are false positives: in scenario 2 they are 612 cells (3.3 % of the observed cells)
    at 0.6, 366 at 0.7, 212 at 0.8 and 106 (0.6 %) at 0.9.  Cells that repeated echoes
    saturate (0.97 under the 3.5 log-odds clamp) pass any of these thresholds, so the panes
    keep their detection (scenario 1: 0.985 at 0.6, 0.955 at 0.9).  These numbers were
    measured on the two-camera rig before the Fig. 6 chain was wired in.  A narrower angular
    model or a thinner marking band cut the false positives too, but cost more of the panes.

    Args:
        kind: one of :data:`KINDS`.
        settings: overrides of :data:`SETTINGS` (``resolution``, ``threshold``, ``prior``,
            ``sigma_r``, ``band_sigmas``, ``min_obstacle_height`` and :data:`PREPROCESS_KEYS`
            are used here).
        model: the ultrasound inverse model; None builds :class:`ForouherGaussian` from the
            settings' ``sigma_r`` and ``band_sigmas`` (a calibrated model, from
            :func:`calib.fit_inverse_model` or :func:`calib.model_from_params`, replaces it).

    Raises:
        ValueError: for an unknown kind or a model that is not a :class:`SensorModel`.
    """
    s = dict(SETTINGS, **(settings or {}))
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if model is not None and not isinstance(model, SensorModel):
        raise ValueError(f"model must be a SensorModel or None, got {type(model).__name__}")
    kw = {"camera": dict(use_ultrasound=False), "ultrasound": dict(use_camera=False), "fused": {}}[kind]
    if model is None:
        model = ForouherGaussian(sigma_r=s["sigma_r"], band_sigmas=s["band_sigmas"])
    vox = voxel_layer_params(min_obstacle_height=s["min_obstacle_height"])
    return fusion_params(resolution=s["resolution"], rolling=False, model=model, voxels=vox,
                         threshold=s["threshold"], prior=s["prior"], **{k: s[k] for k in PREPROCESS_KEYS}, **kw)


def _cone_radius(beams):
    r = np.asarray(beams.range, np.float64)
    return np.where(np.isposinf(r), np.asarray(beams.max_range), np.where(np.isneginf(r), np.asarray(beams.min_range), r))


def map_summary(m: dict, pane: str | None) -> dict:
    """The headline numbers of one map's metrics (:func:`jaxfusion.eval.map_metrics`): the
    pane's detection, the mean detection of the other objects, the false-positive cells and
    fraction and, with a pane, its apparent and real width (m)."""
    det = m["detection"]
    others = [v for k, v in det.items() if k != pane and np.isfinite(v)]
    out = {"pane_detection": det.get(pane, float("nan")) if pane else float("nan"),
           "other_detection": float(np.mean(others)) if others else float("nan"),
           "false_positive_cells": m["false_positive_cells"],
           "false_positive_fraction": m["false_positive_fraction"]}
    if pane:
        out.update(pane_width=m["pane_width"], pane_real_width=m["pane_real_width"])
    return out


#: the recording's metric panels: (entity under ``metrics/``, legend text, panel, y range)
_METRIC_SERIES = (("pane_detection", "pane found", "pane found (fraction)", (0.0, 1.05)),
                  ("other_detection", "other objects found", "other objects found (fraction)", (0.0, 1.05)),
                  ("false_positive_cells", "false positives", "false positives (cells)", None),
                  ("pane_width", "pane width", "pane width (m)", None))
#: line widths by kind, widest first drawn under the others, so equal series stay visible
_KIND_WIDTHS = {"camera": 5.0, "ultrasound": 3.5, "fused": 2.0, "forward": 3.0, "forward_fused": 1.5}


def _by_metric(summary: dict, kind: str) -> dict:
    """``{metric: {kind: value}}`` of one kind's :func:`map_summary` (the real width on its own)."""
    out = {k: {kind: v} for k, v in summary.items() if k not in ("pane_real_width", "false_positive_fraction")}
    if "pane_real_width" in summary:
        out["pane_width"]["real"] = summary["pane_real_width"]
    return out


def metric_panels(kinds, pane: bool = True) -> list:
    """The :class:`jaxfusion.viz.record.PlotPanel` list of a glass-pane recording: one panel per
    unit (fractions 0-1 for pane and other objects found, false-positive cells, the pane's width
    in metres), each map kind in its fixed colour, then the gate cases."""
    from jaxfusion.viz.record import GATE_PANEL, PlotPanel

    rows = [r for r in _METRIC_SERIES if pane or not r[0].startswith("pane")]
    return [PlotPanel(panel, (f"metrics/{key}/**",), rng) for key, _, panel, rng in rows] + [GATE_PANEL]


def _style_metrics(rec, kinds, pane: bool) -> None:
    from jaxfusion.viz.record import KIND_COLOURS

    for key, _, _, _ in _METRIC_SERIES:
        if not pane and key.startswith("pane"):
            continue
        for kind in kinds:
            rec.style_series(f"metrics/{key}/{kind}", kind, KIND_COLOURS[kind], width=_KIND_WIDTHS[kind])
        if key == "pane_width":
            rec.style_series(f"metrics/{key}/real", "real width", (150, 150, 150), width=1.0)


def open_recording(path, grid, truth, step_time, *, dt: float, kinds, pane: bool, recording_id: str):
    """The glass-pane recording (:class:`jaxfusion.viz.record.MapRecorder` with the metric panels
    of :func:`metric_panels` and each kind's colours), with every map unknown at step 0; returns
    it and each step's own time (:func:`jaxfusion.viz.record.distinct_times` of ``step_time``)."""
    from jaxfusion.viz.record import MapRecorder, default_blueprint, distinct_times  # rerun: imported when asked for

    plots = metric_panels(kinds, pane)
    extra = tuple((f"map/{k}", f"{k} map (Thrun's forward model)") for k in kinds if k in FORWARD_KINDS)
    blueprint = default_blueprint(grid.shape, plots, truth=truth is not None, extra_layers=extra) if extra else None
    rec = MapRecorder(path, grid, truth=truth, recording_id=recording_id, plots=plots, blueprint=blueprint)
    _style_metrics(rec, kinds, pane)
    times = distinct_times(step_time, dt)  # the sub-steps of one bin get times of their own
    rec.set_time(0, times[0])
    rec.log_unknown_maps()  # the map before the first reading
    return rec, times


def record_chunk(rec, kind: str, summary: dict, end: int, times, *, robot=None, beams=None, gate=None, maps=None):
    """One chunk of steps ending at ``end`` (exclusive) of map kind ``kind``: its
    :func:`map_summary` at the chunk's last step and, with ``gate`` (``(n, B)``, the chunk's
    steps), each step's robot pose, cones and gate counts (steps with readings only), and with
    ``maps`` (costmap, camera layer, ultrasound probability) the maps at the last step."""
    rec.set_time(end - 1, times[end - 1])
    rec.log_metrics(_by_metric(summary, kind))
    if gate is not None:
        first = end - gate.shape[0]
        # to the host once: indexing a device array per step and field dispatches a slice each
        robot, beams = np.asarray(robot), jax.tree_util.tree_map(np.asarray, beams)
        for k in range(first, end):
            rec.set_time(k, times[k])
            rec.log_pose(robot[k])
            b = jax.tree_util.tree_map(lambda x: x[k], beams)
            rec.log_beams(b.x, b.y, b.yaw, b.fov, _cone_radius(b), gate[k - first])
    if maps is not None:
        rec.set_time(end - 1, times[end - 1])
        rec.log_maps(*maps)


def forward_checkpoints(n_steps: int, every: int, n: int) -> tuple[int, ...]:
    """The chunk ends (multiples of ``every`` below ``n_steps``) at which a recording also fits
    the forward kinds, about ``n_steps * i / n`` for ``i = 1 .. n - 1`` (the fit at the log's end
    comes on top): so their metrics in the recording are time series, as the inverse kinds' are.

    Raises:
        ValueError: for ``n`` or ``every`` below 1 or a negative ``n_steps``.
    """
    if n < 1 or every < 1 or n_steps < 0:
        raise ValueError(f"n and every must be >= 1 and n_steps >= 0, got n={n!r}, every={every!r}, "
                         f"n_steps={n_steps!r}")
    ends = {min(n_steps, -(-(n_steps * i // n) // every) * every) for i in range(1, n)}
    return tuple(sorted(e for e in ends if 0 < e < n_steps))


#: the forward kinds' fallbacks for the cells the readings leave to the prior (``prior_decided``,
#: :data:`jaxfusion.indoor.defaults.FORWARD_FALLBACKS`): ``"auto"`` (default) ``"band"`` for
#: ``forward_fused`` where the camera holds cells and ``"inverse"`` otherwise
#: (:func:`jaxfusion.indoor.forward.fallback_for`, the reasons in :mod:`jaxfusion.indoor.defaults`);
#: ``"inverse"`` the inverse-model map's state in every such cell, ``"band"`` only within the
#: inverse model's range band of a surface the readings decided (the rest free, not known:
#: scenario 2's pane no longer widens past its free end, but ultrasound only the foot's corner
#: cells 4-5 cells from the decided pane and wall are left unknown), ``"prior"`` none (free, not known)
FORWARD_FALLBACKS = D.FORWARD_FALLBACKS


def _fallback(kind: str, s: dict, inverse: dict):
    """The inverse-model map whose occupied cells a forward kind's ``prior_decided`` cells take
    (unless ``s["forward_fallback"]`` is ``"prior"``: None): the ultrasound layer for
    ``forward``, the gate's fused map for ``forward_fused`` (:func:`run_scenario_maps` builds it
    whenever ``forward_fused`` is asked for).  Which of those cells take it is
    :func:`jaxfusion.indoor.forward.resolve_fallback`'s."""
    if s["forward_fallback"] == "prior":
        return None
    if kind == "forward_fused":
        if "fused_occupied" not in inverse:
            raise ValueError("forward_fused's inverse fallback needs the gate's fused map, which was not built")
        return inverse["fused_occupied"]
    return inverse["ultrasound_occupied"]


def _fallback_args(kind: str, s: dict, inverse: dict, camera_occupied, model: SensorModel | None, max_range: float):
    """``(name, fallback_occupied, fallback_reach)`` of a forward kind's fit
    (:func:`jaxfusion.indoor.forward.resolve_fallback` on the ultrasound inverse model, ``auto``
    resolved on the camera cells ``forward_fused`` holds fixed)."""
    from jaxfusion.indoor.forward import resolve_fallback

    return resolve_fallback(s["forward_fallback"], camera_occupied if kind == "forward_fused" else None,
                            _fallback(kind, s, inverse), kind_params("ultrasound", s, model).model, max_range,
                            s["resolution"])


def run_scenario_maps(name: str, seed: int = 0, *, settings: dict | None = None, recording=None,
                      figures_dir=None, verbose: bool = False, model: SensorModel | None = None,
                      kinds: tuple[str, ...] = KINDS, forward_model=None) -> dict:
    """Map one scenario three ways; optionally record it and draw the figures.

    Args:
        name: a scenario of :data:`SCENARIO_NAMES`.
        seed: the simulator's seed.
        settings: overrides of :data:`SETTINGS`.
        model: the ultrasound inverse model of every kind (see :func:`kind_params`).
        forward_model: the :class:`jaxfusion.indoor.forward.ForwardModel` of the forward kinds
            (None: :func:`jaxfusion.indoor.forward.forward_model`'s defaults).
        kinds: the map kinds to build, a subset of :data:`ALL_KINDS` (a forward kind brings the
            inverse kinds it starts from; figures are drawn for the
            kinds built; a recording's gate cases and cones come with ``"fused"``).
        recording: a ``.rrd`` path to write (None: no recording).
        figures_dir: a folder for the PNG figures (None: none).

    Returns:
        ``{"metrics": {kind: map_metrics}, "summary": {kind: headline numbers},
        "maps": {kind: {"occupied", "known", "costmap", "camera_layer", "us_prob"}} (NumPy),
        "grid", "truth", "log", "files": [paths], "seconds"}``.
    """
    t0 = time.perf_counter()
    kinds = tuple(kinds)
    if not kinds or any(k not in ALL_KINDS for k in kinds):
        raise ValueError(f"kinds must be a non-empty subset of {ALL_KINDS}, got {kinds!r}")
    fwd = tuple(k for k in kinds if k in FORWARD_KINDS)
    s = dict(SETTINGS, **(settings or {}))
    if fwd:  # a bad setting fails here, before the simulation
        from jaxfusion.indoor.forward import fallback_for

        fallback_for(s["forward_fallback"])
    # forward_fused needs the camera layer, and under any fallback but "prior" the gate's fused map
    # (its prior-decided cells take that map's state, whichever kinds were asked for)
    need = ({"ultrasound"} if fwd else set()) | ({"camera"} if "forward_fused" in fwd else set()) | (
        {"fused"} if "forward_fused" in fwd and s["forward_fallback"] != "prior" else set())
    kinds = tuple(k for k in KINDS if k in kinds or k in need)
    sc = get_scenario(name)
    log = run_scenario(name, seed)
    obs, info = observations_from_simlog(log, dt=s["dt"], frame_every=s["frame_every"])
    grid = sc.grid(s["resolution"])
    truth = M.ground_truth(log.world, grid)
    truth_any = truth.any
    every = int(s["every"])
    beams = obs.beams
    robot = np.asarray(obs.robot)
    step_time = np.asarray(info.step_time)
    rec = None
    if recording:
        rec, step_time = open_recording(recording, grid, truth_any, step_time, dt=s["dt"], kinds=kinds + fwd,
                                        pane=sc.pane is not None, recording_id=f"glass_panes_{name}_{seed}")
    out = {"metrics": {}, "summary": {}, "maps": {}, "grid": grid, "truth": truth, "log": log, "files": []}
    n_steps = int(step_time.shape[0])
    # with a recording, the forward kinds are also fitted at checkpoints over the log (the
    # readings so far, from the inverse maps then), so their metrics are time series too
    chk_at = forward_checkpoints(n_steps, every, int(s["forward_checkpoints"])) if rec is not None and fwd else ()
    snaps = {}  # chunk end -> (ultrasound probability, camera occupied) at the checkpoints
    try:
        # The camera kind's voxel layer is the fused run's: the camera update never reads the
        # ultrasound layer and this grid does not roll, and the camera kind's beams (all NaN)
        # leave the ultrasound layer at its start.  So with both kinds asked for, the camera map
        # is merged from the fused run's state with the ultrasound layer at its start, under the
        # camera kind's params: the same maps, one compiled scan and one pass over the log fewer.
        derived = {"fused": ("camera",)} if "camera" in kinds and "fused" in kinds else {}
        scanned = tuple(k for k in kinds if not any(k in d for d in derived.values()))
        for kind in scanned:
            params = kind_params(kind, s, model)
            start = init_state(params, grid=grid)
            views = ((kind, params),) + tuple((k, kind_params(k, s, model)) for k in derived.get(kind, ()))
            last = {}
            for end, state, infos in run_chunked(params, start, obs, every):
                for vkind, vparams in views:
                    vstate = state if vkind == kind else eqx.tree_at(
                        lambda t: (t.us_logodds, t.us_observed), state, (start.us_logodds, start.us_observed))
                    mm = merged_jit(vparams, vstate)
                    occ, known = np.asarray(mm.occupied), np.asarray(mm.known)
                    metrics = M.map_metrics(occ, known, truth, pane=sc.pane)
                    if vkind in ("ultrasound", "camera", "fused") and end in chk_at:
                        snaps.setdefault(end, {})[vkind] = occ if vkind == "camera" else np.asarray(mm.us_prob)
                        snaps[end][f"{vkind}_occupied"] = occ
                    if rec is not None:
                        record_chunk(rec, vkind, map_summary(metrics, sc.pane), end, step_time, robot=robot,
                                     beams=beams, gate=np.asarray(infos.gate) if vkind == "fused" else None,
                                     maps=None if vkind != "fused" else (
                                         np.asarray(mm.costmap), np.asarray(camera_layer(vstate.voxels, vparams.voxels)),
                                         np.asarray(mm.us_prob)))
                    last[vkind] = (vparams, vstate, mm, occ, known, metrics)
            for vkind, (vparams, vstate, mm, occ, known, metrics) in last.items():
                out["metrics"][vkind] = metrics
                out["summary"][vkind] = map_summary(metrics, sc.pane)
                out["maps"][vkind] = {"occupied": occ, "known": known, "costmap": np.asarray(mm.costmap),
                                      "camera_layer": np.asarray(camera_layer(vstate.voxels, vparams.voxels)),
                                      "us_prob": np.asarray(mm.us_prob)}
                if verbose:
                    print(f"  {name} {vkind}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for part in ("metrics", "summary", "maps"):  # in the order of KINDS, as before
            out[part] = {k: out[part][k] for k in kinds}
        rmax = float(np.nanmax(np.asarray(beams.max_range))) if fwd else None
        for kind in fwd:
            from jaxfusion.indoor.forward import forward_map

            for end in sorted(snaps):  # the checkpoints before the log's end
                part = jax.tree_util.tree_map(lambda a: a[:end], beams)  # noqa: B023
                cam_occ = snaps[end].get("camera") if kind == "forward_fused" else None
                _, fb_occ, reach = _fallback_args(kind, s, snaps[end], cam_occ, model, rmax)
                fit = forward_map(grid, part, snaps[end]["ultrasound"], camera_occupied=cam_occ, model=forward_model,
                                  orientation=s["forward_orientation"], fallback_occupied=fb_occ, fallback_reach=reach)
                occ, known = np.asarray(fit.occupied), np.asarray(fit.known)
                record_chunk(rec, kind, map_summary(M.map_metrics(occ, known, truth, pane=sc.pane), sc.pane), end,
                             step_time)
                rec.log_layer(f"map/{kind}", np.where(known, np.where(occ, 254, 0), 255).astype(np.uint8))
            cam_occ = out["maps"]["camera"]["occupied"] if kind == "forward_fused" else None
            inv = {f"{k}_occupied": v["occupied"] for k, v in out["maps"].items()}
            fb, fb_occ, reach = _fallback_args(kind, s, inv, cam_occ, model, rmax)
            fit = forward_map(grid, beams, out["maps"]["ultrasound"]["us_prob"], camera_occupied=cam_occ,
                              model=forward_model, orientation=s["forward_orientation"], fallback_occupied=fb_occ,
                              fallback_reach=reach)
            occ, known = np.asarray(fit.occupied), np.asarray(fit.known)
            metrics = M.map_metrics(occ, known, truth, pane=sc.pane)
            metrics["forward"] = {"result": list(fit.result), "steps": list(fit.steps),
                                  "log_likelihood": list(fit.log_likelihood), "seconds": fit.seconds,
                                  "prior_decided_cells": int(np.asarray(fit.prior_decided).sum()),
                                  "fallback": fb, "fallback_reach": reach}
            out["metrics"][kind] = metrics
            out["summary"][kind] = map_summary(metrics, sc.pane)
            out["maps"][kind] = {"occupied": occ, "known": known, "us_prob": np.asarray(fit.prob)}
            if rec is not None:  # the fitted map and its metrics at the log's last step
                end = n_steps
                record_chunk(rec, kind, out["summary"][kind], end, step_time)
                rec.log_layer(f"map/{kind}", np.where(known, np.where(occ, 254, 0), 255).astype(np.uint8))
            if verbose:
                print(f"  {name} {kind}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        kinds = kinds + fwd
    except BaseException:
        if rec is not None:
            rec.__exit__(*sys.exc_info())
        raise
    if rec is not None:
        out["files"].append(rec.close())
    if figures_dir is not None:
        from jaxfusion.viz.png import cone_polygon, write_map_png

        last = jax.tree_util.tree_map(lambda x: np.asarray(x[-1]), beams)
        r = _cone_radius(last)
        cones = [cone_polygon(*v) for v in zip(last.x, last.y, last.yaw, last.fov, r) if np.isfinite(v[-1])]
        for kind in kinds:
            m = out["maps"][kind]
            sm = out["summary"][kind]
            title = (f"{name} (seed {seed}), {kind}: pane detection {sm['pane_detection']:.2f}, "
                     f"false positives {sm['false_positive_cells']}")
            path = pathlib.Path(figures_dir) / f"glass_panes_{name}_{kind}.png"
            out["files"].append(write_map_png(path, grid, m["occupied"], known=m["known"], truth=truth_any,
                                              trajectory=robot, cones=cones, title=title))
    out["seconds"] = time.perf_counter() - t0
    return out


def format_table(results: dict) -> str:
    """The printed table: one row per scenario and map kind."""
    head = (f"{'scenario':<17}{'kind':<14}{'pane det':>9}{'other det':>10}{'FP cells':>9}{'FP frac':>9}"
            f"{'pane width':>11}{'real':>6}")
    lines = [head, "-" * len(head)]
    for name, res in results.items():
        for kind in (k for k in ALL_KINDS if k in res["summary"]):
            s = res["summary"][kind]
            w = f"{s['pane_width']:>11.2f}{s['pane_real_width']:>6.2f}" if "pane_width" in s else f"{'-':>11}{'-':>6}"
            lines.append(f"{name:<17}{kind:<14}{s['pane_detection']:>9.3f}{s['other_detection']:>10.3f}"
                         f"{s['false_positive_cells']:>9d}{s['false_positive_fraction']:>9.4f}{w}")
    return "\n".join(lines)


def _json_safe(v):
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def _write_json(path: pathlib.Path, data) -> str:
    """Write ``data`` as JSON atomically; returns the path."""
    return str(atomic_bytes(path, json.dumps(data, indent=1, sort_keys=True).encode()))


def run_experiment(out_dir="out", scenarios=None, seed: int = 0, record: bool = True, figures: bool = True,
                   settings: dict | None = None, verbose: bool = False, kinds: tuple[str, ...] = KINDS) -> dict:
    """Run the experiment (see the module docs) and write its files under ``out_dir``.

    Returns:
        ``{"results": {scenario: run_scenario_maps output}, "json": path, "files": [paths],
        "table": str, "seconds": float}``.

    Raises:
        ValueError: for an unknown scenario.
    """
    t0 = time.perf_counter()
    names = tuple(SCENARIO_NAMES if scenarios is None else scenarios)
    for n in names:
        if n not in SCENARIO_NAMES:
            raise ValueError(f"scenarios must be among {SCENARIO_NAMES}, got {n!r}")
    out = pathlib.Path(out_dir)
    s = dict(SETTINGS, **(settings or {}))
    results, files = {}, []
    for n in names:
        res = run_scenario_maps(n, seed, settings=s, recording=out / f"glass_panes_{n}.rrd" if record else None,
                                figures_dir=out if figures else None, verbose=verbose, kinds=kinds)
        results[n] = res
        files += res["files"]
    kinds = tuple(k for k in ALL_KINDS if k in kinds or (k in KINDS and any(f in kinds for f in FORWARD_KINDS)))
    data = {"seed": seed, "settings": s, "kinds": list(kinds),
            "scenarios": {n: {"description": get_scenario(n).description, "pane": get_scenario(n).pane,
                              "seconds": r["seconds"],
                              "metrics": {k: _json_safe(r["metrics"][k]) for k in r["metrics"]},
                              "summary": {k: _json_safe(r["summary"][k]) for k in r["summary"]}}
                          for n, r in results.items()}}
    jpath = _write_json(out / "glass_panes.json", data)
    return {"results": results, "json": jpath, "files": files + [jpath], "table": format_table(results),
            "seconds": time.perf_counter() - t0}


#: the headline numbers whose range over seeds :func:`run_seeds` reports
SEED_METRICS = ("pane_detection", "other_detection", "false_positive_cells", "pane_width")


def run_seeds(out_dir="out", scenarios=None, seeds=(0, 1, 2, 3), *, kinds: tuple[str, ...] = KINDS,
              settings: dict | None = None, verbose: bool = False) -> dict:
    """The scenarios mapped on each of ``seeds`` (no figures or recordings): each seed's
    :func:`map_summary` by scenario and kind, and the range (min, max) over the seeds of
    :data:`SEED_METRICS`; writes ``glass_panes_seeds.json`` under ``out_dir``.

    Returns:
        ``{"per_seed": {seed: {scenario: {kind: summary}}}, "ranges": {scenario: {kind:
        {metric: [min, max]}}}, "table": str, "json": path, "seconds": float}``.

    Raises:
        ValueError: for an unknown scenario or an empty or repeated list of seeds.
    """
    t0 = time.perf_counter()
    seeds = [int(v) for v in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct ints, got {seeds!r}")
    names = tuple(SCENARIO_NAMES if scenarios is None else scenarios)
    for n in names:
        if n not in SCENARIO_NAMES:
            raise ValueError(f"scenarios must be among {SCENARIO_NAMES}, got {n!r}")
    s = dict(SETTINGS, **(settings or {}))
    per = {}
    for seed in seeds:
        per[seed] = {}
        for n in names:
            res = run_scenario_maps(n, seed, settings=s, verbose=verbose, kinds=kinds)
            per[seed][n] = {k: _json_safe(v) for k, v in res["summary"].items()}
            if "forward" in res["metrics"] or "forward_fused" in res["metrics"]:
                for k in FORWARD_KINDS:
                    if k in res["metrics"]:
                        per[seed][n][k]["fit"] = _json_safe(res["metrics"][k]["forward"])
    ranges = {}
    for n in names:
        ranges[n] = {}
        for k in per[seeds[0]][n]:
            ranges[n][k] = {}
            for m in SEED_METRICS:
                vals = [per[sd][n][k].get(m) for sd in seeds]
                vals = [v for v in vals if v is not None]
                if vals:
                    ranges[n][k][m] = [min(vals), max(vals)]
    jpath = _write_json(pathlib.Path(out_dir) / "glass_panes_seeds.json",
                        {"seeds": seeds, "settings": s, "per_seed": {str(k): v for k, v in per.items()}, "ranges": ranges})
    return {"per_seed": per, "ranges": ranges, "table": format_seed_table(ranges, seeds), "json": jpath,
            "seconds": time.perf_counter() - t0}


def format_seed_table(ranges: dict, seeds) -> str:
    """The printed table of :func:`run_seeds`: per scenario and kind, ``min-max`` over the seeds."""
    head = (f"{'scenario':<17}{'kind':<14}{'pane det':>13}{'other det':>13}{'FP cells':>11}{'pane width':>13}"
            f"   seeds {','.join(map(str, seeds))}")
    lines = [head, "-" * len(head)]

    def rng(r, m, fmt):
        if m not in r:
            return "-"
        lo, hi = r[m]
        return f"{lo:{fmt}}-{hi:{fmt}}"

    for n, by_kind in ranges.items():
        for k in (k for k in ALL_KINDS if k in by_kind):
            r = by_kind[k]
            lines.append(f"{n:<17}{k:<14}{rng(r, 'pane_detection', '.2f'):>13}{rng(r, 'other_detection', '.2f'):>13}"
                         f"{rng(r, 'false_positive_cells', 'd'):>11}{rng(r, 'pane_width', '.2f'):>13}")
    return "\n".join(lines)


def demo(out_dir="out") -> dict:
    """Scenario 1 end to end: prints the table, writes the PNGs, the JSON and the ``.rrd``,
    and says where they are and how to open them."""
    res = run_experiment(out_dir, scenarios=("scenario1",), seed=0)
    print(res["table"])
    print(f"\nscenario 1 in {res['seconds']:.1f} s; wrote:")
    for f in res["files"]:
        print(f"  {f}")
    rrd = pathlib.Path(out_dir) / "glass_panes_scenario1.rrd"
    print(f"open the recording with:  rerun {rrd}")
    return res


__all__ = ["KINDS", "FORWARD_KINDS", "ALL_KINDS", "SETTINGS", "PREPROCESS_KEYS", "kind_params", "map_summary",
           "metric_panels", "open_recording", "record_chunk", "run_scenario_maps", "format_table", "run_experiment",
           "SEED_METRICS", "run_seeds", "format_seed_table",
           "demo"]
