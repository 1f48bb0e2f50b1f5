"""Batched replay of logged runs: many logs, many configurations, streamed in time chunks.

:func:`replay` runs the fusion pipeline (:func:`jaxfusion.step`) over ``N`` logs at once:
``lax.scan`` over the steps of a time chunk, ``vmap`` over logs (shorter logs are padded with
steps that carry no readings and keep the last pose, so they change nothing) and, for
parameter sweeps, ``vmap`` over ``C`` configurations.  Time is streamed: only one chunk of
observations (``chunk_s`` seconds) is on the device at a time, so an hour-long log never
has to fit in device memory.

On the CPU the logs are split into ``workers`` contiguous groups (default: one per usable
core), each stepped by its own host thread; a step's per-cell loops run on one XLA thread, so
this is what uses the other cores.  Steps a log spends past its end (padding) report no
readings, whichever logs share them.

With several devices (GPUs, or CPU devices forced with
``XLA_FLAGS=--xla_force_host_platform_device_count=N``) the log axis is sharded over a
one-axis ``jax.sharding.Mesh`` with an ``Auto`` axis; the results equal the unsharded run.

With ``out_dir`` the state after each chunk is saved atomically (``replay_state.npz``, no
pickle), in one file with the per-step metrics so far, the sources' counters and a JSON note
of the chunk reached; ``resume=True`` continues from there, so an interrupted replay loses
nothing it had finished.  ``on_chunk`` runs before the state of its chunk is saved, so what it
writes for a chunk (a recording's segment) is on disk whenever the state says the chunk is done.

A source that cannot be opened or read (a corrupt or truncated log, timestamps going
backwards, a sensor without a mounting pose) does not stop the batch: it is listed in
:attr:`ReplayResult.failed` with the error, which names the file and the row, and the other
logs go on.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxfusion.core.beams import Beams
from jaxfusion.core.grid import Grid, grid_2d
from jaxfusion.core.update import logit
from jaxfusion.frames import as_pose_matrix, compose_mount, pose_matrix
from jaxfusion.indoor.fusion import FusionParams, FusionState, Observation, init_state, merged, step_many
from jaxfusion.indoor.fusion import run as _run_log
from jaxfusion.indoor.preprocess import frame_ordinals, keep_frame, voxel_downsample
from jaxfusion.io.atomic import atomic_path
from jaxfusion.replay.timeline import build_timeline, observations_from_simlog

# ---- sources ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ChunkSteps:
    """One log's steps of a time chunk, on the host: what a source's ``chunk_steps`` returns.

    Attributes:
        obs: the :class:`Observation` steps ``(steps, ...)``, padded as :func:`pad_observation` pads.
        readings: ``(steps,)`` int32, the ultrasound readings of each step; they fill the
            first beams of the step, the rest is padding.
        time: ``(steps,)`` float64 end time of each step (s since the log's start), NaN for a
            step past the log's end or when the source does not know it.
    """

    obs: Observation
    readings: np.ndarray
    time: np.ndarray


class ObservationSource:
    """A log already turned into stacked :class:`Observation` steps (in host memory).

    Args:
        name: the log's name.
        obs: :class:`Observation` steps stacked along a leading time axis ``(T, ...)``.
        readings: optional ``(T,)`` ints, the ultrasound readings of each step (the
            ``readings_per_step`` of :class:`jaxfusion.replay.timeline.TimelineInfo`): the
            replay counts the rest of a step's beams as padding, not as ignored readings.
            Default: the beams whose range is not NaN (a NaN reading cannot be told from
            padding then, and is not counted).
        step_time: optional ``(T,)`` end time of each step (s since the log's start, the
            ``step_time`` of :class:`jaxfusion.replay.timeline.TimelineInfo`); default unknown
            (NaN).
    """

    def __init__(self, name: str, obs: Observation, readings=None, step_time=None):
        self.name = name
        self._obs = jax.tree_util.tree_map(np.asarray, obs)
        self.n_steps = int(self._obs.robot.shape[0])
        if readings is None:
            readings = _non_nan_beams(self._obs)
        readings = np.asarray(readings)
        if readings.shape != (self.n_steps,) or not np.issubdtype(readings.dtype, np.integer):
            raise ValueError(f"readings must be ({self.n_steps},) ints, got shape {readings.shape} "
                             f"dtype {readings.dtype}")
        self._readings = readings.astype(np.int32)
        self._time = np.full(self.n_steps, np.nan) if step_time is None else np.asarray(step_time, np.float64)
        if self._time.shape != (self.n_steps,):
            raise ValueError(f"step_time must have shape ({self.n_steps},), got {self._time.shape}")
        self.max_beams = int(self._obs.beams.range.shape[1])
        self.max_points = int(self._obs.cloud.shape[1])
        self.first_pose = self._obs.robot[0]

    @property
    def observations(self) -> Observation:
        """Every step of the log (host NumPy arrays, leading axis ``n_steps``); read-only."""
        return self._obs

    def fixed_grid(self, resolution: float, margin: float) -> Grid:
        """The fixed 2D grid of a replay of this log: its robot positions plus ``margin``
        metres on each side, at ``resolution`` metres (see :func:`grid_around`)."""
        r = np.asarray(self._obs.robot)
        return grid_around(r[:, 0], r[:, 1], resolution, margin)

    def chunk(self, i: int, steps: int, max_beams: int, max_points: int) -> Observation:
        """Steps ``[i * steps, (i + 1) * steps)``, padded with no-op steps past the end."""
        return self.chunk_steps(i, steps, max_beams, max_points).obs

    def chunk_steps(self, i: int, steps: int, max_beams: int, max_points: int) -> ChunkSteps:
        """:meth:`chunk` with the readings and the time of each of its steps (0 and NaN past the end)."""
        lo, hi = i * steps, min((i + 1) * steps, self.n_steps)
        o = jax.tree_util.tree_map(lambda a: a[lo:hi], self._obs)
        n = np.zeros(steps, np.int32)
        n[:max(hi - lo, 0)] = self._readings[lo:hi]
        t = np.full(steps, np.nan)
        t[:max(hi - lo, 0)] = self._time[lo:hi]
        return ChunkSteps(pad_observation(o, steps, max_beams, max_points, last_pose=self._obs.robot[max(hi - 1, 0)]),
                          n, t)


def _non_nan_beams(obs: Observation) -> np.ndarray:
    """``(T,)`` int32: the beams of each step whose range is not NaN."""
    return np.sum(~np.isnan(np.asarray(obs.beams.range)), axis=-1).astype(np.int32)


def simlog_source(log, *, dt: float = 0.1, **kw) -> ObservationSource:
    """A :class:`ObservationSource` for a simulated :class:`jaxfusion.sim.indoor.SimLog`."""
    obs, info = observations_from_simlog(log, dt=dt, **kw)
    return ObservationSource(f"{log.name}-seed{log.seed}", obs, readings=info.readings_per_step,
                             step_time=info.step_time)


def grid_around(x, y, resolution: float, margin: float) -> Grid:
    """A fixed 2D grid covering the points ``(x, y)`` (m) plus ``margin`` metres on every side,
    at least 8 cells wide and high; its origin is the lower-left corner of that box.

    Args:
        x, y: ``(K,)`` positions (m), e.g. a log's robot poses.
        resolution: cell size (m).
        margin: metres added on each side (for the sensors' reach, e.g. ``max_range + 0.5``).

    Raises:
        ValueError: for no points, or a resolution that is not positive (from
            :func:`jaxfusion.core.grid.grid_2d`).
    """
    x, y = np.asarray(x), np.asarray(y)
    if x.size == 0 or y.size == 0:
        raise ValueError(f"x and y must hold at least one point, got shapes {x.shape} and {y.shape}")
    res = resolution
    x0, y0 = float(np.min(x)) - margin, float(np.min(y)) - margin
    w, h = float(np.max(x)) - x0 + margin, float(np.max(y)) - y0 + margin
    return grid_2d(max(w, res * 8), max(h, res * 8), res, origin=(x0, y0))


def _interp_pose(t_query, t, x, y, yaw):
    yaw_u = np.unwrap(yaw)
    if len(t) == 1:
        return np.full_like(t_query, x[0]), np.full_like(t_query, y[0]), np.full_like(t_query, yaw[0])
    return np.interp(t_query, t, x), np.interp(t_query, t, y), np.interp(t_query, t, yaw_u)


def _no_poses_message(path, metadata: dict | None = None) -> str:
    """The error for a log without robot poses: what it lacks and, in ``jaxfusion convert``'s
    own syntax, how to write the log again with them (the bag is named when the log's metadata
    holds it, as :func:`jaxfusion.io.rosbag.convert` writes it)."""
    md = metadata or {}
    bag = md.get("source") if md.get("converter") == "jaxfusion.io.rosbag.convert" else None
    base = md.get("base_frame", "base_link")
    return (f"{path}: the log has no robot poses; convert the bag again with them: "
            f"`jaxfusion convert {bag or 'BAG'} -o LOG --static-pose X,Y,YAW` (m, m, rad) if the robot "
            f"stood still, or keep its nav_msgs/Odometry topic (or the dynamic /tf to {base!r}, "
            f"--base-frame) among --topics")


#: the file of ``out_dir`` that :func:`replay` saves its state in after each chunk
STATE_FILE = "replay_state.npz"

#: The most time chunks one log may need (at 30 s a chunk, about a year): a log that spans
#: more has a stamp far from the rest, and replaying it would walk empty chunks for hours.
MAX_CHUNKS = 1_000_000


class FileLogSource:
    """A jaxfusion log on disk (:mod:`jaxfusion.io.log`), read one time chunk at a time.

    Range readings and clouds are put in the map frame by composing the robot pose (linearly
    interpolated at each reading's time) with the sensor's mounting pose.  Frames with more
    points than ``max_points`` are voxel down-sampled (:func:`jaxfusion.indoor.preprocess.voxel_downsample`)
    at ``leaf`` metres, then cut (counted in :attr:`points_cut`).  ``frame_every`` is Fig. 6's
    temporal down-sampling: of each camera's frames, numbered from the log's start, only
    ``0, k, 2k, ...`` are kept (the rest are counted in :attr:`frames_skipped`).
    ``sensors`` (``FusionParams.sensor_ids``) gives each reading a sensor index,
    ``Observation.sensor``: its sensor's place in ``sensors``, ``len(sensors)`` for a sensor
    not named; ``sensor_fov`` replaces the opening angle of each named sensor's readings
    (None entries keep the log's).  A named sensor the log lacks is a ``ValueError`` naming it.
    """

    def __init__(self, path, *, dt: float, chunk_s: float, leaf: float = 0.03, max_points: int = 20_000,
                 frame_every: int = 1, sensors=None, sensor_fov=None):
        from jaxfusion.io.log import open_log

        self.path = pathlib.Path(path)
        self.name = self.path.name
        self.log = open_log(self.path)
        self.dt, self.chunk_s, self.leaf = float(dt), float(chunk_s), float(leaf)
        poses = self.log.read("poses")
        if len(poses) == 0:
            raise ValueError(_no_poses_message(self.path, self.log.metadata))
        self._poses = poses
        # Unix-epoch stamps (~1.7e9 s) are 2.4e-7 s apart as doubles: every time below is taken
        # relative to the log's first stamp (exact for nearby doubles) before it is binned
        self.t0, self.t1 = self.log.time_range()
        self._pose_t = poses.t - self.t0
        self.first_pose = np.array([poses.x[0], poses.y[0], poses.yaw[0]], np.float32)
        s = self.log.sensors
        self._mount = {sid: s.pose(sid) for sid in s.sensor_id}
        self._types = dict(zip(s.sensor_id, s.type))
        self.sensors = None if sensors is None else tuple(str(v) for v in sensors)
        self.sensor_fov = None if sensor_fov is None else tuple(sensor_fov)
        if self.sensors is not None:
            missing = [sid for sid in self.sensors if sid not in self._mount]
            if missing:
                have = sorted(k for k, t in self._types.items() if t != "camera")
                raise ValueError(f"{self.path}: the params name sensor {missing[0]!r}, which the log lacks (its range "
                                 f"sensors: {', '.join(have) or 'none'}); calibrate on this log's sensors, or drop "
                                 f"{missing[0]!r} from the params' sensors")
        n_cams = sum(1 for t in s.type if t == "camera")
        self.steps_per_chunk = int(math.ceil(self.chunk_s / self.dt)) * max(1, n_cams)
        self.bins_per_chunk = int(math.ceil(self.chunk_s / self.dt))
        self.n_chunks = max(1, int(math.ceil((self.t1 - self.t0 + 1e-9) / self.chunk_s)))
        if self.n_chunks > MAX_CHUNKS:  # a stamp far from the rest: damage, not a year-long run
            raise ValueError(f"{self.path}: the log spans {self.t1 - self.t0:.4g} s ({self.n_chunks} chunks of "
                             f"{self.chunk_s:g} s, more than {MAX_CHUNKS}); a timestamp far from the others is "
                             f"likely damage: check each table's first and last times (or use a larger --chunk-s)")
        self.n_steps = self.n_chunks * self.steps_per_chunk
        rng = self.log.read("ranges", self.t0, self.t0 + min(self.chunk_s, 60.0))
        per_bin = np.bincount(np.floor((rng.t - self.t0) / self.dt).astype(np.int64)) if len(rng) else np.zeros(1)
        self.max_beams = int(max(1, per_bin.max()) * 2)
        first = self.log.read("clouds", self.t0, self.t0 + min(self.chunk_s, 60.0))
        biggest = int(np.max(np.diff(first.offsets))) if len(first) else 1
        self.max_points = max(1, min(int(max_points), biggest))
        self.points_cut = 0
        self.frame_every = int(frame_every)
        keep_frame(0, self.frame_every)  # checks it
        self.frames_skipped = 0
        self._frames_seen: dict = {}  # camera -> frames before chunk self._next_chunk
        self._next_chunk = 0

    @property
    def poses(self):
        """The log's robot poses (:class:`jaxfusion.io.log.Poses`: ``t, x, y, z, yaw``), as
        read when the source was opened; read-only."""
        return self._poses

    def fixed_grid(self, resolution: float, margin: float) -> Grid:
        """The fixed 2D grid of a replay of this log: its robot poses plus ``margin`` metres on
        each side, at ``resolution`` metres (see :func:`grid_around`)."""
        return grid_around(self._poses.x, self._poses.y, resolution, margin)

    def _index_of(self, rng):
        """Each reading's index into the per-sensor model (the last entry: sensors not named)."""
        if self.sensors is None:
            return None
        pos = {sid: i for i, sid in enumerate(self.sensors)}
        return np.array([pos.get(s, len(self.sensors)) for s in np.asarray(rng.sensor_id).tolist()], np.int32)

    def _fov_of(self, rng):
        """The readings' opening angles: a named sensor's own where it has one, else the log's."""
        if self.sensors is None or self.sensor_fov is None:
            return rng.fov
        fov = np.array(rng.fov, np.float64, copy=True).reshape(-1)
        for sid, f in zip(self.sensors, self.sensor_fov):
            if f is not None:
                fov[np.asarray(rng.sensor_id) == sid] = float(f)
        return fov

    def _sensor_poses(self, t, sensor_id):
        """Map-frame sensor poses at times ``t`` (s since the log's start)."""
        p = self._poses
        x, y, yaw = _interp_pose(t, self._pose_t, p.x, p.y, p.yaw)
        m = np.array([self._mount[s][:4] for s in sensor_id]).reshape(-1, 4) if len(sensor_id) else np.zeros((0, 4))
        return compose_mount(np.stack([x, y, yaw], 1), m[:, [0, 1, 3]]), m

    def _frames_before(self, i: int) -> dict:
        """Frames of each camera before chunk ``i``: carried from chunk to chunk, recounted
        when chunks are read out of order (a resumed replay)."""
        if i != self._next_chunk:
            self._frames_seen = {}
            if i > 0:
                ids = self.log.read("clouds", self.t0, self.t0 + i * self.chunk_s).sensor_id
                for sid in np.asarray(ids).tolist():
                    self._frames_seen[sid] = self._frames_seen.get(sid, 0) + 1
        return self._frames_seen

    def _temporal_downsample(self, i: int, clouds):
        """Chunk ``i``'s frames that Fig. 6's temporal down-sampling keeps."""
        seen = self._frames_before(i)
        ids = np.asarray(clouds.sensor_id)
        ordinal = np.array([seen.get(sid, 0) for sid in ids.tolist()], np.int64) + frame_ordinals(ids)
        for sid in ids.tolist():
            seen[sid] = seen.get(sid, 0) + 1
        keep = np.nonzero(np.asarray(keep_frame(ordinal, self.frame_every)))[0]
        self.frames_skipped += len(ids) - len(keep)
        parts = [clouds.cloud(f) for f in keep]
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in parts])]).astype(np.int64)
        pts = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
        return type(clouds)(t=clouds.t[keep], sensor_id=ids[keep], points=pts, offsets=offsets)

    def chunk(self, i: int, steps: int, max_beams: int, max_points: int) -> Observation:
        """Chunk ``i``: the steps of ``[i, i + 1) * chunk_s`` after the log's start, padded to
        ``steps`` steps, ``max_beams`` beams and ``max_points`` points."""
        return self.chunk_steps(i, steps, max_beams, max_points).obs

    def chunk_steps(self, i: int, steps: int, max_beams: int, max_points: int) -> ChunkSteps:
        """:meth:`chunk` with the readings and the time of each of its steps (:class:`ChunkSteps`)."""
        # chunk i is [i, i + 1) chunk_s after the log's start; both ends are computed the same
        # way for every chunk, so consecutive chunks share their boundary exactly
        a_rel, b_rel = i * self.chunk_s, (i + 1) * self.chunk_s
        w = self.log.read_window(self.t0 + a_rel, self.t0 + b_rel, tables=("ranges", "poses", "clouds"))
        rng = w.ranges
        us_t = rng.t - self.t0
        us_pose, _ = self._sensor_poses(us_t, rng.sensor_id)
        pt = np.concatenate([[a_rel], self._pose_t[(self._pose_t >= a_rel) & (self._pose_t < b_rel)]])
        px, py, pyaw = _interp_pose(pt, self._pose_t, self._poses.x, self._poses.y, self._poses.yaw)
        kw = {}
        clouds = w.clouds
        if self.frame_every > 1 and len(clouds):
            clouds = self._temporal_downsample(i, clouds)
        self._next_chunk = i + 1
        if len(clouds):
            pts = np.zeros((len(clouds), max_points, 3), np.float32)
            msk = np.zeros((len(clouds), max_points), bool)
            for f in range(len(clouds)):
                c = clouds.cloud(f)
                if len(c) > max_points:
                    # pad to a power of two so that frames of any size share a few compilations
                    n = 1 << int(math.ceil(math.log2(len(c))))
                    cp = np.zeros((n, 3), np.float32)
                    cp[:len(c)] = c
                    ds, dm, n_vox, _ = voxel_downsample(cp, np.arange(n) < len(c), self.leaf, max_points)
                    self.points_cut += max(0, int(n_vox) - max_points)
                    c = np.asarray(ds)[np.asarray(dm)]
                pts[f, :len(c)], msk[f, :len(c)] = c, True
            cam_t = clouds.t - self.t0
            cx, cy, cyaw = _interp_pose(cam_t, self._pose_t, self._poses.x, self._poses.y, self._poses.yaw)
            mats, mounts = [], {}
            for f, sid in enumerate(clouds.sensor_id):
                if sid not in mounts:
                    mounts[sid] = np.asarray(pose_matrix(*self._mount[sid]))
                robot = np.asarray(as_pose_matrix(np.array([cx[f], cy[f], 0.0, cyaw[f], 0.0])))
                mats.append(robot @ mounts[sid])
            kw = dict(cam_time=cam_t, cam_points=pts, cam_mask=msk, cam_pose=np.stack(mats))
        obs, info = build_timeline(dt=self.dt, pose_time=pt, pose=np.stack([px, py, pyaw], 1), us_time=us_t,
                                   us_pose=us_pose, us_range=rng.range, us_min_range=rng.min_range,
                                   us_max_range=rng.max_range, us_fov=self._fov_of(rng), t0=a_rel, t1=b_rel,
                                   us_sensor=self._index_of(rng),
                                   n_bins=self.bins_per_chunk, max_beams=max_beams, max_points=max_points, **kw)
        if info.n_steps > steps:
            n_cams = sum(1 for t in self._types.values() if t == "camera")
            raise ValueError(f"{self.path}: {a_rel:g}-{b_rel:g} s after the log's start, a {self.dt} s step holds "
                             f"{info.max_frames_per_bin} camera frames from {n_cams} camera(s) (a step takes one "
                             f"frame per camera); use a smaller dt")
        last = np.asarray(obs.robot)[-1]
        n = np.zeros(steps, np.int32)
        n[:info.n_steps] = info.readings_per_step
        t = np.full(steps, np.nan)
        t[:info.n_steps] = info.step_time
        return ChunkSteps(pad_observation(jax.tree_util.tree_map(np.asarray, obs), steps, max_beams, max_points,
                                          last_pose=last), n, t)


