"""Replay jobs as ``jaxfusion replay`` and ``jaxfusion sweep`` run them, as library calls.

* :func:`replay_to_folder`: one log on its own fixed grid (its robot poses plus the sensors'
  reach; or a rolling window), written to an output folder: the map ``<name>.map.npz``
  (:func:`jaxfusion.io.maps.save_map`), a rerun recording ``<name>.rrd``
  (:class:`jaxfusion.viz.record.SegmentedRecorder`: the map every few chunks, the robot's pose,
  path and cones at every step of those chunks, on the ``time`` timeline in seconds since the
  log's start) and the resumable state ``<name>.state/``.  The recording is written one segment
  per chunk beside the chunk's state, each before the state says the chunk is done, and the
  ``.rrd`` is assembled from them at the end (atomically), so a run killed at any point and
  resumed writes every frame an uninterrupted run writes, and the same summary.  Resuming a
  finished log (``<name>.state/done.json`` with the same settings, its map and recording
  there) writes nothing.
* :func:`replay_logs_to_folder`: several logs, each as :func:`replay_to_folder` maps it,
  ``workers`` of them at once in host threads, and ``replay_summary.json``; first it removes
  the temporary files (``.tmp-*``) an interrupted run left in the folder (one run per output
  folder at a time).  Each log keeps its
  own grid, so logs are not batched together (:func:`jaxfusion.replay.replay` batches logs
  that share one grid); a log's map is the same whichever thread maps it and whatever else
  runs beside it.
* :func:`sweep_table`: logs replayed under every combination of swept parameter values (one
  vmapped :func:`jaxfusion.replay.replay`), one row per combination.

A log that cannot be opened or replayed does not stop the others: its :class:`LogReplay`
holds the error (which names the file) and the summary lists it under ``failed``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import pathlib
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION
from jaxfusion.indoor import camera_layer
from jaxfusion.indoor import defaults as D
from jaxfusion.indoor.fusion import FusionParams, merged_jit
from jaxfusion.io.atomic import atomic_bytes, atomic_write_if_changed, remove_leftovers
from jaxfusion.io.log import LogError
from jaxfusion.replay.driver import (
    FileLogSource,
    _check_workers,
    default_workers,
    metrics_by_name,
    params_fingerprint,
    replay,
    sweep_params,
)
from jaxfusion.replay.forward import check_mapper

#: the summary :func:`replay_logs_to_folder` writes in its output folder
SUMMARY_FILE = "replay_summary.json"
#: the note in ``<name>.state/`` that says a log's run finished (its summary entry and settings)
DONE_FILE = "done.json"
#: the folder in ``<name>.state/`` of the recording's per-chunk segments while a run is going on
SEGMENTS_DIR = "recording"
#: the table :meth:`SweepTable.save` writes in its folder
SWEEP_FILE = "sweep.json"

Progress = Callable[[str], Callable[[int, int], None]]


def _json_bytes(obj) -> bytes:
    return json.dumps(obj, indent=2, default=float).encode()


def _write_json(path: pathlib.Path, obj) -> pathlib.Path:
    return atomic_bytes(path, _json_bytes(obj))


@dataclasses.dataclass(frozen=True)
class LogReplay:
    """What :func:`replay_to_folder` did with one log.

    Attributes:
        path: the log directory as given.
        name: the log's name (its directory name); the output files are named after it.
        error: why the log could not be mapped (names the file), or None.
        bad_input: the failure is the log's own: it could not be opened as a jaxfusion log (not
            one, missing, corrupt, no robot poses) or a table of it could not be read
            (:class:`jaxfusion.io.log.LogError`); ``jaxfusion replay`` exits 3 when every
            log fails so.  False for a log that failed while it was mapped for another reason.
        map: the map file written (None when failed).
        recording: the rerun recording written, or None (no recording asked for, a rolling
            map, or failed).
        occupied_cells, known_cells: cells of the merged map that are occupied / observed.
        readings: the summed per-step metrics of the run (:data:`jaxfusion.replay.METRIC_NAMES`
            but ``observed_cells``), ints.
        points_cut: camera points cut after down-sampling (:attr:`FileLogSource.points_cut`).
        complete: ``resume`` found the log mapped already, with the same settings: nothing was
            run and no file was written (the other fields are those of the finished run).
        forward: with ``mapper="forward"``, the forward-model fit's record
            (:meth:`jaxfusion.replay.forward.ForwardReplay.summary`); ``map`` is then the forward
            map and ``inverse_map`` the inverse pipeline's, which started it.
        inverse_map: the inverse pipeline's map when ``map`` is the forward one, else None.
    """

    path: pathlib.Path
    name: str
    error: str | None = None
    bad_input: bool = False
    map: pathlib.Path | None = None
    recording: pathlib.Path | None = None
    occupied_cells: int = 0
    known_cells: int = 0
    readings: dict = dataclasses.field(default_factory=dict)
    points_cut: int = 0
    complete: bool = False
    forward: dict | None = None
    inverse_map: pathlib.Path | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    def summary_entry(self) -> dict:
        """The log's entry under ``logs`` in ``replay_summary.json``."""
        entry = dict(map=str(self.map), occupied_cells=self.occupied_cells, known_cells=self.known_cells,
                     readings=dict(self.readings), points_cut=self.points_cut,
                     recording=str(self.recording) if self.recording is not None else None)
        if self.forward is not None:
            entry.update(mapper="forward", forward=dict(self.forward), inverse_map=str(self.inverse_map))
        return entry


