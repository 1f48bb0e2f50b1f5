"""The ``jaxfusion`` command.

Subcommands (``jaxfusion SUBCOMMAND --help`` for each):

``demo``         scenario 1 of the glass-pane experiment end to end (table, PNG, ``.rrd``)
``replay``       replay logs through the fusion pipeline; maps, a summary and recordings
``sweep``        replay logs under a grid of parameter settings (vmapped), one table
``calibrate``    fit sensor-model parameters on logs against a reference, or on a seeded simulated run
``experiment``   run a named experiment: glass_panes, lake_survey, calibrate_sensors
``convert``      convert a ROS 1 / ROS 2 bag to a jaxfusion log
``terrain``      build a terrain grid from a survey: Humminbird recordings, NMEA-0183 / NMEA-2000 depth logs, tables
``inspect``      list a rerun recording's entities, time range and frames, and check it loads
``export``       export a map as costmap, occupancy-grid (PGM + YAML) or geotiff

Exit codes: 0 success; 1 the work ran but failed (a log, a fit or a check failed; the message
says which); 2 bad usage (argparse); 3 bad input (a file that is missing or cannot be parsed;
the message names the file and the place).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INPUT = 0, 1, 2, 3
#: ``replay --mapper`` choices (:data:`jaxfusion.replay.forward.MAPPERS`, kept here so that the
#: parser is built without importing JAX; a test checks the two agree)
MAPPERS = ("inverse", "forward")


class InputError(Exception):
    """A file that is missing or cannot be parsed (exit code 3)."""


def _output(path, flag: str, *, folder: bool, example: str = "params.json") -> pathlib.Path:
    """Check, before any work, that ``path`` can be written as an output folder (``folder``) or
    file (``flag`` names the option in the message): not the other kind of thing already, and no
    plain file where one of its parents should be."""
    p = pathlib.Path(path)
    if folder and p.exists() and not p.is_dir():
        raise InputError(f"{p}: is a file; {flag} takes a folder (it is created if missing)")
    if not folder and p.is_dir():
        raise InputError(f"{p}: is a directory; {flag} takes a file path (for example {p / example})")
    parent = next((q for q in p.parents if q.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InputError(f"{p}: cannot be {'created' if folder else 'written'}, {parent} is a file, not a folder")
    return p


def _progress(label: str):
    """A small progress bar on stderr (no dependency): ``callback(done, total)``."""
    start = time.perf_counter()
    tty = sys.stderr.isatty()

    def cb(done, total):
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac)
        msg = f"\r{label} [{bar:<30}] {done}/{total} {time.perf_counter() - start:6.1f} s"
        if tty or done == total:
            sys.stderr.write(msg + ("\n" if done == total else ""))
            sys.stderr.flush()

    return cb


#: the settings a ``--config`` JSON file may hold (keywords of :func:`jaxfusion.fusion_params`)
CONFIG_SCHEMA = {
    # kind, and the outer bounds that keep every allocation sane; fusion_params checks the rest
    "threshold": ("float", 0.0, 1.0), "gate": ("bool", None, None), "use_camera": ("bool", None, None),
    "use_ultrasound": ("bool", None, None), "rolling": ("bool", None, None), "prior": ("float", 0.0, 1.0),
    "clamp_min": ("float", -20.0, 0.0), "clamp_max": ("float", 0.0, 20.0), "max_range": ("float", 0.01, 50.0),
    "max_fov": ("float", 0.001, 3.14), "resolution": ("float", 0.005, 1.0), "frame_every": ("int", 1, 1000),
    "voxel_grid": ("bool", None, None), "leaf_size": ("float", 0.001, 1.0), "max_voxels": ("int", 1, 1_000_000),
    "outlier_removal": ("bool", None, None), "mean_k": ("int", 1, 256), "std_mul": ("float", 0.0, 100.0),
}
#: the settings a ``--config`` JSON file may hold (keywords of :func:`jaxfusion.fusion_params`)
CONFIG_KEYS = tuple(CONFIG_SCHEMA)


def _defaults_help() -> str:
    from jaxfusion.indoor import defaults as D

    return (f"defaults (jaxfusion.indoor.defaults): threshold {D.THRESHOLD}, resolution {D.RESOLUTION} m, "
            f"frame_every {D.FRAME_EVERY}, voxel_grid {str(D.VOXEL_GRID).lower()} (leaf_size {D.LEAF_SIZE} m, "
            f"max_voxels {D.MAX_VOXELS}), outlier_removal {str(D.OUTLIER_REMOVAL).lower()} (mean_k {D.MEAN_K}, "
            f"std_mul {D.STD_MUL})")


def _params_from(args):
    import jaxfusion as jf
    from jaxfusion._validate import read_json_object, typed_settings

    kw = {}
    if getattr(args, "config", None):
        try:  # an object of typed settings: the string "false" is not a bool, NaN is not a number
            kw = typed_settings(read_json_object(args.config, "config file"), CONFIG_SCHEMA, str(args.config))
        except ValueError as e:
            raise InputError(str(e)) from None
    args.config_rolling = kw.get("rolling")  # replay's own default is a fixed grid; a config may ask for rolling
    model, per_sensor = None, {}
    if getattr(args, "params", None):
        try:
            import calib

            model = calib.model_from_params(args.params)
            per_sensor = calib.sensor_models(args.params)
        except (ValueError, OSError) as e:
            raise InputError(str(e)) from None
    if model is not None:
        kw["model"] = model
    ids = None
    if per_sensor:  # each named sensor with its own model and opening angle, the rest with the file's model
        import dataclasses

        from jaxfusion.core.update import stack_models

        ids = tuple(per_sensor)
        models = [m for m, _ in per_sensor.values()]
        if type(models[0]) is not type(model):
            raise InputError(f"{args.params}: the sensors' inverse models are {type(models[0]).__name__}s but "
                             f"inverse_model is a {type(model).__name__}; both must be of one type")
        kw["model"] = stack_models(models + [model])
        fovs = tuple(f for _, f in per_sensor.values())
        kw["max_fov"] = max([kw.get("max_fov", jf.fusion_params.__kwdefaults__["max_fov"])]
                            + [f for f in fovs if f is not None])
    try:
        params = jf.fusion_params(**kw)
    except (ValueError, TypeError) as e:  # the message names the key and its range
        raise InputError(f"{args.config or args.params}: {e}") from None
    if ids is not None:
        params = dataclasses.replace(params, sensor_ids=ids, sensor_fov=fovs)
    return params


def _sources(paths):
    missing = [p for p in paths if not pathlib.Path(p).exists()]
    if missing and len(missing) == len(paths):
        raise InputError(f"{missing[0]}: no such log")
    return [pathlib.Path(p) for p in paths]


# ---- subcommands ------------------------------------------------------------------------------

def cmd_demo(args) -> int:
    from jaxfusion.eval import glass_panes

    glass_panes.demo(args.out)
    return EXIT_OK


def _one_line(msg) -> str:
    """``msg`` on one line (a reader's message may hold newlines)."""
    return " ".join(str(msg).split())


def _print_log_result(run) -> None:
    """The line ``jaxfusion replay`` prints as each log finishes (from the thread that mapped it):
    ``error: ...`` for a log that is not usable as it stands (the message names the file),
    ``FAILED path: ...`` for one that failed while it was mapped."""
    if not run.ok:
        print(f"error: {_one_line(run.error)}" if run.bad_input else f"FAILED {run.path}: {_one_line(run.error)}",
              file=sys.stderr)
        return
    if run.complete:
        print(f"{run.name}: complete already (--resume); nothing changed; map {run.map}")
        return
    sm = run.readings
    print(f"{run.name}: {sm['hit']} echoes, {sm['no_echo']} no-echo, {sm['too_close']} too close, "
          f"{sm['ignored']} ignored (NaN or out of range), gate A/B/C {sm['gate_A']}/{sm['gate_B']}/"
          f"{sm['gate_C']}; map {run.map}")
    if run.forward is not None:
        f = run.forward
        state = "converged" if f["converged"] else f"NOT converged (optimistix result codes {f['result']})"
        print(f"{run.name}: forward map of {f['readings']} readings{' with the camera fixed' if f['fused'] else ''}: "
              f"{state} in {sum(f['steps'])} L-BFGS steps, log-posterior {f['log_posterior'][0][0]:.1f} -> "
              f"{f['log_posterior'][-1][1]:.1f} nats (readings' log-likelihood {f['log_likelihood'][0]:.1f} -> "
              f"{f['log_likelihood'][-1]:.1f}), {f['occupied_cells']} occupied cells, the cells the readings leave "
              f"to the prior {_FALLBACK_WORDS[f['fallback']]}; inverse map {run.inverse_map}")


#: how the replay line says what a forward map's unsettled cells took (forward.resolve_fallback)
_FALLBACK_WORDS = {"band": "from the inverse map within its range band of a decided surface",
                   "inverse": "from the inverse map in every such cell", "prior": "left to the prior (free)"}


def _without_processes(argv: list) -> list:
    """``argv`` less its ``--processes N`` (for the processes ``--processes`` starts)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--processes":
            skip = True
        elif not a.startswith("--processes="):
            out.append(a)
    return out


def cmd_replay(args) -> int:
    """Map every log on its own grid, ``--workers`` logs at a time in host threads
    (:func:`jaxfusion.replay.replay_logs_to_folder`); with ``--processes N`` or
    ``--coordinator`` the logs are shared out over the processes of a ``jax.distributed`` job
    (:mod:`jaxfusion.replay.distributed`). Exit 3 when no log is usable as it stands (one
    ``error:`` line each), 1 when some log failed."""
    from jaxfusion.replay import distributed
    from jaxfusion.replay.jobs import replay_logs_to_folder

    cluster = (args.coordinator, args.num_processes, args.process_id)
    if args.processes is not None and any(v is not None for v in cluster):
        print("error: --processes starts its own local job; it does not go with --coordinator, "
              "--num-processes or --process-id", file=sys.stderr)
        return EXIT_USAGE
    if args.coordinator is None and (args.num_processes is not None or args.process_id is not None):
        print("error: --num-processes and --process-id need --coordinator HOST:PORT", file=sys.stderr)
        return EXIT_USAGE
    if args.coordinator not in (None, "auto") and (args.num_processes is None or args.process_id is None):
        print("error: --coordinator HOST:PORT needs --num-processes and --process-id "
              "(or --coordinator auto under SLURM)", file=sys.stderr)
        return EXIT_USAGE
    if args.processes is not None and args.processes > 1:
        _output(args.out, "--out", folder=True)
        argv = _without_processes(args.argv)
        if args.workers is None:  # the host's cores shared out among its processes
            from jaxfusion.replay.driver import default_workers

            argv += ["--workers", str(max(1, default_workers() // args.processes))]
        return distributed.spawn_local(argv, args.processes)
    pid = 0
    if args.coordinator is not None:  # before any JAX computation, as jax.distributed needs
        try:
            if args.coordinator == "auto":
                pid, _ = distributed.initialize()
            else:
                pid, _ = distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return EXIT_USAGE
    params = _params_from(args)
    rolling = args.rolling or bool(args.config_rolling)
    if args.mapper == "forward" and params.sensor_ids is not None:
        print(f"usage error: --mapper forward maps every sensor with one model, and {args.params} holds a model per "
              "sensor (sensors); use the default mapper", file=sys.stderr)
        return EXIT_USAGE
    if args.mapper == "forward" and rolling:
        print("usage error: --mapper forward fits every reading of the run on its fixed grid; it cannot map in the "
              "rolling window (drop --rolling, or \"rolling\" from --config)", file=sys.stderr)
        return EXIT_USAGE
    _output(args.out, "--out", folder=True)
    paths = _sources(args.logs)
    run = replay_logs_to_folder if args.coordinator is None else distributed.replay_logs_distributed
    res = run(paths, params, args.out, workers=args.workers, on_done=_print_log_result,
              dt=args.dt, chunk_s=args.chunk_s, rolling=rolling,
              record_every=args.record_every, resume=args.resume, progress=_progress, mapper=args.mapper)
    if res.removed:
        print(f"removed {len(res.removed)} temporary file(s) an interrupted run left in {args.out}", file=sys.stderr)
    if res.complete:
        print(f"{args.out}: the replay was complete already; no file changed")
    n_failed = len(res.failed)
    if n_failed == len(paths) and all(r.bad_input for r in res.failed):
        return EXIT_INPUT
    if n_failed and pid == 0:
        print(f"{n_failed} of {len(paths)} logs failed; see {res.summary_path}", file=sys.stderr)
    return EXIT_FAILED if n_failed else EXIT_OK


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}")
    return v


def _floats(s: str):
    try:
        return [float(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}") from None


def _occupied_per_log(names, counts) -> str:
    """A sweep row's occupied cells as a person reads them: ``occupied 1998`` for one log,
    ``occupied a.jflog 1998, b.jflog 2040`` (each log's own map) for several."""
    if len(counts) == 1:
        return f"occupied {counts[0]}"
    return "occupied " + ", ".join(f"{n} {c}" for n, c in zip(names, counts))


def cmd_sweep(args) -> int:
    """Every log under every combination of the swept values; bad logs are reported as
    ``replay`` reports them (one ``error:`` line each; exit 3 when no log is usable, 1 when
    some are not)."""
    from jaxfusion.io.log import LogError
    from jaxfusion.replay.jobs import sweep_table

    if args.out:
        _output(args.out, "--out", folder=True)
    params = _params_from(args)
    paths = _sources(args.logs)
    try:
        table = sweep_table(paths, params, dt=args.dt, chunk_s=args.chunk_s, progress=_progress("sweep"),
                            threshold=args.threshold, model__sigma_r=args.sigma_r)
    except LogError as e:  # a table of a log that opened could not be read
        raise InputError(_one_line(e)) from None
    except (ValueError, KeyError, OSError) as e:  # the logs batch together: one failing stops the sweep
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return EXIT_FAILED
    for _, err in table.failed:
        print(f"error: {_one_line(err)}", file=sys.stderr)
    if not table.names:
        return EXIT_INPUT
    if table.failed:
        print(f"{len(table.failed)} of {len(paths)} logs failed", file=sys.stderr)
    for row in table.rows:
        print(f"threshold {row['threshold']:5.2f}  sigma_r {row['sigma_r']:6.3f}  "
              f"{_occupied_per_log(table.names, row['occupied_cells'])}  gate C {row['gate_C']} beams")
    if args.out:
        table.save(args.out)
    return EXIT_FAILED if table.failed else EXIT_OK


def cmd_calibrate(args) -> int:
    """``--simulated``: fit on seeded simulated calibration runs (ultrasound: the SRF08 ring's
    range model, then the glass-pane robot's inverse model on its office run with the fitted
    opening angle; underwater: the 881L echo log).  ``ultrasound LOG... --reference REF``: fit
    the user's logs (:func:`calib.calibrate_logs`).  Either writes the parameters JSON that
    ``replay --params`` reads; exit 1 with optimistix's message when a fit fails."""
    import numpy as np

    import calib

    _output(args.out, "--out", folder=False)
    if args.simulated and args.inputs:
        print(f"error: --simulated fits a seeded simulated run and takes no INPUT, got {args.inputs[0]}",
              file=sys.stderr)
        return EXIT_USAGE
    if not args.simulated and not args.inputs:
        what = "LOG... --reference REF (jaxfusion logs)" if args.what == "ultrasound" else \
            "REC... (Humminbird recordings or jaxfusion logs with echo profiles)"
        print(f"usage error: calibrate {args.what} needs {what}, or --simulated for the seeded simulated run",
              file=sys.stderr)
        return EXIT_USAGE
    if args.what == "ultrasound" and not args.simulated:
        return _calibrate_ultrasound_logs(args)
    if args.what == "underwater" and args.inputs:
        return _calibrate_underwater_recordings(args)
    if args.what == "ultrasound":
        _, rfit, _ = calib.calibrate_srf08(args.quick, seed=args.seed)
        inv, fov = calib.calibrate_inverse(float(np.median(rfit.value("fov"))), args.quick)
        fits = {"range_model": rfit, "inverse_model": inv.fit}
        doc = {"inverse_model": calib.model_to_params(inv.model), "fov": fov,
               "range_model": {"sensors": [{n: float(v) for n, v in zip(rfit.names, row)}
                                           for row in np.asarray(rfit.params)]}}
    else:
        ufit = calib.calibrate_underwater(args.quick)
        fits = {"underwater": ufit}
        doc = {"underwater": {"absorption_db_per_m": float(ufit.value("absorption_db_per_m")),
                              "reflection": {n[2:]: float(ufit.value(n)) for n in ufit.names[1:]}}}
    doc["fits"] = {k: f.to_json() for k, f in fits.items()}
    failed = [(k, m) for k, f in fits.items() for m in f.messages() if m != "successful"]
    path = calib.save_params(args.out, doc)
    print(f"wrote {path}")
    for what, msg in failed:
        print(f"fit failed ({what}): {msg}", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def _calibrate_underwater_recordings(args) -> int:
    """``calibrate underwater REC...``: the bottom echo's level against depth of Humminbird
    recordings and jaxfusion logs with echo profiles (:mod:`calib.underwater_logs`); a table per
    beam and the parameters JSON; exit 3 for a recording without echo samples, 1 when a fit fails."""
    import calib

    missing = [r for r in args.inputs if not pathlib.Path(r).exists()]
    if missing:
        raise InputError(f"{missing[0]}: no such recording or log")
    beams = [b for b in args.beam.split(",") if b.strip()] if args.beam else None
    try:
        fits = calib.calibrate_underwater_recordings(args.inputs, temperature_c=args.temperature,
                                                     salinity_ppt=args.salinity, frequency_hz=args.frequency,
                                                     amplitude=args.amplitude, db_per_count=args.db_per_count,
                                                     beams=beams, max_steps=args.max_steps or 100)
    except ValueError as e:  # MissingAmplitudeError too: the message names the file and what is missing
        raise InputError(_one_line(e)) from None
    for line in calib.underwater_report(fits):
        print(line)
    failed = [line for ef in fits for line in calib.underwater_failures(ef)]
    for line in failed:  # no parameters file from a fit that did not converge
        print(f"error: {line}", file=sys.stderr)
    if failed:
        return EXIT_FAILED
    inputs = {"recordings": [str(r) for r in args.inputs], "temperature_c": args.temperature,
              "salinity_ppt": args.salinity, "frequency_hz": args.frequency, "amplitude": args.amplitude,
              "db_per_count": args.db_per_count, "beams": beams}
    path = calib.save_params(args.out, calib.underwater_params_doc(fits, inputs))
    print(f"wrote {path}")
    return EXIT_OK


def _calibrate_ultrasound_logs(args) -> int:
    """``calibrate ultrasound LOG... --reference REF``: exit 3 naming the file for input that
    cannot be calibrated, 1 with optimistix's message and the parameters at failure when a fit
    fails (the JSON is written either way once the fits ran)."""
    import calib

    if not args.reference:
        print("usage error: calibrate ultrasound LOG... needs --reference: a map_server map.yaml, a .map.npz "
              "or camera", file=sys.stderr)
        return EXIT_USAGE
    try:
        cal = calib.calibrate_logs(args.inputs, args.reference, holdout=args.holdout, model=args.model,
                                   max_steps=args.max_steps or 200)
    except calib.CalibrationInputError as e:
        raise InputError(_one_line(e)) from None
    print(cal.report())
    path = calib.save_params(args.out, cal.doc)
    print(f"wrote {path}")
    for what, msg, params in cal.failed:
        ps = ", ".join(f"{k} {v:.4g}" for k, v in params.items())
        print(f"fit failed ({what}): {msg}" + (f"; parameters at failure: {ps}" if ps else ""), file=sys.stderr)
    return EXIT_FAILED if cal.failed else EXIT_OK


def _holdout(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {s!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {s!r}")
    return v


def cmd_experiment(args) -> int:
    if args.name == "lake_survey":
        return _experiment_lake_survey(args)
    import importlib

    mod = importlib.import_module(f"experiments.{args.name}")
    rest = list(args.rest)
    if args.out:
        rest = ["--out", args.out] + rest
    rc = mod.main(rest)
    return rc if isinstance(rc, int) else EXIT_OK


def _experiment_lake_survey(args) -> int:
    """``experiment lake_survey [--quick] [--seed N] [--realistic]``: the library's harness
    (:func:`jaxfusion.eval.lake_survey.run_experiment`), printed as the experiment prints it."""
    from jaxfusion.eval import lake_survey as LS

    ap = argparse.ArgumentParser(prog="jaxfusion experiment lake_survey", description=_plain(LS.__doc__))
    ap.add_argument("--out", default=args.out or "out", help="output folder (default: out)")
    ap.add_argument("--quick", action="store_true", help="a 20 x 20 m lake")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--realistic", action="store_true",
                    help="heave, roll, a 1 m wandering GNSS error, 1.5 %% sound-speed error and crossing lines")
    a = ap.parse_args(list(args.rest))
    t0 = time.perf_counter()
    result = LS.run_experiment(a.out, quick=a.quick, seed=a.seed, realistic=a.realistic)
    print(LS.format_table4(result, time.perf_counter() - t0))
    print(LS.format_truth(result))
    return EXIT_OK


def _static_pose(s: str):
    v = _floats(s)
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW (metres, metres, radians), got {s!r}")
    return v


def cmd_convert(args) -> int:
    """Convert a bag (:func:`jaxfusion.io.rosbag.convert`); exit 1 and write no log when no
    sensor reading converted, with one line per cause and the flag that fixes it."""
    from jaxfusion.io.rosbag import SUPPORTED_TYPES, BagError, convert

    out = pathlib.Path(args.output)
    if out.exists():
        what = "a log" if (out / "manifest.json").exists() else ("a file" if not out.is_dir() else "a folder")
        if what != "a folder" or any(out.iterdir()):
            raise InputError(f"{out}: {what} exists here already; choose another -o or remove it first")
    if (pathlib.Path(args.bag) / "measurement.txt").is_file():  # the 8-sonar Pioneer text format
        return _convert_pioneer(args.bag, out)
    try:
        rep = convert(args.bag, args.output, topics=args.topics or None, base_frame=args.base_frame,
                      mounts=args.mounts, static_pose=args.static_pose, keep_empty=False)
    except (BagError, ValueError) as e:  # a bag, mounts file, topic or output that is not usable
        raise InputError(str(e)) from None

    def hint(cause):
        if cause.frame is None:
            return None
        if args.mounts:
            return f"add an entry for frame {cause.frame!r} to {args.mounts}"
        return f"pass --mounts FILE with an entry for frame {cause.frame!r}"

    if not rep.written:
        print(rep.summary(hint), file=sys.stderr)
        sensors = [t for t, ty in rep.topics.items() if SUPPORTED_TYPES.get(ty) in ("range", "cloud", "image")]
        if not sensors:
            print(f"error: {args.bag} has no Range, PointCloud2 or depth Image topic to convert"
                  f"{' among --topics' if args.topics else ''}; no log written", file=sys.stderr)
        else:
            print(f"error: no sensor reading of {args.bag} converted ({rep.n_failed} messages failed, "
                  f"causes above); no log written", file=sys.stderr)
        return EXIT_FAILED
    print(rep.summary(hint))
    if rep.pose_source is None:
        print(f"warning: the log has no robot poses (no Odometry topic and no dynamic /tf to "
              f"{args.base_frame!r}), so replay refuses it; pass --static-pose X,Y,YAW if the robot "
              f"stood still", file=sys.stderr)
    return EXIT_FAILED if rep.n_failed and args.strict else EXIT_OK


def _convert_pioneer(folder, out: pathlib.Path) -> int:
    """A folder in the 8-sonar Pioneer text format (``measurement.txt``, ``poses.txt``, and
    ``Map_reference_output.png`` as its reference): :func:`calib.write_pioneer_log`."""
    import calib

    if out.exists() and out.is_dir() and not any(out.iterdir()):
        out.rmdir()  # LogWriter makes the folder itself
    try:
        r = calib.write_pioneer_log(folder, out)
    except (ValueError, FileNotFoundError) as e:
        raise InputError(_one_line(e)) from None
    print(f"{folder}: 8-sonar Pioneer text log, {r['lines']} lines, {r['readings']} readings -> {r['log']}")
    if r["reference"] is not None:
        print(f"reference map (Udacity's result, its own rules) -> {r['reference']}")
    return EXIT_OK


def _grid_summary(sm: dict) -> list:
    """The lines ``jaxfusion terrain`` prints about the grid (every format)."""
    if "resolution_m" not in sm:
        return []
    D, H, W = sm["grid_shape"]
    why = f" ({sm['resolution_why']})" if sm.get("resolution_why") else ""
    return [f"grid: {sm['resolution_m']:g} m cells{why}; {sm['fov_deg']:g} deg cone; {D} x {H} x {W} = "
            f"{sm['grid_cells']} cells"]


def _terrain_summary(sm: dict, *, tide: bool = False) -> list:
    """The lines ``jaxfusion terrain`` prints about an echo-sounder file's soundings."""
    if "format" not in sm:
        return _grid_summary(sm)
    gate = f"> {sm['max_depth_m']:g} m" if sm.get("max_depth_m") else "gate off"
    spike = f"median/MAD over {sm['despike_window']}" if sm.get("despike_window") else "despiker off"
    reduced = (f"{sm.get('outside_tide', 0)} outside the tide table's span, {sm.get('above_datum', 0)} at or above "
               f"the datum, " if tide else "")
    out = [f"format: {sm['format']}",
           f"soundings: {sm['read']} read, {sm['no_bottom']} flagged no-bottom, {sm['zero']} zero (no reading), "
           f"{sm['gated']} gated ({gate}), {sm['despiked']} despiked ({spike}), {sm['no_position']} without "
           f"position, {reduced}{sm['outside_window']} outside the window, {sm['used']} used",
           f"time: {sm['time']}"]
    if "below_waterline" in sm:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(sm["kinds"].items()))
        out.append(f"depth: {sm['below_waterline']} below the waterline ({sm['offset_applied']} with the DPT "
                   f"transducer offset added), {sm['below_transducer']} below the transducer, {sm['keel_offset']} "
                   f"keel offsets not applied; {sm['duplicates']} duplicate depth sentences of the same fix dropped "
                   f"(kept DPT over DBS over DBT; kept: {kinds or 'none'})")
    if "crs" in sm:
        out.append(f"crs: {sm['crs']}")
    if sm.get("straight") == "off":
        out.append("straight segments: off (--straight-only drops the turns)")
    elif "straight" in sm:
        out.append(f"straight segments (from the {sm['straight']}): {sm['not_straight']} soundings in turns removed")
    damage = [f"{sm['skipped_lines']} lines skipped"]
    for key, label in (("bad_checksum", "with a wrong checksum"), ("no_checksum", "read without a checksum"),
                       ("bad_offset", "with a non-finite transducer offset"),
                       ("bad_position", "soundings after a position off the globe (read without one)"),
                       ("time_backwards", "places where the time goes back"),
                       ("comment_lines", "# comment lines"), ("blank_lines", "blank lines"),
                       ("repeated_positions", "rows at the previous row's position"),
                       ("missing_records", "records missing (holes in the record numbers)"),
                       ("index_problems", "places where the .IDX disagrees with the .SON")):
        if key in sm:
            damage.append(f"{sm[key]} {label}")
    if sm.get("proprietary"):
        damage.append("proprietary skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(sm["proprietary"].items())))
    son = str(sm.get("format", "")).startswith("Humminbird")
    if son:  # a .SON is walked by records and byte offsets, not lines
        damage[0] = f"{sm['skipped_lines']} records skipped"
    out.append(("records: " if son else "lines: ") + "; ".join(damage))
    out += [f"  skipped {'record at byte' if son else 'line'} {ln}: {why}" for ln, why in sm.get("skipped", [])]
    return out + _grid_summary(sm)


def _survey_summary(sm: dict) -> list:
    """The lines ``jaxfusion terrain`` prints about a survey: each file (indented under a
    ``file i/N`` line when there are several), the totals, the frame and the datum."""
    files = sm["sources"]
    tide = bool(sm["datum"].get("tide"))
    if len(files) == 1:
        out = _terrain_summary(files[0], tide=tide)
    else:
        out = []
        for i, f in enumerate(files):
            out.append(f"file {i + 1}/{len(files)} (line {i}): {f['path']}")
            out += [f"  {ln}" for ln in _terrain_summary(f, tide=tide)]
        t = sm["total"]
        reduced = (f"{t['outside_tide']} outside the tide table's span, {t['above_datum']} at or above the datum, "
                   if tide else "")
        out.append(f"total ({len(files)} files): {t['read']} read, {t['no_bottom']} flagged no-bottom, {t['zero']} zero, "
                   f"{t['gated']} gated, {t['despiked']} despiked, {t['no_position']} without position, {reduced}"
                   f"{t['outside_window']} outside the window, {t['used']} used")
    for path, why in sm.get("skipped_files", []):
        out.append(f"skipped {path}: {why}")
    out.append(f"frame: {sm['frame']}")
    out.append(f"datum: {sm['datum']['text']}")
    return out + _grid_summary(sm)


def _crossing_lines(c) -> list:
    """The lines ``jaxfusion terrain`` prints about the crossings (:func:`track_crossings`)."""

    def one(label, st):
        if st.n_pairs == 0:
            return f"{label}: 0 pairs"
        more = " (search stopped at the pair limit)" if st.truncated else ""
        return (f"{label}: {st.n_pairs} pairs at {st.n_crossings} crossing{'s' * (st.n_crossings != 1)}{more}; "
                f"raw difference median |d| {st.raw_median_abs_m:.3f} m, rms {st.raw_rms_m:.3f} m; "
                f"sounding - grid median |d| {st.grid_median_abs_m:.3f} m, rms {st.grid_rms_m:.3f} m")

    return [one(f"crossings between lines (within {c.radius_m:g} m)", c.between_lines),
            one(f"revisits on the same line (within {c.radius_m:g} m, >= {c.min_dt_s:g} s apart)", c.revisits)]


def cmd_terrain(args) -> int:
    import numpy as np

    from jaxfusion.io.maps import save_terrain
    from jaxfusion.underwater import pipeline as T
    from jaxfusion.underwater.survey import survey_files_terrain

    _output(args.output, "-o", folder=False, example="terrain.npz")  # before the work, not at the write after it
    for src in args.sources:
        p = pathlib.Path(src)
        if not p.exists() and not set("*?[") & set(str(src)):
            raise InputError(f"{src}: no such recording")
    if args.tide is not None and not pathlib.Path(args.tide).is_file():
        raise InputError(f"{args.tide}: no such tide table")
    kw = {"fov_deg": args.fov, "max_cells": args.max_cells}
    if args.window is not None:
        kw["window_m"] = None if args.window == "none" else args.window
    if args.straight_only:
        kw["straight_only"] = True
    if args.epsg is not None:
        kw["crs_epsg"] = args.epsg
    try:
        res = survey_files_terrain(args.sources, columns=args.columns, resolution=args.resolution,
                                   max_depth_m=args.max_depth or None, despike_window=args.despike,
                                   draft_m=args.draft, tide=args.tide, tide_offset_s=args.tide_offset, **kw)
    except T.GridTooLargeError as e:
        raise InputError(e.advice(resolution="--resolution ", window="--window ", max_cells="--max-cells ",
                                  unit="")) from None
    except ValueError as e:
        raise InputError(str(e).replace("crs_epsg=", "--epsg ").replace("window_m", "--window")
                         .replace("straight_only", "--straight-only")) from None
    for line in _survey_summary(res.summary):
        print(line)
    for line in _crossing_lines(T.track_crossings(res, radius_m=args.crossing_radius, min_dt_s=args.revisit_after)):
        print(line)
    path = save_terrain(args.output, res)
    d = res.depth[np.isfinite(res.depth)]
    print(f"terrain {path}: coverage {res.coverage_m2:.1f} m^2 (raw {res.raw_coverage_m2:.1f} m^2), "
          f"depth {d.min():.2f}-{d.max():.2f} m, EPSG:{res.epsg}")
    return EXIT_OK


def _finite(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = float("nan")
    if v != v or v in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {s!r}")
    return v


def _positive(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {s!r}")
    return v


def _despike_window(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        v = -1
    if v != 0 and (v < 3 or v % 2 == 0):
        raise argparse.ArgumentTypeError(f"expected 0 (off) or an odd number of soundings >= 3, got {s!r}")
    return v


def _resolution(s: str):
    if s.strip().lower() == "auto":
        return "auto"
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a cell size in metres > 0 or 'auto', got {s!r}")
    return v


def _window(s: str):
    if s.strip().lower() in ("none", "all", "whole"):
        return "none"
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a window side in metres > 0 or 'none' (the whole track), got {s!r}")
    return v


def _fov(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not 0 < v < 180:
        raise argparse.ArgumentTypeError(f"expected the cone's full angle in degrees, in (0, 180), got {s!r}")
    return v


def _non_negative(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {s!r}")
    return v


def cmd_inspect(args) -> int:
    from jaxfusion.viz.record import RecordingError, inspect_recording

    try:
        info = inspect_recording(args.recording)
    except RecordingError as e:
        raise InputError(str(e)) from None
    if args.json:
        print(json.dumps(info, indent=2))
        return EXIT_OK
    print(f"{info['file']}: loads; {len(info['entities'])} entities, {len(info['timelines'])} timelines")
    for name, tl in info["timelines"].items():
        lo, hi = tl["range"]
        span = f"{lo:.2f} - {hi:.2f} s" if tl["kind"] == "duration" else (
            "wall clock of logging" if tl["kind"] == "timestamp" else f"{lo} - {hi}")
        print(f"  timeline {name} ({tl['kind']}): {tl['frames']} frames, {span}")
    if info.get("footer") is False:
        print("  note: the file has no footer: it may have been cut short after its last whole chunk, or "
              "written by an older rerun")
    for ent, comps in info["entities"].items():
        print(f"  {ent}: {', '.join(comps)}")
    return EXIT_OK


def cmd_export(args) -> int:
    from jaxfusion.io.maps import default_export_path, export_map, load_map

    if args.output:
        _output(args.output, "-o", folder=False, example="map")
    try:
        m = load_map(args.map)
    except ValueError as e:
        raise InputError(str(e)) from None
    try:
        files = export_map(m, args.format, args.output or default_export_path(args.map))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    for f in files:
        print(f)
    return EXIT_OK


# ---- parser -----------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxfusion", description=_plain(__doc__),
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1].replace("``", ""))
    sub = ap.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")

    p = sub.add_parser("demo", help="glass-pane scenario 1 end to end: table, PNG, rerun recording")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.set_defaults(fn=cmd_demo)

    def replay_args(p):
        p.add_argument("logs", nargs="+", metavar="LOG", help="jaxfusion log directories")
        p.add_argument("--config", help="JSON file of fusion settings: " + ", ".join(CONFIG_KEYS) + "; "
                       + _defaults_help())
        p.add_argument("--params", help="JSON file of calibrated sensor-model parameters (from `calibrate`)")
        p.add_argument("--dt", type=float, default=0.1, help="step length in seconds (default 0.1)")
        p.add_argument("--chunk-s", type=float, default=30.0, help="seconds of log per streamed chunk (default 30)")

    p = sub.add_parser("replay", help="replay logs through the fusion pipeline")
    replay_args(p)
    p.add_argument("--out", default="out/replay", help="output folder (maps, summary, recordings, state)")
    p.add_argument("--rolling", action="store_true",
                   help="map in the 6 m rolling window (the pipeline's default map) instead of replay's default, a "
                        "fixed grid around each log's poses that keeps the whole run")
    p.add_argument("--record-every", type=int, default=1, metavar="N",
                   help="log the map to a rerun recording every N chunks (0: no recording)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted replay from its last finished chunk (a finished one is left as it is)")
    p.add_argument("--mapper", choices=MAPPERS, default="inverse",
                   help="inverse: the fusion pipeline's map (default); forward: then fit the map that makes every "
                        "reading of the log most likely (Thrun's forward sensor model), started from it; the "
                        "pipeline's map is kept as NAME.inverse.map.npz (fixed grid only, not --rolling)")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="logs mapped at once, each in its own host thread (default: the usable cores on the CPU)")
    p.add_argument("--processes", type=_positive_int, default=None, metavar="N",
                   help="share the logs out over N processes on this host (a local jax.distributed job)")
    p.add_argument("--coordinator", metavar="HOST:PORT",
                   help="join a jax.distributed job whose process 0 listens at HOST:PORT (one command per "
                        "host, each with --num-processes and --process-id; 'auto' finds the job under SLURM); "
                        "each process maps its share of the logs, process 0 writes the summary")
    p.add_argument("--num-processes", type=_positive_int, default=None, metavar="N",
                   help="processes in the job (with --coordinator)")
    p.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's index in the job, 0 to N-1 (with --coordinator)")
    p.set_defaults(fn=cmd_replay)

    p = sub.add_parser("sweep", help="replay logs under a grid of parameter settings at once")
    replay_args(p)
    p.add_argument("--threshold", type=_floats, default=[0.6, 0.7, 0.8, 0.9],
                   help="comma-separated thresholds (default 0.6,0.7,0.8,0.9, up to the pipeline's default 0.9)")
    p.add_argument("--sigma-r", type=_floats, default=[0.03, 0.04, 0.05, 0.06], help="comma-separated marking widths (m)")
    p.add_argument("--out", help="folder for sweep.json")
    p.set_defaults(fn=cmd_sweep)

    p = sub.add_parser("calibrate", help="fit sensor-model parameters on logs or a seeded simulated run (optimistix)")
    p.add_argument("what", choices=["ultrasound", "underwater"],
                   help="ultrasound: beam-mixture range model + inverse model; underwater: absorption, reflection")
    p.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="ultrasound: jaxfusion logs (LOG...); underwater: Humminbird recordings (.DAT, .SON folder) or "
                        "jaxfusion logs with echo profiles (REC...), fitted from the bottom echo's level against depth")
    p.add_argument("--out", default="out/params.json", help="where to write the fitted parameters (JSON)")
    p.add_argument("--simulated", action="store_true",
                   help="fit the seeded simulated calibration run instead of recordings (--seed, --quick)")
    p.add_argument("--seed", type=int, default=1, help="--simulated: the run's seed")
    p.add_argument("--quick", action="store_true", help="--simulated: a shorter simulated run")
    p.add_argument("--max-steps", type=_positive_int, default=None, metavar="N",
                   help="step limit of each fit (default 200 for ultrasound's BFGS and Levenberg-Marquardt fits, "
                        "100 for underwater's Levenberg-Marquardt fit)")
    g = p.add_argument_group("ultrasound from logs (calibrate ultrasound LOG... --reference REF)")
    g.add_argument("--reference", metavar="REF",
                   help="the room's known layout: a map_server map .yaml (+ its image, as `jaxfusion export "
                        "--format occupancy-grid` writes), a .map.npz, or camera: the logs' own depth-camera layer, "
                        "used only in cells the camera observed")
    g.add_argument("--holdout", type=_holdout, default=0.3, metavar="F",
                   help="fraction of each log, its last part by time, held out of the fit and scored (default 0.3)")
    g.add_argument("--model", default="ForouherGaussian", choices=["ForouherGaussian", "TextbookModel", "LeeSonarModel"],
                   help="the mapper's inverse model to fit (default ForouherGaussian, the fusion pipeline's)")
    g = p.add_argument_group("underwater from recordings (calibrate underwater REC...)")
    g.add_argument("--temperature", type=_finite, default=None, metavar="DEG_C",
                   help="water temperature for Francois-Garrison (default 15 deg C)")
    g.add_argument("--salinity", type=_non_negative, default=None, metavar="PPT",
                   help="salinity for Francois-Garrison (default: the recording's water type, fresh 0.5 ppt, salt "
                        "35 ppt; fresh where it says nothing)")
    g.add_argument("--frequency", type=_positive, default=None, metavar="HZ",
                   help="sonar frequency for Francois-Garrison (default: the recording's, e.g. the Humminbird ping "
                        "header; a log's metadata frequency_hz; else 200000)")
    g.add_argument("--amplitude", choices=["auto", "db", "linear"], default="auto",
                   help="the samples are proportional to dB (Humminbird counts, auto's choice for them) or linear "
                        "echo strength (auto's choice for jaxfusion logs)")
    g.add_argument("--db-per-count", type=_positive, default=None, metavar="DB",
                   help="dB per count for --amplitude db (default 10 log10(1000)/255 = 0.1176, PyHum's)")
    g.add_argument("--beam", metavar="NAMES", help="comma-separated beams (.SON stems such as B001, or log sensor "
                                                   "ids) to fit (default: every down beam)")
    p.set_defaults(fn=cmd_calibrate)

    p = sub.add_parser("experiment", help="run a named experiment")
    p.add_argument("name", choices=["glass_panes", "lake_survey", "calibrate_sensors"], help="the experiment to run")
    p.add_argument("--out", help="output folder")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="further arguments for the experiment")
    p.set_defaults(fn=cmd_experiment)

    p = sub.add_parser("convert", help="convert a ROS 1 (.bag) or ROS 2 (.db3/.mcap) bag to a jaxfusion log",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Convert a ROS bag to a jaxfusion log. A sensor is a (topic, frame_id) pair: "
                                   "a topic that carries several frames\ngives one sensor per frame, "
                                   "with the id TOPIC:FRAME_ID.",
                       epilog="mounts file (JSON, or YAML for any other suffix), metres and radians:\n"
                              "  sonar_front: {x: 0.2, y: 0.1, z: 0.05, roll: 0, pitch: 0, yaw: 0.3}\n"
                              "  sonar_rear:  {x: -0.2, y: 0.0, z: 0.05, yaw: 3.1416, fov: 0.5, max_range: 3.0}\n"
                              "roll and pitch default to 0; fov (rad), min_range and max_range (m) replace the\n"
                              "values in that sensor's Range messages.\n\n"
                              "exit codes: 0 converted; 1 nothing converted (no log written; one line per cause);\n"
                              "2 bad usage; 3 a bag, mounts file or output that is not usable")
    p.add_argument("bag", help="the bag: a ROS 1 .bag file or a ROS 2 bag directory (.db3 / .mcap with metadata.yaml); "
                               "or a folder in the 8-sonar Pioneer text format (measurement.txt, poses.txt), whose "
                               "Map_reference_output.png becomes LOG.reference.map.npz beside the log")
    p.add_argument("-o", "--output", required=True, help="log directory to write")
    p.add_argument("--topics", nargs="*", help="topic names or message types to convert (default: all supported)")
    p.add_argument("--base-frame", default="base_link", help="robot frame the mounting poses are relative to")
    p.add_argument("--mounts", metavar="FILE",
                   help="JSON or YAML file: frame_id -> {x, y, z (m), roll, pitch, yaw (rad)} and optional fov "
                        "(rad), min_range, max_range (m); overrides /tf_static for those frames")
    p.add_argument("--static-pose", type=_static_pose, metavar="X,Y,YAW",
                   help="the robot stood still at X, Y (m) with heading YAW (rad) for the whole bag (for a bag "
                        "without odometry or dynamic /tf); write a negative X as --static-pose=-1,2,0")
    p.add_argument("--strict", action="store_true", help="exit 1 if any message could not be converted")
    p.set_defaults(fn=cmd_convert)

    p = sub.add_parser("terrain", help="terrain grid from a Humminbird recording, an NMEA log or a CSV of soundings",
                       description="The format is told from the file's content: a Humminbird recording (.DAT, "
                       ".SON or their folder), an NMEA-0183 log, a canboat NMEA-2000 CSV, or a table of soundings "
                       "with a header (or --columns). Echo-sounder soundings pass a quality step first: no-bottom "
                       "flags and zero depths dropped, a depth gate, a running median/MAD despiker (per file). Several "
                       "files make one survey in one UTM zone; --draft and --tide reduce the depths to a datum. "
                       "The summary gives the crossing statistics between the files (lines) and of same-line revisits. "
                       "NMEA depths are below the waterline where the log says so (DPT with a positive transducer "
                       "offset, DBS), else below the transducer; one depth sentence kind is kept per fix (DPT over "
                       "DBS over DBT).")
    p.add_argument("sources", nargs="+", metavar="SRC",
                   help="a recording, a folder of recordings (its files in a sounding format, sorted by name; a "
                        "Humminbird folder is one recording) or a pattern such as 'day1/*.csv'; several make one "
                        "survey: one frame, one grid, each file a line for the crossing statistics")
    p.add_argument("-o", "--output", required=True, help="terrain map .npz to write")
    p.add_argument("--resolution", type=_resolution, default=0.5, metavar="M|auto",
                   help="cell size in metres (default 0.5), or auto: the coarsest round size at which a "
                        "sounding at the 10th-percentile depth lights a cell centre (footprint 2 d tan(fov/2) "
                        "over sqrt 2), no finer than half the along-track step, coarsened to fit --max-cells; "
                        "the summary prints the value and why")
    p.add_argument("--fov", type=_fov, default=20.0, metavar="DEG",
                   help="the sounder's cone, full angle in degrees (default 20)")
    p.add_argument("--max-cells", type=_positive_int, default=40_000_000, metavar="N",
                   help="refuse grids of more cells than N (memory; default 40000000)")
    p.add_argument("--window", type=_window, default=None, metavar="M|none",
                   help="map an M-metre square of the track around where it revisits itself most, or none for "
                        "the whole track (default: 300 for NMEA logs, none for tables; Humminbird: whole)")
    p.add_argument("--straight-only", action="store_true",
                   help="drop the turns (Lee et al.'s straight-segment filter) from the recorded heading, else "
                        "from the course over ground; the summary counts what it removed (default: off, as a "
                        "down-looking sounder's depth does not depend on the heading)")
    p.add_argument("--epsg", metavar="CODE",
                   help="EPSG code of a table's easting/northing (e.g. 25832), so the terrain carries that CRS; "
                        "lat/lon sources go to their UTM zone")
    p.add_argument("--columns", metavar="MAP",
                   help="0-based columns of a table without a usable header, e.g. time=0,lat=1,lon=2,depth=3,quality=4 "
                        "(fields: time, lat, lon, x, y, depth, quality, heading)")
    p.add_argument("--max-depth", type=_non_negative, default=200.0, metavar="M",
                   help="drop echo-sounder depths beyond M metres (default 200; 0: off)")
    p.add_argument("--despike", type=_despike_window, default=11, metavar="N",
                   help="running median/MAD despiker window in soundings (odd, default 11; 0: off)")
    p.add_argument("--draft", type=_non_negative, default=0.0, metavar="M",
                   help="transducer depth below the waterline in metres, added to every depth (default 0)")
    p.add_argument("--tide", metavar="FILE",
                   help="tide table (time, height above the datum in m; CSV or columns, header optional; times ISO "
                        "8601 or Unix seconds, UTC without a zone): depths reduced to its datum, depth + draft - "
                        "tide(t), linearly interpolated; soundings outside its time span are dropped and counted; "
                        "NMEA-0183 UTC times of day go on the table's day")
    p.add_argument("--tide-offset", type=_finite, default=0.0, metavar="S",
                   help="seconds added to the tide table's times (e.g. -7200 for a table in UTC+2 local time "
                        "written without a zone)")
    p.add_argument("--crossing-radius", type=_positive, default=1.0, metavar="M",
                   help="soundings closer than M metres pair up in the crossing statistics (default 1)")
    p.add_argument("--revisit-after", type=_non_negative, default=300.0, metavar="S",
                   help="same-line revisits must lie S seconds apart (default 300; rows for a file without time)")
    p.set_defaults(fn=cmd_terrain)

    p = sub.add_parser("inspect", help="entities, time range and frames of a rerun recording")
    p.add_argument("recording", help="the rerun recording (.rrd) to inspect")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_inspect)

    p = sub.add_parser("export", help="export a map (.map.npz from replay or terrain)")
    p.add_argument("map", help="the map to export: a .map.npz written by replay or terrain")
    p.add_argument("--format", required=True, choices=["costmap", "occupancy-grid", "geotiff"])
    p.add_argument("-o", "--output", help="output path without extension (default: next to the map)")
    p.set_defaults(fn=cmd_export)
    return ap


def _plain(doc: str) -> str:
    """A docstring's first paragraph as one line of plain text for ``--help`` (no reST markup)."""
    first = doc.strip().split("\n\n")[0]
    return " ".join(first.replace("``", "").split())


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    if args.fn not in (cmd_inspect, cmd_export):  # the two that compile nothing start without JAX
        from jaxfusion.cache import enable_compilation_cache

        enable_compilation_cache()  # JAXFUSION_CACHE_DIR moves it or switches it off
    try:
        return int(args.fn(args) or 0)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`jaxfusion inspect x.rrd | head`): no traceback, and none at
        # exit either, when Python flushes the closed stdout once more
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        return EXIT_FAILED


if __name__ == "__main__":
    raise SystemExit(main())