def pad_observation(o: Observation, steps: int, max_beams: int, max_points: int, *, last_pose) -> Observation:
    """Pad stacked observations to ``steps`` steps, ``max_beams`` beams and ``max_points``
    points with entries that change nothing (NaN ranges, no frame, the last pose)."""
    T = o.robot.shape[0]
    nb, npnt = o.beams.range.shape[1], o.cloud.shape[1]
    if nb > max_beams or npnt > max_points:
        raise ValueError(f"observations hold {nb} beams / {npnt} points, more than {max_beams} / {max_points}")

    def padb(a, fill):
        a = np.asarray(a)
        out = np.full((steps, max_beams), fill, a.dtype)
        out[:T, :nb] = a
        return out

    b = o.beams
    rmax_fill = float(np.nanmax(np.asarray(b.max_range))) if b.range.size else 1.0
    fov_fill = float(np.nanmax(np.asarray(b.fov))) if b.range.size else 0.5
    beams = Beams(x=padb(b.x, 0.0), y=padb(b.y, 0.0), yaw=padb(b.yaw, 0.0), range=padb(b.range, np.nan),
                  min_range=padb(b.min_range, 0.0), max_range=padb(b.max_range, rmax_fill),
                  fov=padb(b.fov, fov_fill), confidence=padb(b.confidence, 1.0), z=padb(b.z, 0.0),
                  pitch=padb(b.pitch, 0.0), fov_v=padb(b.fov_v, 0.0))
    robot = np.tile(np.asarray(last_pose, np.float32), (steps, 1))
    robot[:T] = np.asarray(o.robot)
    cloud = np.zeros((steps, max_points, 3), np.float32)
    cloud[:T, :npnt] = np.asarray(o.cloud)
    cmask = np.zeros((steps, max_points), bool)
    cmask[:T, :npnt] = np.asarray(o.cloud_mask)
    cpose = np.tile(np.eye(4, dtype=np.float32), (steps, 1, 1))
    cpose[:T] = np.asarray(o.camera_pose)
    has = np.zeros(steps, bool)
    has[:T] = np.asarray(o.has_frame)
    sensor = None if o.sensor is None else padb(o.sensor, 0)
    return Observation(robot=robot, beams=beams, cloud=cloud, cloud_mask=cmask, camera_pose=cpose, has_frame=has,
                       sensor=sensor)