def replay_to_folder(log, params: FusionParams, out, *, dt: float = 0.1, chunk_s: float = 30.0,
                     rolling: bool = False, record_every: int = 1, resume: bool = False,
                     progress: Progress | None = None, mapper: str = "inverse") -> LogReplay:
    """Map one jaxfusion log into the folder ``out`` (see the module docs).

    Args:
        log: a jaxfusion log directory.
        params: the fusion settings (one configuration).
        out: the output folder (exists already, as :func:`replay_logs_to_folder` makes it).
        dt, chunk_s: step length and seconds of log per chunk (s), as :func:`replay`.
        rolling: map in ``params``' rolling window instead of a fixed grid around the poses
            (``params.update.max_range + 0.5`` m of margin); no recording then.
        record_every: log the merged map to ``<name>.rrd`` every this many chunks, with the
            robot and the cones of each of their steps (0: no recording).
        resume: continue from the state saved in ``<name>.state/`` by an interrupted run
            (nothing is written when the run finished already); without it an earlier run's
            ``<name>.state/`` is removed first.
        progress: ``progress(name)`` returns the ``callback(done, total)`` of this log's
            chunks, called once the log is open.
        mapper: ``"inverse"`` (the fusion pipeline's map) or ``"forward"``: then the
            pipeline's map is the start of a forward-model fit over every reading of the log
            (:mod:`jaxfusion.replay.forward`), ``<name>.map.npz`` is the forward map and
            ``<name>.inverse.map.npz`` the pipeline's; the cells the readings leave to the prior
            take the pipeline's state, with camera cells only within the inverse model's range
            band of a decided surface (:func:`jaxfusion.indoor.forward.fallback_for`).  Needs
            the fixed grid (not ``rolling``).

    Returns:
        A :class:`LogReplay`; a log that cannot be opened or replayed gives one with
        ``error`` set (``ValueError``, ``KeyError`` and ``OSError`` are caught).

    Raises:
        ValueError: for an unknown ``mapper``, or ``mapper="forward"`` with ``rolling``.
    """
    check_mapper(mapper, rolling=rolling)
    path, out = pathlib.Path(log), pathlib.Path(out)
    try:
        src = FileLogSource(path, dt=dt, chunk_s=chunk_s, frame_every=params.preprocess.frame_every,
                            sensors=params.sensor_ids, sensor_fov=params.sensor_fov)
    except (ValueError, KeyError, OSError) as e:
        return LogReplay(path=path, name=path.name, error=str(e), bad_input=True)
    p = params
    grid = None
    if not rolling:
        grid = src.fixed_grid(params.update.window.resolution, params.update.max_range + 0.5)
        p = dataclasses.replace(params, rolling=False)
    state_dir = out / f"{src.name}.state"
    map_file, rrd_file = out / f"{src.name}.map.npz", out / f"{src.name}.rrd"
    recording = rrd_file if record_every > 0 and grid is not None else None
    key = resume_key(src.name, dt, chunk_s, rolling, record_every, p, mapper)
    if resume:
        done = _finished(state_dir, key, map_file, recording)
        if done is not None:  # nothing left to do: every file stays as it is
            return LogReplay(path=path, name=src.name, map=map_file, recording=recording, complete=True,
                             occupied_cells=int(done["occupied_cells"]), known_cells=int(done["known_cells"]),
                             readings={k: int(v) for k, v in done["readings"].items()},
                             points_cut=int(done["points_cut"]), forward=done.get("forward"),
                             inverse_map=None if done.get("inverse_map") is None else pathlib.Path(done["inverse_map"]))
    elif state_dir.exists():  # a new run: nothing of an earlier one may be resumed into it later
        shutil.rmtree(state_dir)
    recorder = None
    if recording is not None:
        from jaxfusion.viz.record import GATE_COLOURS, GATE_PANEL, KIND_COLOURS, PlotPanel, SegmentedRecorder

        plots = [PlotPanel("occupied cells", ("metrics/occupied_cells",)),
                 PlotPanel("gate cases per recorded chunk (beams)", ("metrics/gate_A", "metrics/gate_B", "metrics/gate_C")),
                 GATE_PANEL]
        recorder = SegmentedRecorder(rrd_file, grid, state_dir / SEGMENTS_DIR, plots=plots)
        # the gate cases in the colours of the cones and of the per-step gate panel
        recorder.style_series("metrics/occupied_cells", "occupied cells (fused map)", KIND_COLOURS["fused"])
        for k, case in enumerate(("A", "B", "C"), start=1):
            recorder.style_series(f"metrics/gate_{case}", case, GATE_COLOURS[k])

    last = {}  # the step and time (s since the log's start) of the chunk's last step within the log
    next_chunk = [0]

    def on_steps(ci, parts, gate):
        if ci != next_chunk[0]:  # a resumed run: carry on the path of the segments written already
            last.clear()
            last.update(recorder.restore(ci))
        recorder.begin_segment(ci)
        _record_steps(recorder, parts[0], gate[0, 0], first_step=ci * src.steps_per_chunk, dt=src.dt,
                      span=src.t1 - src.t0, full=ci % record_every == 0, last=last)

    def on_chunk(ci, states, m):
        if recorder is None:
            return
        if ci % record_every == 0 and "step" in last:
            import jax

            st = jax.tree_util.tree_map(lambda a: a[0, 0], states)
            mm = merged_jit(p, st)
            layer = np.asarray(camera_layer(st.voxels, p.voxels))  # unknown where the camera never looked
            recorder.set_time(last["step"], last["time"])
            recorder.log_path()
            recorder.log_maps(np.asarray(mm.costmap), layer, np.asarray(mm.us_prob))
            gate = {k: v[0, 0] for k, v in metrics_by_name(m).items()}
            recorder.log_metrics({"occupied_cells": float(np.asarray(mm.occupied).sum()),
                                  "gate_C": float(gate["gate_C"].sum()), "gate_A": float(gate["gate_A"].sum()),
                                  "gate_B": float(gate["gate_B"].sum())})
        recorder.commit_segment(dict(last))  # before the driver saves the chunk's state
        next_chunk[0] = ci + 1

    from jaxfusion.io.maps import save_map

    try:
        res = replay([src], p, dt=dt, chunk_s=chunk_s, grid=grid, out_dir=state_dir,
                     resume=resume, on_chunk=on_chunk, on_steps=None if recorder is None else on_steps,
                     progress=None if progress is None else progress(src.name),
                     workers=1)
        if recorder is not None:
            recorder.assemble(src.n_chunks)
        m = res.merged(p)
        origin = np.asarray(res.states.grid.origin)[0, 0]
        res_m = p.update.window.resolution
        occupied, known = int(np.asarray(m.occupied).sum()), int(np.asarray(m.known).sum())
        forward = inverse_map = None
        if mapper == "forward":
            from jaxfusion.replay.forward import forward_map_of_log

            cam = np.asarray(m.camera_occupied) if p.use_camera else None
            # cells the readings leave to the prior keep the pipeline's state (forward_map's fallback:
            # within the inverse model's band of a decided surface with a camera, everywhere without)
            fr = forward_map_of_log(src, grid, np.asarray(m.us_prob), camera_occupied=cam,
                                    fallback_occupied=np.asarray(m.occupied), inverse_model=p.model)
            inverse_map = save_map(out / f"{src.name}.inverse.map.npz", costmap=np.asarray(m.costmap),
                                   origin=origin, resolution=res_m, us_prob=np.asarray(m.us_prob))
            costmap = np.where(fr.occupied, LETHAL, np.where(fr.known, FREE_COST, NO_INFORMATION)).astype(np.uint8)
            map_path = save_map(map_file, costmap=costmap, origin=origin, resolution=res_m, us_prob=fr.prob)
            forward, occupied, known = fr.summary(), int(fr.occupied.sum()), int(fr.known.sum())
        else:
            map_path = save_map(map_file, costmap=np.asarray(m.costmap), origin=origin, resolution=res_m,
                                us_prob=np.asarray(m.us_prob))
    except (ValueError, KeyError, OSError) as e:
        return LogReplay(path=path, name=src.name, error=str(e), bad_input=isinstance(e, LogError))
    finally:
        if recorder is not None:
            recorder.close()
    readings = {k: int(v.sum()) for k, v in res.step_metrics.items() if k != "observed_cells"}
    run = LogReplay(path=path, name=src.name, map=map_path, recording=recording,
                    occupied_cells=occupied, known_cells=known, readings=readings, points_cut=src.points_cut,
                    forward=forward, inverse_map=inverse_map)
    # the run is done once this note is written; the segments are in the recording by then
    _write_json(state_dir / DONE_FILE, {"key": key, "occupied_cells": run.occupied_cells,
                                        "known_cells": run.known_cells, "readings": readings,
                                        "points_cut": run.points_cut, "forward": forward,
                                        "inverse_map": None if inverse_map is None else str(inverse_map)})
    shutil.rmtree(state_dir / SEGMENTS_DIR, ignore_errors=True)
    return run


