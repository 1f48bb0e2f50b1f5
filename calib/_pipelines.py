"""The calibration pipelines: fit each sensor model on its seeded calibration run, print the
fit, and check that the calibrated model maps no worse than the default one.

What ``experiments/calibrate_sensors.py``, ``jaxfusion calibrate`` and ``jaxfusion experiment
calibrate_sensors`` run (the script's docstring says what each step shows):

* :func:`calibrate_srf08`: the beam-mixture range model of every sensor of a simulated SRF08
  array (BFGS), true against fitted values;
* :func:`calibrate_inverse`: the inverse model of Forouher et al. (:class:`jaxfusion.ForouherGaussian`)
  for the glass-pane robot, fitted to the empirical occupancy of its office run (Levenberg-Marquardt);
* :func:`calibrate_underwater`: absorption and reflection coefficients of an 881L-like sonar
  (Lee et al., Table 2) from simulated echo intensities;
* :func:`no_worse`: the rule "calibrated no worse"; :func:`glass_pane` and
  :func:`office_holdout` apply it to the glass-pane scenarios and to a held-out office run;
* :func:`pioneer`: the real 8-sonar Pioneer log against Udacity's reference map;
* :func:`run_calibration`: all of the above, and the calibration JSON the mapping pipeline
  loads (:func:`calib.load_params`).

Each pipeline prints its report on stdout as it goes and returns its results.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

import jaxfusion as jf
from jaxfusion.eval import glass_panes as G
from jaxfusion.eval import metrics as M
from jaxfusion.replay.timeline import observations_from_simlog

from ._beam_mixture import fit_range_model, range_data_from_simlog, segments_from_world
from ._inverse import fit_inverse_model, occupancy_table
from ._params_io import model_to_params, save_params
from ._pioneer import (
    BEAM_WIDTH_RAD,
    ReferenceMap,
    class_agreement,
    occupied_iou,
    pioneer_grid,
    read_pioneer,
    reference_map,
    udacity_reference_map,
)
from ._pioneer import MAX_RANGE_M as PIONEER_MAX_RANGE_M
from ._scenes import (
    echo_intensity_log,
    office_calibration_log,
    office_grid,
    office_holdout_route,
    office_route,
    srf08_calibration_log,
)
from ._underwater import fit_absorption, nearest_materials


def _fmt(v, e, scale=1.0, digits=4):
    e_s = "nan" if e is None or not np.isfinite(e) else f"{e * scale:.{digits}f}"
    return f"{v * scale:.{digits}f} +/- {e_s}"


def calibrate_srf08(quick: bool, seed: int = 1):
    """The beam-mixture range model of every sensor of a simulated 8-sensor SRF08 array
    (:func:`calib.srf08_calibration_log`: 35 deg opening angle, 2 cm range noise, range scale
    1.02 and bias 3 cm; 60 s with ``quick``, else 120 s), fitted at once (BFGS); prints true
    against fitted values with standard errors.

    Returns:
        ``(SimLog, FitResult, truth)``: the run, the fit (one row per sensor) and the true
        values by name (``fov`` in rad, ``sigma``, ``scale``, ``bias``).
    """
    truth = dict(fov=math.radians(35.0), sigma=0.02, scale=1.02, bias=0.03)
    log = srf08_calibration_log(fov=truth["fov"], range_noise=truth["sigma"], scale=truth["scale"],
                                bias=truth["bias"], duration=60.0 if quick else 120.0, seed=seed)
    data = range_data_from_simlog(log)
    fit = fit_range_model(data, segments_from_world(log.world))
    print(f"\n== SRF08 range model: {log.us_range.size} readings, {data.n_sensors} sensors (BFGS, vmap) ==")
    print(f"{'parameter':<10} {'true':>10} | " + " | ".join(f"sensor {i}".ljust(22) for i in range(data.n_sensors)))
    scale = {"fov": 180 / math.pi}
    for name in ("fov", "sigma", "scale", "bias"):
        s = scale.get(name, 1.0)
        vals = " | ".join(_fmt(v, e, s).ljust(22) for v, e in zip(fit.value(name), fit.error(name)))
        print(f"{name + (' deg' if name == 'fov' else ''):<10} {truth[name] * s:>10.4f} | {vals}")
    print("weights (hit/short/max/rand), sensor 0:",
          " ".join(f"{fit.value(n)[0]:.4f}" for n in ("w_hit", "w_short", "w_max", "w_rand")))
    print("solver:", ", ".join(f"{m} ({s} steps)" for m, s in zip(fit.messages(), np.asarray(fit.steps))))
    return log, fit, truth


def calibrate_inverse(fov: float, quick: bool, seed: int = 11):
    """The inverse model of Forouher et al. for the glass-pane robot, fitted on its own
    calibration run (:func:`calib.office_calibration_log`: the Fig. 5 array through an office with the
    scenarios' kinds of surface in another layout), with the opening angle ``fov`` (rad) that
    the range fit found.  Returns ``(InverseFit, fov)``."""
    fov = float(fov)
    log = office_calibration_log(duration=None if quick else 2 * office_route().duration, seed=seed)
    p, us = log.us_pose_true, log.ultrasound
    beams = jf.make_beams(p[:, 0], p[:, 1], p[:, 2], log.us_range, min_range=us.min_range,
                          max_range=us.max_range, fov=fov)
    grid = office_grid()
    table = occupancy_table(grid, M.ground_truth(log.world, grid).any, beams, d_min=-0.9, d_max=0.12)
    inv = fit_inverse_model(table, jf.ForouherGaussian())
    print(f"\n== ForouherGaussian inverse model from empirical occupancy (LM): the glass-pane robot's "
          f"{log.us_range.size} readings in the office run ==")
    default = jf.ForouherGaussian()
    for n, (lo, hi), v, e in zip(inv.fit.names, inv.fit.bounds, np.asarray(inv.fit.params), np.asarray(inv.fit.stderr)):
        side = {1: "upper", -1: "lower"}.get(int(inv.fit.pinned(n)))
        shown = f"{float(v):.4f} at its {side} bound (not identified)" if side else _fmt(float(v), float(e))
        print(f"{n:<17} default {float(getattr(default, n)):8.4f}   bounds ({lo:g}, {hi:.4g})   fitted {shown}")
    print("solver:", inv.fit.messages()[0], f"({int(inv.fit.steps)} steps)")
    if inv.fit.notes()[0]:
        print("at a bound:", inv.fit.notes()[0])
    return inv, fov


def calibrate_underwater(quick: bool):
    """Absorption (dB/m) and reflection coefficients of an 881L-like pencil-beam sonar, fitted
    to simulated echo intensities over Table 2 bottoms of Lee et al.
    (:func:`calib.echo_intensity_log`, 0.2 dB/m; 2000 pings with ``quick``, else 4000);
    prints them beside the truth, the paper's 0.2 dB/m and the nearest Table 2 materials.

    Returns:
        The :class:`FitResult` (``absorption_db_per_m``, then ``C_<material>``).
    """
    log = echo_intensity_log(n=2000 if quick else 4000, absorption_db_per_m=0.2, seed=3)
    fit = fit_absorption(log.range, log.intensity, log.material, materials=log.materials,
                         source_level=log.source_level)
    print(f"\n== 881L underwater: {log.range.size} pings, absorption and reflection (LM, log domain) ==")
    print(f"absorption dB/m  true {log.absorption_db_per_m:.4f}  fitted {_fmt(fit.value('absorption_db_per_m'), fit.error('absorption_db_per_m'))}"
          f"  (paper: 0.2 dB/m at 675 kHz, 0.6 at 1000 kHz)")
    for name, c in zip(log.materials, log.reflection):
        v, e = fit.value(f"C_{name}"), fit.error(f"C_{name}")
        near = ", ".join(f"{n} {cc:+.2f}" for n, cc in nearest_materials(float(v)))
        print(f"C {name:<10} true {c:.4f}  fitted {_fmt(v, e)}  (Table 2 nearest: {near})")
    print("solver:", fit.messages()[0], f"({int(fit.steps)} steps)")
    return fit


#: one grid cell of the glass-pane maps (m): a width error may grow by this much and still count as no worse
WIDTH_TOLERANCE_M = 0.03
#: detection fractions may drop by this much and still count as no worse (rounding only)
DETECTION_TOLERANCE = 0.005


def no_worse(default: dict, calibrated: dict) -> list[str]:
    """The rule for "calibrated no worse" on one map kind of one scenario, as printed.

    Calibrated is no worse when (1) the pane's detection and (2) the mean detection of the other
    objects are not lower by more than :data:`DETECTION_TOLERANCE`, (3) the false-positive
    cells are not more, and (4) the pane's width error ``|apparent - real|`` is not larger by
    more than one cell (:data:`WIDTH_TOLERANCE_M`).

    Args:
        default, calibrated: :func:`jaxfusion.eval.glass_panes.map_summary` dicts of the two maps.

    Returns:
        One line per broken condition (empty: no worse).
    """
    bad = []
    for key, what in (("pane_detection", "pane detection"), ("other_detection", "other-object detection")):
        d, c = default[key], calibrated[key]
        if np.isfinite(d) and (not np.isfinite(c) or c < d - DETECTION_TOLERANCE):
            bad.append(f"{what} {c:.3f} < {d:.3f}")
    if calibrated["false_positive_cells"] > default["false_positive_cells"]:
        bad.append(f"false positives {calibrated['false_positive_cells']} > {default['false_positive_cells']}")
    ed = abs(default["pane_width"] - default["pane_real_width"])
    ec = abs(calibrated["pane_width"] - calibrated["pane_real_width"])
    if not ec <= ed + WIDTH_TOLERANCE_M:
        bad.append(f"pane width error {ec:.2f} m > {ed:.2f} m + {WIDTH_TOLERANCE_M:.2f}")
    return bad


#: the map kind the claim "calibrated no worse" is made for (the system's output)
CLAIM_KIND = "fused"


def _row(label: str, kind: str, tag: str, sm: dict) -> str:
    return (f"{label:<16} {kind:<11} {tag:<11} {sm['pane_detection']:>8.3f} {sm['other_detection']:>9.3f} "
            f"{sm['false_positive_cells']:>8d} {sm['false_positive_fraction']:>8.4f} "
            f"{sm['pane_width']:>10.2f} {sm['pane_real_width']:>5.2f}")


_HEADER = (f"{'map':<16} {'kind':<11} {'model':<11} {'pane det':>8} {'other det':>9} {'FP cells':>8} "
           f"{'FP frac':>8} {'pane width':>10} {'real':>5}")


def glass_pane(model_cal, quick: bool, seeds=(0,)):
    """The glass-pane scenarios 1 and 2 of Forouher et al. mapped as users run them
    (:func:`jaxfusion.eval.glass_panes.run_scenario_maps`: 0.1 s steps, 0.03 m fixed grid,
    filter threshold 0.9), ultrasound only and fused, with the default
    :class:`ForouherGaussian` of :data:`jaxfusion.eval.glass_panes.SETTINGS` and with the
    calibrated model; prints the metrics and, for every map, PASS or FAIL under :func:`no_worse`.

    The claim is made for the :data:`CLAIM_KIND` maps.  The ultrasound-only maps are shown
    under the same rule, and where they fail it is a trade-off, not noise: the fitted model
    marks the whole arc (the simulated cone is uniform, so an echo comes from anywhere in it)
    and clears almost to certainty (under 1 % of the cells short of an echo are occupied in
    the office run), which halves their false positives but widens a pane's ends and loses a
    few cells of small objects.  The default's widths and the filter threshold were chosen on
    these scenarios (:func:`jaxfusion.eval.glass_panes.kind_params`).  In the fused map the gate
    keeps what the camera sees and decides where the pane ends, and there the calibrated
    model is no worse on seed 0; the README gives seeds 1-3 (``seeds``).

    Args:
        model_cal: the calibrated inverse model.
        quick: unused here (the scenarios have one length), kept for the pipeline's signature.
        seeds: the simulator seeds to map (default ``(0,)``; :func:`check_seeds`).

    Returns:
        ``(rows, verdict)``: the summaries by ``"<scenario>/<kind>/<model>"`` (seed 0) or
        ``"<scenario>/seed<k>/<kind>/<model>"`` (seed ``k``, :func:`_seed_key`), and per
        scenario (and seed, the same way) ``{"pass_by_kind": {kind: bool}, "broken_by_kind":
        {kind: [lines]}}``.
    """
    seeds = check_seeds(seeds)
    kinds = ("ultrasound", "fused")
    rows, verdict = {}, {}
    print(f"\n== glass-pane metrics, experiments.glass_panes pipeline, {_seeds_text(seeds)} (default vs calibrated) ==")
    print(f"rule 'no worse': pane and other-object detection not lower by more than {DETECTION_TOLERANCE}, "
          f"false-positive cells not more, |pane width - real| not larger by more than one cell "
          f"({WIDTH_TOLERANCE_M:.2f} m); shown for every map, claimed for the {CLAIM_KIND} maps")
    print(_HEADER)
    for seed in seeds:
        for name in ("scenario1", "scenario2"):
            key = _seed_key(name, seed)
            res = {tag: G.run_scenario_maps(name, seed, model=m, kinds=kinds)["summary"]
                   for tag, m in (("default", None), ("calibrated", model_cal))}
            by_kind = {}
            for kind in kinds:
                for tag in ("default", "calibrated"):
                    rows[f"{key}/{kind}/{tag}"] = res[tag][kind]
                    print(_row(key, kind, tag, res[tag][kind]))
                by_kind[kind] = no_worse(res["default"][kind], res["calibrated"][kind])
            verdict[key] = {"pass_by_kind": {k: not v for k, v in by_kind.items()}, "broken_by_kind": by_kind}
            for kind in kinds:
                print(f"{key} {kind}: {'PASS' if not by_kind[kind] else 'FAIL'} calibrated no worse than default"
                      + (" (the claim)" if kind == CLAIM_KIND else " (shown)")
                      + ("" if not by_kind[kind] else " -- " + "; ".join(by_kind[kind])))
    return rows, verdict


def check_seeds(seeds) -> tuple[int, ...]:
    """``seeds`` as a tuple of distinct ints >= 0 (a ``ValueError`` naming it otherwise)."""
    try:
        out = tuple(seeds)
    except TypeError:
        raise ValueError(f"seeds must be a sequence of ints >= 0, got {seeds!r}") from None
    if not out or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0 for k in out) \
            or len(set(out)) != len(out):
        raise ValueError(f"seeds must be a non-empty sequence of distinct ints >= 0, got {seeds!r}")
    return tuple(int(k) for k in out)


def _seed_key(name: str, seed: int) -> str:
    """A scenario's key in the rows and verdicts: the name for seed 0 (the keys
    ``calibration.json`` always had), ``name/seed<k>`` for the others."""
    return name if seed == 0 else f"{name}/seed{seed}"


def _seeds_text(seeds) -> str:
    return f"seed {seeds[0]}" if len(seeds) == 1 else "seeds " + ", ".join(map(str, seeds))


def forward_model_from_fit(fit, max_range: float, **kw):
    """The forward sensor model (:func:`jaxfusion.indoor.forward.forward_model`) with the beam
    mixture that :func:`calibrate_srf08` fitted: the median over sensors of the hit sigma, the
    short-reading rate and the four weights.  The range scale and bias are the sensors' own
    and are not carried over (the glass-pane simulator reads true ranges); the incidence term
    and the detection probability keep their defaults, which the range data do not identify
    (a range log holds the echoes, not the cells that stayed silent).  ``kw`` overrides."""
    from jaxfusion.indoor.forward import forward_model

    v = {n: float(np.median(fit.value(n))) for n in ("sigma", "lambda_short", "w_hit", "w_short", "w_max", "w_rand")}
    return forward_model(max_range=float(max_range), **{**v, **kw})


def glass_pane_forward(model_fwd, seeds=(0,)):
    """Scenarios 1 and 2 mapped with the forward model (kinds ``forward`` and ``forward_fused``
    of :func:`jaxfusion.eval.glass_panes.run_scenario_maps`) with its default parameters and
    with ``model_fwd`` (:func:`forward_model_from_fit`); prints the metrics and, for every map,
    PASS or FAIL under :func:`no_worse`.  Returns ``(rows, verdict)`` as :func:`glass_pane`'s
    (the same keys per seed)."""
    seeds = check_seeds(seeds)
    kinds = G.FORWARD_KINDS
    rows, verdict = {}, {}
    print(f"\n== glass-pane metrics, forward-model maps, {_seeds_text(seeds)} (default vs calibrated beam mixture) ==")
    print(_HEADER)
    for seed in seeds:
        for name in ("scenario1", "scenario2"):
            key = _seed_key(name, seed)
            res = {tag: G.run_scenario_maps(name, seed, kinds=kinds, forward_model=m)
                   for tag, m in (("default", None), ("calibrated", model_fwd))}
            by_kind = {}
            for kind in kinds:
                for tag in ("default", "calibrated"):
                    sm = dict(res[tag]["summary"][kind])
                    sm["fit"] = res[tag]["metrics"][kind]["forward"]
                    rows[f"{key}/{kind}/{tag}"] = sm
                    print(_row(key, kind, tag, sm))
                by_kind[kind] = no_worse(res["default"]["summary"][kind], res["calibrated"]["summary"][kind])
            verdict[key] = {"pass_by_kind": {k: not v for k, v in by_kind.items()}, "broken_by_kind": by_kind}
            for kind in kinds:
                print(f"{key} {kind}: {'PASS' if not by_kind[kind] else 'FAIL'} calibrated no worse than default"
                      + ("" if not by_kind[kind] else " -- " + "; ".join(by_kind[kind])))
    return rows, verdict


def office_holdout(model_cal, seed: int = 23):
    """The calibration office on a held-out run (:func:`calib.office_holdout_route`, another
    loop, the other way round, seed ``seed``), mapped ultrasound only with the glass-pane
    pipeline's settings, default against calibrated model, under :func:`no_worse` (the pane
    is the office's ``glass``).

    Returns:
        ``(rows, verdict)`` as :func:`glass_pane`'s, for the one map kind ``"ultrasound"``.
    """
    log = office_calibration_log(seed=seed, route=office_holdout_route())
    obs, _ = observations_from_simlog(log, dt=G.SETTINGS["dt"])
    grid = office_grid()
    truth = M.ground_truth(log.world, grid)
    res = {}
    for tag, m in (("default", None), ("calibrated", model_cal)):
        params = G.kind_params("ultrasound", model=m)
        state, _ = jf.run(params, jf.init_state(params, grid=grid), obs)
        mm = jf.merged_jit(params, state)
        met = M.map_metrics(np.asarray(mm.occupied), np.asarray(mm.known), truth, pane="glass")
        res[tag] = dict(G.map_summary(met, "glass"), detection=met["detection"])
    print(f"\n== held-out run in the calibration office (another route, seed {seed}, {log.us_range.size} readings),"
          " ultrasound only ==")
    print(_HEADER)
    rows = {}
    for tag in ("default", "calibrated"):
        rows[f"office_holdout/ultrasound/{tag}"] = res[tag]
        print(_row("office", "ultrasound", tag, res[tag]), " per object:",
              ", ".join(f"{k} {v:.3f}" for k, v in res[tag]["detection"].items()))
    broken = no_worse(res["default"], res["calibrated"])
    print(f"office ultrasound: {'PASS' if not broken else 'FAIL'} calibrated no worse than default (shown)"
          + ("" if not broken else " -- " + "; ".join(broken)))
    return rows, {"pass_by_kind": {"ultrasound": not broken}, "broken_by_kind": {"ultrasound": broken}}


def pioneer(data_dir: pathlib.Path | None):
    """The real 8-sonar Pioneer log (``<data_dir>/pioneer-8-sonar``) against Udacity's
    reference map ``Map_reference_output.png``.

    First Udacity's own rules re-implemented (:func:`calib.udacity_reference_map`; IoU of
    occupied, free and unknown cells: checks the reader and the frames), and those rules with
    a 20 deg cone limit or with no-echo clearing (what each difference from our mapping
    costs); then the library's maps (default textbook model; no-echo readings ignored;
    calibrated against the reference map in-sample) and a held-out score: fitted on the cells
    west of the median x of the reference's occupied cells and scored on the east.

    Returns:
        The scores as a JSON-ready dict, or None (printed as skipped) when ``data_dir`` is
        None or does not hold the log.
    """
    if data_dir is None:
        print("\n== Pioneer 8-sonar log: skipped (no data folder given) ==")
        return None
    folder = pathlib.Path(data_dir) / "pioneer-8-sonar"
    if not folder.is_dir():
        print(f"\n== Pioneer 8-sonar log: skipped ({folder} is absent) ==")
        return None
    log = read_pioneer(folder)
    ref = reference_map(folder / "Map_reference_output.png")
    grid = pioneer_grid()
    print(f"\n== Pioneer 8-sonar log: {log.counts()} ==")
    r3 = lambda d: {k: round(v, 3) for k, v in d.items()}  # noqa: E731
    out = {"reference_occupied": int(ref.occupied.sum())}

    udacity, _ = udacity_reference_map(log)
    out["reimplementation"] = class_agreement(udacity, ref)
    print("Udacity's rules re-implemented (NumPy) vs the PNG, IoU per class:", r3(out["reimplementation"]))
    out["reference_rules_variants"] = {}
    for tag, kw in (("with 20 deg cones", dict(half_angle=BEAM_WIDTH_RAD / 2)),
                    ("with no-echo clearing", dict(no_echo="clear"))):
        m, _ = udacity_reference_map(log, **kw)
        out["reference_rules_variants"][tag] = class_agreement(m, ref)
        print(f"  the same rules {tag:<22} vs the PNG:", r3(out["reference_rules_variants"][tag]))

    def build(model, fov, no_echo="clear"):
        fov = min(fov, math.radians(170))
        cfg = jf.make_config(grid.resolution, PIONEER_MAX_RANGE_M, fov, model)
        lo, _ = jf.integrate_sequential(cfg, grid, model, log.beams(fov, no_echo=no_echo), jf.empty_logodds(grid))
        lo = np.asarray(lo)
        return ReferenceMap(occupied=lo > 1e-6, free=lo < -1e-6, unknown=np.abs(lo) <= 1e-6)

    def fit(mask=None):
        table = occupancy_table(grid, ref.occupied, log.beams(BEAM_WIDTH_RAD), d_min=-1.5, d_max=0.3,
                                      n_theta=4, mask=mask)
        return fit_inverse_model(table, jf.TextbookModel(alpha=0.2))

    def iou(m, half=None):
        if half is None:
            return occupied_iou(m.occupied, ref.occupied)[0]
        return occupied_iou(m.occupied & half, ref.occupied & half)[0]

    print("our library (jaxfusion.integrate_sequential, 20 deg cones, TextbookModel, occupied = log-odds > 0):")
    default = jf.TextbookModel()
    maps = {"default": build(default, BEAM_WIDTH_RAD),
            "default, no-echo ignored (5110 -> NaN)": build(default, BEAM_WIDTH_RAD, "ignore")}
    inv = fit()
    maps["calibrated in-sample"] = build(inv.model, float(2 * inv.width))
    out["library"] = {}
    for tag, m in maps.items():
        out["library"][tag] = dict(class_agreement(m, ref), occupied_cells=int(m.occupied.sum()))
        print(f"  {tag:<40} IoU occupied {out['library'][tag]['occupied']:.3f}  free {out['library'][tag]['free']:.3f}"
              f"  unknown {out['library'][tag]['unknown']:.3f}  occupied cells {int(m.occupied.sum())}")
    print("  calibrated textbook model (in-sample):", ", ".join(
        f"{n} {_fmt(float(v), float(e), digits=3)}" for n, v, e in zip(inv.fit.names, np.asarray(inv.fit.params),
                                                                        np.asarray(inv.fit.stderr))),
          f"[{inv.fit.messages()[0]}{'; ' + inv.fit.notes()[0] if inv.fit.notes()[0] else ''}]")

    # out of sample: fit on the cells west of the median x of the reference's occupied cells, score east
    xc = grid.origin[0] + (np.arange(grid.shape[1]) + 0.5) * grid.resolution
    x_med = float(np.median(np.broadcast_to(xc, grid.shape)[ref.occupied]))
    west = np.broadcast_to(xc < x_med, grid.shape)
    east = ~west
    inv_w = fit(west)
    cal_w = build(inv_w.model, float(2 * inv_w.width))
    held = {"split_x_m": x_med, "default_east": iou(maps["default"], east),
            "calibrated_west_scored_east": iou(cal_w, east),
            "calibrated_in_sample_east": iou(maps["calibrated in-sample"], east),
            "fit_west": inv_w.fit.to_json()}
    out["held_out"] = held
    print(f"  held out: fitted on x < {x_med:.2f} m, occupied IoU on x >= {x_med:.2f} m: default "
          f"{held['default_east']:.3f}, calibrated (west) {held['calibrated_west_scored_east']:.3f}, "
          f"calibrated in-sample {held['calibrated_in_sample_east']:.3f}")
    print(f"summary, occupied IoU vs the PNG: default {out['library']['default']['occupied']:.3f}, calibrated in-sample "
          f"{out['library']['calibrated in-sample']['occupied']:.3f}, calibrated held-out (east half) "
          f"{held['calibrated_west_scored_east']:.3f} (default there {held['default_east']:.3f}), "
          f"re-implemented reference {out['reimplementation']['occupied']:.3f}")
    print("why our maps differ: the reference gives every cell to its nearest bearing with no angular limit "
          "(the side sensors' sectors reach behind the robot); adding a 20 deg limit to its own rules drops "
          f"its occupied IoU to {out['reference_rules_variants']['with 20 deg cones']['occupied']:.3f}. "
          "It also ignores no-echo readings, where REP-117 +inf clears the cone (its own rules with clearing: "
          f"{out['reference_rules_variants']['with no-echo clearing']['occupied']:.3f}); and it sums +-0.4 without clamping, "
          "while we clamp to [-2, 3.5].")
    out["fit"] = inv.fit.to_json()
    return out



def run_calibration(out_dir, *, quick: bool = False, data_dir=None, forward: bool = False,
                    seeds=(0,)) -> dict:
    """Every pipeline of this module in turn (printing each report), then the calibration JSON.

    Fits the range model (:func:`calibrate_srf08`), the inverse model with the opening angle
    that fit found (:func:`calibrate_inverse`) and the underwater model
    (:func:`calibrate_underwater`); maps the glass-pane scenarios and the held-out office run
    with the default and the calibrated inverse model under :func:`no_worse`; scores the real
    Pioneer log (:func:`pioneer`) when ``data_dir`` holds it.

    Args:
        out_dir: folder for ``calibration.json`` (the file :func:`calib.load_params` and
            :func:`calib.fusion_kwargs` read).
        quick: shorter simulated logs.
        data_dir: folder holding ``pioneer-8-sonar/`` (None or absent: that step is skipped).
        forward: also map scenarios 1 and 2 with the forward model, default and with the
            fitted beam mixture (:func:`glass_pane_forward`; a few minutes more).
        seeds: the simulator seeds of the glass-pane maps (default ``(0,)``; each seed
            maps scenarios 1 and 2 twice, about a minute, several more with ``forward``).

    Returns:
        ``{"path": the JSON written, "doc": its content, "failed": [(fit, solver message)]}``:
        ``failed`` lists the fits whose solver did not succeed (the JSON is written anyway).
    """
    seeds = check_seeds(seeds)  # before the fits, so a bad value costs nothing
    _, rfit, truth = calibrate_srf08(quick)
    inv, fov = calibrate_inverse(float(np.median(rfit.value("fov"))), quick)
    ufit = calibrate_underwater(quick)
    failed = [(what, m) for what, f in (("range model", rfit), ("inverse model", inv.fit), ("underwater", ufit))
              for m in f.messages() if m != "successful"]
    pane, pane_verdict = glass_pane(inv.model, quick, seeds)
    office_rows, office_verdict = office_holdout(inv.model)
    claim = all(v["pass_by_kind"][CLAIM_KIND] for v in pane_verdict.values())
    print(f"\ncalibrated no worse on the {CLAIM_KIND} glass-pane maps (scenarios 1 and 2, {_seeds_text(seeds)}): "
          f"{'PASS' if claim else 'FAIL'}")
    fwd = None
    if forward:
        model_fwd = forward_model_from_fit(rfit, max_range=3.0)
        fwd_rows, fwd_verdict = glass_pane_forward(model_fwd, seeds)
        fwd = {"model": {n: float(getattr(model_fwd, n)) for n in ("sigma", "lambda_short", "w_hit", "w_short",
                                                                   "w_max", "w_rand")},
               "seeds": list(seeds), "metrics": fwd_rows, "no_worse": fwd_verdict}
    pio = pioneer(None if data_dir is None else pathlib.Path(data_dir))

    doc = {"inverse_model": model_to_params(inv.model), "fov": fov,
           "range_model": {"sensors": [{n: float(v) for n, v in zip(rfit.names, row)} for row in np.asarray(rfit.params)],
                           "truth": truth},
           "underwater": {"absorption_db_per_m": float(ufit.value("absorption_db_per_m")),
                          "reflection": {n[2:]: float(ufit.value(n)) for n in ufit.names[1:]}},
           "fits": {"range_model": rfit.to_json(), "inverse_model": inv.fit.to_json(), "underwater": ufit.to_json()},
           "glass_pane": {"seeds": list(seeds), "metrics": pane, "no_worse": pane_verdict,
                          "claim": {"kind": CLAIM_KIND, "pass": claim},
                          "rule": {"detection_tolerance": DETECTION_TOLERANCE, "width_tolerance_m": WIDTH_TOLERANCE_M}},
           "office_holdout": {"metrics": office_rows, "no_worse": office_verdict},
           "pioneer": pio}
    if fwd is not None:
        doc["glass_pane_forward"] = fwd
    path = save_params(pathlib.Path(out_dir) / "calibration.json", doc)
    print(f"\nwrote {path}")
    return {"path": path, "doc": doc, "failed": failed}


__all__ = ["calibrate_srf08", "calibrate_inverse", "calibrate_underwater", "WIDTH_TOLERANCE_M", "DETECTION_TOLERANCE",
           "no_worse", "CLAIM_KIND", "glass_pane", "check_seeds", "forward_model_from_fit", "glass_pane_forward",
           "office_holdout", "pioneer", "run_calibration"]