def run_chunked(params: FusionParams, state: FusionState, obs: Observation, every: int):
    """Drive :func:`jaxfusion.run` over one log's stacked ``obs`` in chunks of ``every``
    steps, carrying the state: what a recording needs to look at the map as it grows.

    Each chunk is cut and padded as :class:`ObservationSource` does (:func:`pad_observation`:
    the last chunk gets steps with no frame, NaN ranges and the last pose, which change
    nothing), so one compiled scan serves every chunk and the final state equals one scan over
    the whole log.

    Args:
        params: a (single) :class:`FusionParams`.
        state: the state to start from (:func:`jaxfusion.init_state`).
        obs: :class:`Observation` steps stacked along a leading time axis ``(T, ...)``.
        every: steps per chunk, a positive int.

    Yields:
        ``(end, state, infos)``: the number of real steps done, the state after them, and the
        chunk's :class:`StepInfo` (its real rows only).

    Raises:
        ValueError: for ``every`` that is not a positive int.
    """
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    every = int(every)
    src = ObservationSource("run_chunked", obs)
    for i, a in enumerate(range(0, src.n_steps, every)):
        b = min(a + every, src.n_steps)
        state, infos = _run_log(params, state, src.chunk(i, every, src.max_beams, src.max_points))
        yield b, state, jax.tree_util.tree_map(lambda x, n=b - a: x[:n], infos)