def resume_key(name: str, dt: float, chunk_s: float, rolling: bool, record_every: int, params: FusionParams,
               mapper: str) -> str:
    """What a finished replay folder must match for ``--resume`` to leave it as it is: the log,
    the step, the chunks, the window, the recording, the settings and the mapper; a forward map
    also depends on its fallback rule (:mod:`jaxfusion.indoor.defaults`), so a folder finished
    under another rule is redone."""
    how = mapper if mapper != "forward" else f"forward:{D.FORWARD_FALLBACK_FUSED}/{D.FORWARD_FALLBACK_ULTRASOUND}"
    return hashlib.sha256(json.dumps([name, float(dt), float(chunk_s), bool(rolling), int(record_every),
                                      params_fingerprint(params), how]).encode()).hexdigest()


def _finished(state_dir: pathlib.Path, key: str, map_file: pathlib.Path, recording) -> dict | None:
    """The note of a run that finished with the same settings (``key``) and whose map (and
    recording, and with the forward mapper the inverse map) are there, else None."""
    try:
        done = json.loads((state_dir / DONE_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(done, dict) or done.get("key") != key or not map_file.is_file():
        return None
    if recording is not None and not pathlib.Path(recording).is_file():
        return None
    if done.get("inverse_map") is not None and not pathlib.Path(done["inverse_map"]).is_file():
        return None
    need = {"occupied_cells", "known_cells", "readings", "points_cut"}
    return done if need <= set(done) and isinstance(done["readings"], dict) else None


def _record_steps(recorder, steps, gate, *, first_step: int, dt: float, span: float, full: bool, last: dict) -> None:
    """Record one chunk's steps of a log (a :class:`jaxfusion.replay.ChunkSteps`; ``gate``
    ``(steps, max_beams)``) at the log's own times: the steps whose ``dt`` bin starts within
    the log's ``span`` (s), numbered from ``first_step``.  With ``full`` each step's robot pose
    and cones (its readings only, not the padding); else the poses only join the path.
    ``last`` gets the ``step`` and ``time`` of the last step recorded."""
    from jaxfusion.viz.record import cone_radius, distinct_times

    t = np.asarray(steps.time, np.float64)
    keep = np.nonzero(np.isfinite(t) & (t - dt <= span + 1e-9))[0]
    if keep.size == 0:
        return
    t = t.copy()
    t[keep] = distinct_times(t[keep], dt)  # the sub-steps of one bin get times of their own
    robot = np.asarray(steps.obs.robot)
    if not full:
        recorder.extend_path(robot[keep, :2])
    else:
        b = steps.obs.beams
        x, y, yaw, fov = (np.asarray(v) for v in (b.x, b.y, b.yaw, b.fov))
        radius = cone_radius(b.range, b.min_range, b.max_range)
        for k in keep:
            n = int(steps.readings[k])
            recorder.set_time(first_step + int(k), float(t[k]))
            recorder.log_pose(robot[k], path=False)
            recorder.log_beams(x[k, :n], y[k, :n], yaw[k, :n], fov[k, :n], radius[k, :n], gate[k, :n])
    last["step"], last["time"] = first_step + int(keep[-1]), float(t[keep[-1]])


@dataclasses.dataclass(frozen=True)
class FolderReplay:
    """What :func:`replay_logs_to_folder` returns.

    Attributes:
        runs: one :class:`LogReplay` per log, in the order given.
        summary: the contents of ``replay_summary.json``: ``{"logs": {path: entry},
            "failed": {path: error}}``, logs in the order given.
        summary_path: where the summary was written.
        removed: the temporary files (``.tmp-*``) of an interrupted run that were removed
            from the output folder before this one started.
    """

    runs: list
    summary: dict
    summary_path: pathlib.Path
    removed: list = dataclasses.field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Every log was found mapped already (a ``resume`` of a finished folder): nothing was
        written."""
        return bool(self.runs) and all(r.complete for r in self.runs)

    @property
    def failed(self) -> list:
        """The runs that failed."""
        return [r for r in self.runs if not r.ok]


def replay_logs_to_folder(logs: Sequence, params: FusionParams, out, *, workers: int | None = None,
                          on_done: Callable[[LogReplay], None] | None = None, dt: float = 0.1,
                          chunk_s: float = 30.0, rolling: bool = False, record_every: int = 1,
                          resume: bool = False, progress: Progress | None = None,
                          mapper: str = "inverse") -> FolderReplay:
    """Map every log into ``out`` as :func:`replay_to_folder` does, ``workers`` logs at once,
    each in its own host thread, then write ``out/replay_summary.json``.

    XLA runs most of a step's per-cell loops on one thread, so a second log keeps a second
    core busy; each log's map is the same as when it is mapped alone.

    Args:
        logs: jaxfusion log directories.
        params, dt, chunk_s, rolling, record_every, resume, progress, mapper: as
            :func:`replay_to_folder`.
        out: the output folder (created).
        workers: logs mapped at once (a positive int; default :func:`default_workers`, at most
            the number of logs); with 1 every log is mapped in the calling thread.
        on_done: ``callback(LogReplay)`` as each log finishes, in the thread that mapped it
            (e.g. to print a line per log).

    Returns:
        A :class:`FolderReplay`.

    Raises:
        ValueError: for ``workers`` that is not a positive int, and as :func:`replay_to_folder`
            for ``mapper``.
    """
    _check_workers(workers)
    check_mapper(mapper, rolling=rolling)
    paths = [pathlib.Path(p) for p in logs]
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # temporary files of a run that was killed: out/, out/<log>.state/, its recording segments
    removed = remove_leftovers(out, depth=3)
    runs = _map_logs(paths, params, out, workers=workers, on_done=on_done, dt=dt, chunk_s=chunk_s,
                     rolling=rolling, record_every=record_every, resume=resume, progress=progress, mapper=mapper)
    summary, summary_path = _summary(paths, runs, out)
    return FolderReplay(runs=runs, summary=summary, summary_path=summary_path, removed=removed)


def _map_logs(paths: list, params: FusionParams, out: pathlib.Path, *, workers: int | None,
              on_done: Callable[[LogReplay], None] | None, **kw) -> list:
    """:func:`replay_to_folder` of every path, ``workers`` at once in host threads (also the
    part of :func:`jaxfusion.replay.distributed.replay_logs_distributed` each process runs)."""
    _check_workers(workers)
    n = min(workers if workers is not None else default_workers(), len(paths))

    def one(path):
        run = replay_to_folder(path, params, out, **kw)
        if on_done is not None:
            on_done(run)
        return run

    if n > 1:
        with ThreadPoolExecutor(max_workers=n, thread_name_prefix="jaxfusion-replay-log") as pool:
            return list(pool.map(one, paths))
    return [one(path) for path in paths]


def _summary(paths: list, runs: list, out: pathlib.Path) -> tuple[dict, pathlib.Path]:
    """``replay_summary.json`` of the runs (the logs in the order given), written to ``out``."""
    summary = {"logs": {}, "failed": {}}
    for path, run in zip(paths, runs):
        if run.ok:
            summary["logs"][str(path)] = run.summary_entry()
        else:
            summary["failed"][str(path)] = run.error
    # an unchanged summary (a --resume of a finished folder) is left as it is, byte for byte
    return summary, atomic_write_if_changed(out / SUMMARY_FILE, _json_bytes(summary))


@dataclasses.dataclass(frozen=True)
class SweepTable:
    """What :func:`sweep_table` returns.

    Attributes:
        names: the logs that ran, in order.
        rows: one dict per combination, in :func:`itertools.product` order of the swept
            values: each swept value under its field name (the last part of its path, e.g.
            ``sigma_r`` for ``model__sigma_r``), ``occupied_cells`` (a list, one count per
            log) and ``gate_C`` (beams of gate case C, all logs together).  Empty when no log
            ran.
        failed: ``[(source, error message)]`` as :attr:`ReplayResult.failed`.
    """

    names: list
    rows: list
    failed: list

    def to_json(self) -> dict:
        """``{"logs": names, "rows": rows, "failed": {source: error}}``."""
        return {"logs": self.names, "rows": self.rows, "failed": dict(self.failed)}

    def save(self, folder) -> pathlib.Path:
        """Write :meth:`to_json` to ``folder/sweep.json`` atomically; returns the path."""
        return _write_json(pathlib.Path(folder) / SWEEP_FILE, self.to_json())


def sweep_table(sources: Sequence, params: FusionParams, *, dt: float = 0.1, chunk_s: float = 30.0,
                progress: Callable[[int, int], None] | None = None, **values) -> SweepTable:
    """Replay ``sources`` under every combination of the swept values at once (one vmapped
    :func:`replay` over the :func:`sweep_params` configurations) and tabulate the maps.

    Args:
        sources, dt, chunk_s, progress: as :func:`replay`.
        params: the base configuration.
        **values: lists of values by field path, as :func:`sweep_params` takes them
            (``threshold=[0.6, 0.7]``, ``model__sigma_r=[0.03, 0.04]``); every combination is
            run, the first keyword varying slowest.

    Returns:
        A :class:`SweepTable`.

    Raises:
        ValueError: for two swept paths ending in the same field name, or what
            :func:`sweep_params` refuses.
    """
    labels = [key.split("__")[-1] for key in values]
    if len(set(labels)) != len(labels):
        raise ValueError(f"swept fields must end in different names, got {list(values)}")
    combos = list(itertools.product(*values.values()))
    ps = sweep_params(params, **{key: [c[k] for c in combos] for k, key in enumerate(values)})
    res = replay(sources, ps, dt=dt, chunk_s=chunk_s, progress=progress)
    rows = []
    if res.names:
        for c, combo in enumerate(combos):
            occ = [int(np.asarray(res.merged(ps, i, c).occupied).sum()) for i in range(len(res.names))]
            gate_c = int(res.step_metrics["gate_C"][:, c].sum())
            rows.append({**dict(zip(labels, combo)), "occupied_cells": occ, "gate_C": gate_c})
    return SweepTable(names=list(res.names), rows=rows, failed=list(res.failed))


__all__ = ["SUMMARY_FILE", "SWEEP_FILE", "LogReplay", "replay_to_folder", "FolderReplay", "replay_logs_to_folder",
           "SweepTable", "sweep_table"]