# ---- configurations --------------------------------------------------------------------------

def sweep_params(base: FusionParams, **values) -> FusionParams:
    """``C`` configurations differing in array parameters, stacked along a leading axis.

    Keywords name fields of ``base`` by path with ``__`` for ``.``: ``threshold=[...]``,
    ``model__sigma_r=[...]``, ``model__band_sigmas=[...]``, ``update__prior=[...]`` (each
    configuration's map starts at its own prior); all lists have length ``C``.
    With a per-sensor model (``base.sensor_ids``) a swept model value is every sensor's.
    The window is sized for the widest marking band of the sweep.

    Raises:
        ValueError: for lists of different lengths, an unknown field, or a swept prior or clamp
            that :func:`jaxfusion.core.update.make_config` refuses.
    """
    if not values:
        raise ValueError("sweep_params needs at least one field to sweep")
    lens = {k: len(np.atleast_1d(v)) for k, v in values.items()}
    if len(set(lens.values())) != 1:
        raise ValueError(f"swept values must all have the same length, got {lens}")
    C = next(iter(lens.values()))
    configs = []
    for c in range(C):
        p = base
        for key, v in values.items():
            path = key.split("__")

            def get(obj, path=path):
                for name in path:
                    if not hasattr(obj, name):
                        raise ValueError(f"unknown parameter {key!r}: {type(obj).__name__} has no field {name!r}")
                    obj = getattr(obj, name)
                return obj

            get(p)
            val = jnp.asarray(np.atleast_1d(v)[c], jnp.float32)
            if base.sensor_ids is not None and path[0] == "model":
                # a per-sensor model's leaves are stacked (S, ...): the swept value is every sensor's
                val = jnp.broadcast_to(val, jnp.shape(get(p)))
            p = eqx.tree_at(get, p, val)
        configs.append(p)
    # one window for all: the one sized for the widest band of the sweep
    from jaxfusion.core.update import make_config

    bands = [float(cfg.model.max_band(base.update.max_range, base.update.window.resolution)) for cfg in configs]
    widest = configs[int(np.argmax(bands))]
    # each configuration keeps its own prior and clamp (``update__prior=[...]`` sweeps them),
    # checked together as make_config checks them
    configs = [eqx.tree_at(lambda q: q.update, cfg, make_config(
        base.update.window.resolution, base.update.max_range, 2 * base.update.window.max_half_angle, widest.model,
        prior=float(cfg.update.prior), clamp_min=float(cfg.update.clamp_min), clamp_max=float(cfg.update.clamp_max),
        buckets=len(base.update.windows))) for cfg in configs]
    arrays = [eqx.filter(cfg, eqx.is_array) for cfg in configs]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *arrays)
    return eqx.combine(stacked, eqx.filter(configs[0], eqx.is_array, inverse=True))


# ---- the replay ------------------------------------------------------------------------------

@dataclasses.dataclass
class ReplayResult:
    """What :func:`replay` returns.

    Attributes:
        names: the ``N`` sources that ran (failed ones excluded), in order.
        states: final :class:`FusionState`, leaves with leading axes ``(N, C)``.
        step_metrics: dict of ``(N, C, T)`` arrays per step: ``hit, no_echo, too_close,
            ignored`` (readings: their sum over a log is the log's readings, the padding of a
            step's beams not counted), ``gate_A, gate_B, gate_C`` (beams per gate case),
            ``camera_points`` (valid points integrated), ``observed_cells`` (ultrasound layer).
        failed: ``[(source, error message)]`` for sources that could not be replayed.
        chunks_done: number of time chunks run (including those restored by ``resume``).
        n_configs: ``C``.
        sharded: the log axis was sharded over several devices.
    """

    names: list
    states: FusionState
    step_metrics: dict
    failed: list
    chunks_done: int
    n_configs: int
    sharded: bool

    def merged(self, params: FusionParams, log: int = 0, config: int = 0):
        """The merged map of one log under one configuration."""
        p = params if self.n_configs == 1 and not _is_stacked(params) else \
            jax.tree_util.tree_map(lambda a: a[config], params) if _is_stacked(params) else params
        return _merged_at(p, self.states, np.asarray(log, np.int32), np.asarray(config, np.int32))


@eqx.filter_jit
def _merged_at(params: FusionParams, states: FusionState, log, config):
    """:func:`merged` of one log and configuration of a result's states, as one compiled program
    for any ``log`` and ``config`` (op by op, the slicing, the camera layer, the filter and the
    merge were about 25 programs, each compiled afresh by every process that maps)."""
    return merged(params, jax.tree_util.tree_map(lambda a: a[log, config], states))


def _is_stacked(params: FusionParams) -> bool:
    return jnp.ndim(params.threshold) == 1


def _scan_chunk(params: FusionParams, states: FusionState, obs: Observation, n_valid):
    """Scan :func:`step_many` over one chunk: ``states`` ``(N, ...)``, ``obs`` ``(N, T, ...)``,
    ``n_valid`` ``(N,)`` int32 steps of each log in this chunk (the rest is padding); returns
    the states and ``(metrics, gates)``: ``(N, T, metrics)`` int32 and each beam's gate case
    ``(N, T, B)`` int8 (0 past a log's end).  The gate cases are always computed (an int8 per
    beam and step), so a replay that records them and one that does not share one compiled
    scan.  A step that is padding for every log (the tail of the last chunk) is skipped (a
    real ``lax.cond``): padding changes nothing, and would otherwise cost as much as a full
    step."""
    obs_t = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), obs)
    T = obs.robot.shape[1]

    def idle(s, o, t):
        seen = jnp.sum(s.us_observed, axis=(-2, -1)).astype(jnp.int32)
        zeros = jnp.zeros(seen.shape + (len(METRIC_NAMES) - 1,), jnp.int32)
        m = jnp.concatenate([zeros, seen[..., None]], axis=-1)
        return s, (m, jnp.zeros(o.beams.range.shape, jnp.int8))

    def live(s, o, t):
        s2, info = step_many(params, s, o)
        g = info.gate
        c = info.counts
        m = jnp.stack([c.hit, c.no_echo, c.too_close, c.ignored, jnp.sum(g == 1, axis=-1),
                       jnp.sum(g == 2, axis=-1), jnp.sum(g == 3, axis=-1), info.camera.n_valid,
                       jnp.sum(s2.us_observed, axis=(-2, -1))], axis=-1).astype(jnp.int32)
        # a log past its end steps on padding, which changes nothing: report it as idle (its
        # padded readings are not readings), whichever logs it shares the step with
        live_log = (t < n_valid).reshape((-1,) + (1,) * (m.ndim - 1))
        observed = (jnp.arange(m.shape[-1]) == len(METRIC_NAMES) - 1).reshape((1,) * (m.ndim - 1) + (-1,))
        m = jnp.where(live_log | observed, m, 0)
        return s2, (m, jnp.where(live_log, g, 0).astype(jnp.int8))

    def body(s, x):
        o, t = x
        return jax.lax.cond(jnp.any(t < n_valid), live, idle, s, o, t)

    states, m = jax.lax.scan(body, states, (obs_t, jnp.arange(T, dtype=jnp.int32)))
    return states, jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), m)


METRIC_NAMES = ("hit", "no_echo", "too_close", "ignored", "gate_A", "gate_B", "gate_C", "camera_points",
                "observed_cells")


def metrics_by_name(m) -> dict[str, np.ndarray]:
    """``{name: m[..., i]}`` for an array of per-step metrics whose last axis follows
    :data:`METRIC_NAMES` (what an ``on_chunk`` callback of :func:`replay` receives, ``(N, C,
    steps, len(METRIC_NAMES))`` int32); the same dict as :attr:`ReplayResult.step_metrics`."""
    m = np.asarray(m)
    if m.ndim == 0 or m.shape[-1] != len(METRIC_NAMES):
        raise ValueError(f"m must have a last axis of {len(METRIC_NAMES)} metrics {METRIC_NAMES}, got shape {m.shape}")
    return {name: m[..., i] for i, name in enumerate(METRIC_NAMES)}


# states (N, C, ...), observations (N, T, ...): ``vmap`` over configurations (axis 1), the
# logs of a configuration stepped together by ``step_many`` (their beams as one batch, so the
# window choice stays a real conditional); built once at import so that every replay reuses
# the compilations of earlier ones with the same shapes
def _scan_single(params: FusionParams, states: FusionState, obs: Observation, n_valid):
    # one configuration: drop the C axis rather than vmap over it (a size-1 vmap still turns
    # every dynamic slice into a gather)
    s, m = _scan_chunk(params, jax.tree_util.tree_map(lambda a: a[:, 0], states), obs, n_valid)
    return jax.tree_util.tree_map(lambda a: a[:, None], s), jax.tree_util.tree_map(lambda a: a[:, None], m)


_RUN_SINGLE = eqx.filter_jit(_scan_single)
_RUN_SWEEP = eqx.filter_jit(jax.vmap(_scan_chunk, in_axes=(0, 1, None, None), out_axes=(1, 1)))


def _runner(params: FusionParams, stacked: bool):
    """``run(params, states, obs, n_valid)`` of one chunk: the states and ``(metrics, gate
    cases)``."""
    return _RUN_SWEEP if stacked else _RUN_SINGLE


def default_workers() -> int:
    """Host threads for :func:`replay` (and logs mapped at once by
    :func:`jaxfusion.replay.jobs.replay_logs_to_folder`): the cores this process may use on
    the CPU backend, else 1."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _check_workers(workers) -> None:
    """``ValueError`` unless ``workers`` is None or a positive int (the ``workers=`` of
    :func:`replay` and of :func:`jaxfusion.replay.jobs.replay_logs_to_folder`)."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer))
                                or workers < 1):
        raise ValueError(f"workers must be a positive int, got {workers!r}")


def _save_npz(path: pathlib.Path, **arrays) -> None:
    """``np.savez`` to ``path`` atomically (:mod:`jaxfusion.io.atomic`)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


#: what a source counts as it reads chunks (:class:`FileLogSource`): saved with the state, so
#: that a resumed replay reports the counts of the whole run
_SOURCE_COUNTERS = ("points_cut", "frames_skipped")


def _save_state(path: pathlib.Path, states, chunk: int, key: str, metrics: np.ndarray, srcs) -> None:
    """The state after ``chunk`` chunks, the per-step metrics so far and the sources' counters,
    in one file written atomically: a kill leaves either the old state or the new one, never a
    state without the metrics of its last chunk."""
    leaves = jax.tree_util.tree_leaves(states)
    counters = [{k: int(getattr(s, k)) for k in _SOURCE_COUNTERS if hasattr(s, k)} for s in srcs]
    _save_npz(path, **{f"leaf{i}": np.asarray(a) for i, a in enumerate(leaves)}, metrics=metrics,
              meta=np.asarray(json.dumps({"chunk": chunk, "key": key, "counters": counters})))


def _load_state(path: pathlib.Path, like, key: str, srcs):
    """``(states, chunks done, metrics so far)`` saved by :func:`_save_state`; the sources'
    counters are set back to what they were."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("key") != key:
            raise ValueError(f"{path}: the saved replay state belongs to another run (different logs, "
                             f"parameters or chunking); remove it or use another --out")
        if "metrics" not in z.files:
            raise ValueError(f"{path}: the saved replay state has no metrics (written by an older jaxfusion); "
                             f"remove it or use another --out")
        leaves = [z[f"leaf{i}"] for i in range(len(jax.tree_util.tree_leaves(like)))]
        metrics = np.asarray(z["metrics"])
    for s, c in zip(srcs, meta.get("counters", [])):
        for k, v in c.items():
            if k in _SOURCE_COUNTERS and hasattr(s, k):
                setattr(s, k, int(v))
    treedef = jax.tree_util.tree_structure(like)
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a) for a in leaves]), int(meta["chunk"]), metrics


def params_fingerprint(params) -> str:
    """The array values of a parameter pytree as text, then its static settings (the gate and
    camera switches, the prior and clamps, the windows, the Fig. 6 stages, the sensors a
    per-sensor model names with their opening angles: fields that are not arrays, held in the
    pytree's structure): equal for equal settings (part of the key that ties a saved replay
    state to the run that wrote it, so a resume with another ``--config`` is refused rather
    than continued from the other run's map)."""
    text = str(jax.tree_util.tree_map(lambda a: np.asarray(a).tolist(), eqx.filter(params, eqx.is_array)))
    return text + str(jax.tree_util.tree_structure(params))


def _chunk_steps(src, i: int, steps: int, max_beams: int, max_points: int) -> ChunkSteps:
    """A source's chunk ``i`` as :class:`ChunkSteps` (for a source with only a ``chunk``
    method: its beams whose range is not NaN are its readings, its times unknown)."""
    if hasattr(src, "chunk_steps"):
        return src.chunk_steps(i, steps, max_beams, max_points)
    obs = src.chunk(i, steps, max_beams, max_points)
    return ChunkSteps(obs, _non_nan_beams(obs), np.full(steps, np.nan))


_HIT, _NO_ECHO, _TOO_CLOSE, _IGNORED = (METRIC_NAMES.index(k) for k in ("hit", "no_echo", "too_close", "ignored"))


def static_size(n: int) -> int:
    """``n`` rounded up to the next of eight sizes per octave (8, 9, ..., 15, 16, 18, ..., 30, 32,
    36, ...; at least 8): the padded size of a step's beams or points, so that logs whose
    largest step differs a little share one compiled step (and one persistent-cache entry)
    while padding costs at most an eighth more slots."""
    n = max(int(n), 1)
    if n <= 8:
        return 8
    step = 1 << (n.bit_length() - 4)  # an eighth of the octave n lies in
    return -(-n // step) * step


def _ignored_readings_only(m: np.ndarray, readings: np.ndarray) -> np.ndarray:
    """``m`` (``(N, C, T, len(METRIC_NAMES))`` per-step metrics) with ``ignored`` counting
    readings only: a step's beams are padded to ``max_beams`` with NaN ranges, which the step
    counts as ignored; ``readings`` (``(N, T)``) says how many of them are real, and every real
    reading is exactly one of hit, no echo, too close or ignored."""
    m = np.array(m)
    kinds = m[..., _HIT] + m[..., _NO_ECHO] + m[..., _TOO_CLOSE]
    m[..., _IGNORED] = np.asarray(readings, np.int32)[:, None, :] - kinds
    return m


def replay(sources: Sequence, params: FusionParams, *, dt: float = 0.1, chunk_s: float = 30.0,
           grid: Grid | None = None, out_dir=None, resume: bool = False, shard: bool | None = None,
           on_chunk: Callable | None = None, on_steps: Callable | None = None,
           progress: Callable | None = None, workers: int | None = None) -> ReplayResult:
    """Replay ``N`` logs through the fusion pipeline at once (see the module docs).

    Args:
        sources: paths of jaxfusion logs, :class:`jaxfusion.sim.indoor.SimLog` objects or
            :class:`ObservationSource` objects.
        params: a :class:`FusionParams`, or ``C`` of them stacked by :func:`sweep_params`.
        dt: step length (s) for logs read from disk.
        chunk_s: seconds of log per streamed chunk (the device holds one chunk at a time).
        grid: a fixed map grid for every log (``params.rolling`` must then be False); default a
            rolling window centred on each log's first pose.  Either starts from the prior
            (:func:`jaxfusion.init_state`).
        out_dir: folder for the resumable per-chunk state (``replay_state.npz``).
        resume: continue from the state saved in ``out_dir``.
        shard: shard the log axis over the devices (default: when there are several and they
            divide ``N``).
        on_chunk: ``callback(chunk_index, states, metrics)`` after each chunk (host side, e.g.
            for rerun recordings), before the chunk's state is saved in ``out_dir``; ``metrics``
            is the chunk's ``(N, C, steps, len(METRIC_NAMES))`` int32 array,
            :func:`metrics_by_name` names its columns.
        on_steps: ``callback(chunk_index, steps, gate)`` after each chunk, before
            ``on_chunk``, to look at its steps one by one (e.g. a recording's robot path and
            cones): ``steps`` holds one :class:`ChunkSteps` per log (in the order of
            :attr:`ReplayResult.names`), ``gate`` each beam's gate case, ``(N, C, steps,
            max_beams)`` int8 (:mod:`jaxfusion.codes`; 0 for padding).  The scan always
            computes the gate cases; without ``on_steps`` they are not copied to the host.
        progress: ``callback(done, total)`` for progress bars.
        workers: host threads that each step a contiguous group of the logs (a positive int;
            default: on the CPU backend, the cores this process may use, at most ``N``; else
            1).  XLA runs most of a step's per-cell loops on one thread, so each group keeps
            a core of its own busy (the README's benchmark table says how much that gains).
            A log's result does not depend on its group beyond float rounding (its beams are
            summed in another order).  Ignored (1) when the log axis is sharded.

    Returns:
        A :class:`ReplayResult`.

    Raises:
        ValueError: for ``workers`` that is not a positive int.
    """
    _check_workers(workers)
    failed, srcs = [], []
    for s in sources:
        try:
            if isinstance(s, (str, os.PathLike)):
                srcs.append(FileLogSource(s, dt=dt, chunk_s=chunk_s, frame_every=params.preprocess.frame_every,
                                          sensors=params.sensor_ids, sensor_fov=params.sensor_fov))
            elif hasattr(s, "chunk"):
                srcs.append(s)
            else:
                srcs.append(simlog_source(s, dt=dt, frame_every=params.preprocess.frame_every))
        except (ValueError, KeyError, OSError) as e:
            failed.append((str(s) if not hasattr(s, "name") else s.name, str(e)))
    if not srcs:
        return ReplayResult(names=[], states=None, step_metrics={}, failed=failed, chunks_done=0, n_configs=0,
                            sharded=False)
    stacked = _is_stacked(params)
    C = int(params.threshold.shape[0]) if stacked else 1
    steps = next((s.steps_per_chunk for s in srcs if isinstance(s, FileLogSource)),
                 int(math.ceil(chunk_s / dt)))
    n_chunks = max(-(-s.n_steps // steps) if not isinstance(s, FileLogSource) else s.n_chunks for s in srcs)
    # static sizes rounded up to one of eight steps per octave (at most 1/8 padding), so logs of
    # one robot, whose busiest step and largest frame differ a little, run one compiled step
    max_beams = static_size(max(s.max_beams for s in srcs))
    max_points = static_size(max(max(s.max_points for s in srcs), 1))
    p0 = jax.tree_util.tree_map(lambda a: a[0], params) if stacked else params

    def init_one(src):
        if grid is not None:
            return init_state(p0, grid=grid)
        return init_state(p0, centre=tuple(np.asarray(src.first_pose)[:2]))

    one = [init_one(s) for s in srcs]
    states = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.stack([x] * C) for x in xs]), *one)
    if stacked:  # each configuration starts at its own prior (a swept ``update__prior``)
        l0 = logit(jnp.asarray(params.update.prior, jnp.float32)).reshape(1, C, 1, 1)
        states = eqx.tree_at(lambda s: s.us_logodds, states, jnp.broadcast_to(l0, states.us_logodds.shape))
    N = len(srcs)
    devices = jax.devices()
    sharded = bool(shard) if shard is not None else (len(devices) > 1 and N % len(devices) == 0)
    sharding = None
    if sharded:
        from jax.sharding import AxisType, NamedSharding, PartitionSpec

        mesh = jax.make_mesh((len(devices),), ("logs",), axis_types=(AxisType.Auto,))
        sharding = NamedSharding(mesh, PartitionSpec("logs"))
        states = jax.device_put(states, sharding)
    key = hashlib.sha256(json.dumps([[s.name for s in srcs], C, steps, n_chunks, max_beams, max_points,
                                     params_fingerprint(params)]).encode()).hexdigest()
    state_file = pathlib.Path(out_dir) / STATE_FILE if out_dir is not None else None
    start = 0
    metrics = []
    if state_file is not None:
        state_file.parent.mkdir(parents=True, exist_ok=True)
        if resume and state_file.exists():
            states, start, done_metrics = _load_state(state_file, states, key, srcs)
            if start:
                metrics = [done_metrics]
            if sharding is not None:
                states = jax.device_put(states, sharding)
    run = _runner(params, stacked)
    if sharded:
        workers = 1
    elif workers is None:
        workers = default_workers()
    G = max(1, min(int(workers), N))
    cuts = [round(g * N / G) for g in range(G + 1)]
    groups = [(cuts[g], cuts[g + 1]) for g in range(G)]
    gstates = [jax.tree_util.tree_map(lambda a, a0=a0, a1=a1: a[a0:a1], states) for a0, a1 in groups] if G > 1 \
        else [states]
    pool = ThreadPoolExecutor(max_workers=G, thread_name_prefix="jaxfusion-replay") if G > 1 else None

    def run_group(g, obs, n_valid):
        st, (m, gates) = run(params, gstates[g], obs, n_valid)
        # waits for the group's computation in its own thread
        return st, np.asarray(m), (np.asarray(gates) if on_steps is not None else None)

    def joined():
        return gstates[0] if G == 1 else jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *gstates)

    try:
        for ci in range(start, n_chunks):
            parts = [_chunk_steps(s, ci, steps, max_beams, max_points) for s in srcs]
            chunk, readings = [c.obs for c in parts], [c.readings for c in parts]
            nv = [min(steps, max(0, s.n_steps - ci * steps)) for s in srcs]
            args = []
            for a0, a1 in groups:
                obs = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *chunk[a0:a1])
                n_valid = jnp.asarray(nv[a0:a1], jnp.int32)
                if sharding is not None:
                    obs, n_valid = jax.device_put(obs, sharding), jax.device_put(n_valid, sharding)
                args.append((obs, n_valid))
            if pool is None:
                done = [run_group(0, *args[0])]
            else:
                done = [f.result() for f in [pool.submit(run_group, g, *a) for g, a in enumerate(args)]]
            gstates = [d[0] for d in done]
            m = _ignored_readings_only(np.concatenate([d[1] for d in done]), np.stack(readings))  # (N, C, steps, M)
            metrics.append(m)
            if on_steps is not None:
                on_steps(ci, parts, np.concatenate([d[2] for d in done]))
            if state_file is not None or on_chunk is not None:
                states = joined()
            if on_chunk is not None:  # before the state is saved: what it writes for the chunk is done then
                on_chunk(ci, states, m)
            if state_file is not None:
                metrics = [np.concatenate(metrics, axis=2)]
                _save_state(state_file, states, ci + 1, key, metrics[0], srcs)
            if progress is not None:
                progress(ci + 1, n_chunks)
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    states = joined()
    allm = np.concatenate(metrics, axis=2) if metrics else np.zeros((N, C, 0, len(METRIC_NAMES)), np.int32)
    step_metrics = metrics_by_name(allm)
    return ReplayResult(names=[s.name for s in srcs], states=states, step_metrics=step_metrics, failed=failed,
                        chunks_done=n_chunks, n_configs=C, sharded=sharded)


__all__ = ["STATE_FILE", "params_fingerprint", "static_size", "ChunkSteps", "ObservationSource", "FileLogSource", "simlog_source",
           "grid_around", "pad_observation", "run_chunked",
           "sweep_params", "ReplayResult", "replay", "default_workers", "METRIC_NAMES", "metrics_by_name"]
