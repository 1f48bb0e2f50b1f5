"""The fusion of Forouher et al.: ultrasound Bayes layer + binary camera layer, gate, filter, merge, step.

One time step (:func:`step`) is a chain of small pure stages, as Fig. 1 of the paper:

1. the rolling window follows the robot (both layers recentre together, costmap semantics);
2. a camera frame, if any, is pre-processed as Fig. 6 (voxel grid, then statistical outlier
   removal, :func:`jaxfusion.indoor.preprocess.preprocess_kernel`; temporal down-sampling
   happened where the log's frames became steps) and updates the voxel layer; its occupied
   columns form the binary camera layer;
3. each ultrasound beam is rasterised; its clearing cells always update the ultrasound
   layer; its marking cells update it only in gate case C (no camera obstacle in the marking
   area - case A - nor in front of it - case B);
4. the 4-neighbour filter turns the ultrasound probabilities into a binary layer;
5. the merge: fused = camera OR filtered ultrasound, unknown where neither layer knows.

:func:`run` drives :func:`step` over a whole log with ``lax.scan``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8

from jaxfusion import _validate as V
from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION, VOXEL_UNKNOWN
from jaxfusion.core.beams import Beams, ReadingCounts, count_kinds
from jaxfusion.core.grid import Grid, grid_2d, recentre_on
from jaxfusion.core.models import ForouherGaussian, SensorModel
from jaxfusion.core.update import UpdateConfig, expit, logit, make_config
from jaxfusion.frames import as_pose_matrix, compose_mount
from jaxfusion.indoor import defaults as D
from jaxfusion.indoor import preprocess as pre
from jaxfusion.indoor import voxel_layer as cam
from jaxfusion.indoor.gate import fused_update, fused_update_many, neighbour_filter


class MergedMap(eqx.Module):
    """The fused map in the conventions navigation stacks read.

    Attributes:
        costmap: ``(H, W)`` uint8, costmap_2d convention: 0 free, 254 lethal, 255 unknown.
        occupancy: ``(H, W)`` int8, nav_msgs/OccupancyGrid convention: 0 free, 100 occupied,
            -1 unknown.
        occupied: ``(H, W)`` bool, camera OR filtered ultrasound.
        known: ``(H, W)`` bool, either layer has information.
        us_prob: ``(H, W)`` float32 ultrasound occupancy probability (0.5 = prior).
        us_occupied: ``(H, W)`` bool, the filtered ultrasound layer.
        camera_occupied: ``(H, W)`` bool.
    """

    costmap: UInt8[Array, "H W"]
    occupancy: Array
    occupied: Bool[Array, "H W"]
    known: Bool[Array, "H W"]
    us_prob: Float[Array, "H W"]
    us_occupied: Bool[Array, "H W"]
    camera_occupied: Bool[Array, "H W"]


def merge(camera_layer: UInt8[Array, "H W"], us_logodds: Float[Array, "H W"],
          us_observed: Bool[Array, "H W"], threshold) -> MergedMap:
    """Merge the binary camera layer (0 / 254 / 255) with the ultrasound layer."""
    p = expit(us_logodds)
    us_occ = neighbour_filter(p, threshold) & us_observed
    cam_occ = camera_layer == LETHAL
    cam_known = camera_layer != NO_INFORMATION
    occ = cam_occ | us_occ
    known = cam_known | us_observed
    costmap = jnp.where(occ, LETHAL, jnp.where(known, FREE_COST, NO_INFORMATION)).astype(jnp.uint8)
    occupancy = jnp.where(occ, 100, jnp.where(known, 0, -1)).astype(jnp.int8)
    return MergedMap(costmap=costmap, occupancy=occupancy, occupied=occ, known=known, us_prob=p,
                     us_occupied=us_occ, camera_occupied=cam_occ)


class FusionParams(eqx.Module):
    """Settings and models of the fusion pipeline (static where they set shapes).

    Attributes:
        update: ultrasound update config (window, prior, clamp), see :func:`make_config`.
        model: the ultrasound inverse sensor model.
        voxels: the camera's voxel-layer parameters.
        preprocess: the Fig. 6 pre-processing of each camera frame.
        threshold: occupancy probability above which the neighbour filter marks a cell.
        gate: apply Forouher et al.'s A/B/C gate (False: ultrasound always marks, for comparison).
        use_camera: False drops camera frames (camera-blind / ultrasound-only maps).
        use_ultrasound: False drops ultrasound beams (camera-only maps).
        rolling: the window follows the robot (False: a fixed map).
        chunk: beams per scan step inside the ultrasound update.
        sensor_ids: with a per-sensor ``model`` (leaves stacked ``(S,)``), the sensor id of each
            of its first ``S - 1`` entries; the last maps every other sensor.  A log's beams
            then carry their sensor's index (:class:`jaxfusion.replay.FileLogSource`).  None:
            one model for every beam.
        sensor_fov: with ``sensor_ids``, each named sensor's opening angle (rad) its beams are
            built with, or None to keep the log's own.
    """

    update: UpdateConfig
    model: SensorModel
    voxels: cam.VoxelLayerParams
    preprocess: pre.PreprocessParams
    threshold: Float[Array, ""]
    gate: bool = eqx.field(static=True, default=True)
    use_camera: bool = eqx.field(static=True, default=True)
    use_ultrasound: bool = eqx.field(static=True, default=True)
    rolling: bool = eqx.field(static=True, default=D.ROLLING)
    chunk: int = eqx.field(static=True, default=64)
    sensor_ids: tuple | None = eqx.field(static=True, default=None)
    sensor_fov: tuple | None = eqx.field(static=True, default=None)


def fusion_params(*, resolution: float = D.RESOLUTION, max_range: float = 3.0, max_fov: float = np.radians(40),
                  model: SensorModel | None = None, voxels: cam.VoxelLayerParams | None = None,
                  threshold: float = D.THRESHOLD, gate: bool = True, use_camera: bool = True,
                  use_ultrasound: bool = True, rolling: bool = D.ROLLING, prior: float = 0.5,
                  clamp_min: float = -2.0, clamp_max: float = 3.5, chunk: int = 64,
                  buckets: int = 4, frame_every: int = D.FRAME_EVERY, voxel_grid: bool = D.VOXEL_GRID,
                  leaf_size: float = D.LEAF_SIZE, max_voxels: int = D.MAX_VOXELS,
                  outlier_removal: bool = D.OUTLIER_REMOVAL, mean_k: int = D.MEAN_K,
                  std_mul: float = D.STD_MUL) -> FusionParams:
    """Build :class:`FusionParams` (defaults: :mod:`jaxfusion.indoor.defaults`, which names the
    paper's numbers - 0.03 m, the 6 m rolling window - and the project's own choices: the
    filter threshold, the pre-processing; the ultrasound model is the project's
    :class:`ForouherGaussian`, the clamps OctoMap's).

    ``frame_every``, ``voxel_grid``, ``leaf_size``, ``max_voxels``, ``outlier_removal``,
    ``mean_k`` and ``std_mul`` set the Fig. 6 pre-processing
    (:func:`jaxfusion.indoor.preprocess.preprocess_params`).

    ``buckets`` windows of growing reach let short echoes use small windows (see
    :func:`jaxfusion.cone_windows`).  Replay steps many logs with :func:`step_many`, whose one
    batch of beams keeps the window choice a real conditional; under a ``vmap`` over logs
    every window's branch would run for every chunk.

    Raises:
        ValueError: naming the argument for a threshold outside (0, 1), bad update settings
            or bad pre-processing settings.
    """
    model = ForouherGaussian() if model is None else model
    V.probability("threshold", threshold)
    pp = pre.preprocess_params(frame_every=frame_every, voxel_grid=voxel_grid, leaf_size=leaf_size,
                               max_voxels=max_voxels, outlier_removal=outlier_removal, mean_k=mean_k, std_mul=std_mul)
    upd = make_config(resolution, max_range, max_fov, model, prior=prior, clamp_min=clamp_min,
                      clamp_max=clamp_max, buckets=buckets)
    vox = cam.voxel_layer_params() if voxels is None else voxels
    return FusionParams(update=upd, model=model, voxels=vox, preprocess=pp, threshold=jnp.float32(threshold), gate=gate,
                        use_camera=use_camera, use_ultrasound=use_ultrasound, rolling=rolling,
                        chunk=int(chunk))


class FusionState(eqx.Module):
    """State of the pipeline between steps.

    Attributes:
        grid: the (rolling) 2D grid, 6 m x 6 m at 0.03 m by default.
        us_logodds: ``(H, W)`` float32 ultrasound layer.
        us_observed: ``(H, W)`` bool, cells the ultrasound layer has changed.
        voxels: ``(z_voxels, H, W)`` uint8 voxel layer (see :mod:`jaxfusion.indoor.voxel_layer`).
    """

    grid: Grid
    us_logodds: Float[Array, "H W"]
    us_observed: Bool[Array, "H W"]
    voxels: UInt8[Array, "D H W"]


def init_state(params: FusionParams, *, grid: Grid | None = None, size_m: float = D.WINDOW_M,
               centre=(0.0, 0.0)) -> FusionState:
    """An empty state: every cell of the ultrasound layer at the prior's log-odds
    (``logit(params.update.prior)``, 0 at the default prior 0.5), nothing observed, the voxel
    layer unknown.

    The one place a :class:`FusionState` starts from, for a rolling window and a fixed map alike.

    Args:
        params: the pipeline's settings (the prior, the resolution, the voxel layer).
        grid: a 2D grid to map on, at ``params``' resolution; with ``params.rolling`` False it
            is the fixed map (a room, a log's extent).  None: a ``size_m`` square window
            centred on ``centre``.
        size_m: the window's edge (m), without ``grid``.
        centre: ``(x, y)`` of the window's centre (m), without ``grid``.

    Raises:
        ValueError: for a grid that is not 2D or not at ``params``' resolution.
    """
    res = params.update.window.resolution
    if grid is None:
        c = np.asarray(centre, np.float64)
        g = grid_2d(size_m, size_m, res, origin=tuple(c - size_m / 2))
    else:
        if not isinstance(grid, Grid) or grid.ndim != 2:
            raise ValueError(f"grid must be a 2D Grid, got {getattr(grid, 'shape', type(grid).__name__)}")
        if not np.isclose(grid.resolution, res, rtol=1e-9, atol=0.0):
            raise ValueError(f"grid must have the params' resolution {res} m, got {grid.resolution} m")
        g = grid
    l0 = jnp.full(g.shape, logit(params.update.prior), jnp.float32)
    return FusionState(grid=g, us_logodds=l0, us_observed=jnp.zeros(g.shape, bool),
                       voxels=cam.init_voxels(g, params.voxels))


class Observation(eqx.Module):
    """What arrives in one time step (padded to static sizes; a batch over time for :func:`run`).

    Attributes:
        robot: ``(3,)`` robot pose ``(x, y, yaw)`` in the map frame (m, m, rad).
        beams: ultrasound :class:`Beams` with sensor poses in the map frame; padding beams carry
            a NaN range (ignored, counted as such).
        cloud: ``(N, 3)`` float32 camera points in the camera frame (m).
        cloud_mask: ``(N,)`` bool, valid points.
        camera_pose: ``(4, 4)`` float32 camera-to-map transform.
        has_frame: ``()`` bool, a camera frame arrived this step.
        sensor: optional ``(B,)`` int32 index of each beam's model in a per-sensor
            ``FusionParams.model`` (leaves stacked ``(S,)``); None: one model for every beam.
    """

    robot: Float[Array, " 3"]
    beams: Beams
    cloud: Float[Array, "N 3"]
    cloud_mask: Bool[Array, " N"]
    camera_pose: Float[Array, "4 4"]
    has_frame: Bool[Array, ""]
    sensor: Int[Array, " B"] | None = None


def make_observation(robot, beams: Beams, cloud=None, cloud_mask=None, camera_pose=None, *,
                     max_points: int = 0) -> Observation:
    """Build an :class:`Observation`, checking it at the boundary.

    Args:
        robot: ``(3,)`` robot pose (m, m, rad).
        beams: ultrasound beams (pad with NaN ranges to a fixed count across steps).
        cloud: optional ``(N, 3)`` camera points (camera frame, m); NaN/inf points are dropped
            and counted by the camera update.
        cloud_mask: optional ``(N,)`` bool; defaults to all points valid.
        camera_pose: ``(4, 4)`` transform or ``(x, y, z, yaw, pitch)``; required with a cloud.
        max_points: pad or truncate the cloud to this many points (static size); 0 keeps N.

    Raises:
        ValueError: naming the argument, for a cloud that is not ``(N, 3)``, a mask of the wrong
            length, a pose containing NaN, or a cloud without a camera pose.
    """
    r = V.array("robot", robot, shape=(3,))
    if not np.all(np.isfinite(np.asarray(r, np.float64))):
        raise ValueError(f"robot pose must be finite, got {np.asarray(r).tolist()}")
    if cloud is None:
        n = max(int(max_points), 1)
        pts = np.zeros((n, 3), np.float32)
        msk = np.zeros(n, bool)
        pose = np.eye(4, dtype=np.float32)
        has = False
    else:
        pts = np.asarray(V.array("cloud", cloud, ndim=2), np.float32)
        if pts.shape[1] != 3:
            raise ValueError(f"cloud must have shape (N, 3), got {pts.shape}")
        msk = np.ones(len(pts), bool) if cloud_mask is None else np.asarray(cloud_mask)
        if msk.shape != (len(pts),) or msk.dtype != bool:
            raise ValueError(f"cloud_mask must be a bool array of shape ({len(pts)},), got {msk.dtype} {msk.shape}")
        if camera_pose is None:
            raise ValueError("camera_pose is required with a cloud")
        cp = np.asarray(camera_pose, np.float64)
        if not np.all(np.isfinite(cp)):
            raise ValueError(f"camera_pose must be finite, got {cp.tolist()}")
        pose = np.asarray(as_pose_matrix(cp), np.float32)
        if max_points:
            n = int(max_points)
            if len(pts) >= n:
                pts, msk = pts[:n], msk[:n]
            else:
                pts = np.concatenate([pts, np.zeros((n - len(pts), 3), np.float32)])
                msk = np.concatenate([msk, np.zeros(n - len(msk), bool)])
        has = True
    return Observation(robot=jnp.asarray(r, jnp.float32), beams=beams, cloud=jnp.asarray(pts),
                       cloud_mask=jnp.asarray(msk), camera_pose=jnp.asarray(pose), has_frame=jnp.asarray(has))


def beams_from_mounts(robot, mounts, ranges, *, min_range, max_range, fov, confidence=None) -> Beams:
    """Ultrasound beams in the map frame from the robot pose and each sensor's mounting pose.

    Args:
        robot: ``(3,)`` robot pose ``(x, y, yaw)`` (m, m, rad).
        mounts: ``(S, 3)`` sensor poses ``(x, y, yaw)`` on the robot (m, m, rad).
        ranges: ``(S,)`` readings (m), NaN for sensors that did not fire this step.
    """
    r = np.asarray(robot, np.float64)
    m = np.asarray(V.array("mounts", mounts, ndim=2), np.float64)
    if m.shape[1] != 3:
        raise ValueError(f"mounts must have shape (S, 3), got {m.shape}")
    p = compose_mount(r, m)
    from jaxfusion.core.beams import make_beams
    return make_beams(p[:, 0], p[:, 1], p[:, 2], ranges, min_range=min_range, max_range=max_range, fov=fov,
                      confidence=confidence)


class StepInfo(eqx.Module):
    """Per-step diagnostics.

    Attributes:
        counts: ultrasound reading counts by kind.
        gate: ``(B,)`` int32 gate case of each beam (0 none, 1 A, 2 B, 3 C).
        camera: the camera update's point counts.
        preprocess: what the Fig. 6 pre-processing did to the step's frame (zeros without one).
    """

    counts: ReadingCounts
    gate: Int[Array, " B"]
    camera: cam.CameraCounts
    preprocess: pre.PreprocessCounts


def _move(params: FusionParams, state: FusionState, robot) -> FusionState:
    """Stage 1 of :func:`step`: the rolling window follows the robot (``robot``: ``(3,)``)."""
    if not params.rolling:
        return state
    grid = state.grid
    l0 = logit(params.update.prior)
    new_grid, L = recentre_on(grid, state.us_logodds, robot[:2], l0)
    _, seen = recentre_on(grid, state.us_observed, robot[:2], False)
    vox = state.voxels
    if params.use_camera:  # without a camera the voxel layer stays empty: no need to move it
        _, vox = recentre_on(grid, vox, robot[:2], jnp.uint8(VOXEL_UNKNOWN))
    return FusionState(grid=new_grid, us_logodds=L, us_observed=seen, voxels=vox)


def _see(params: FusionParams, state: FusionState, obs: Observation):
    """Stage 2 of :func:`step`: pre-process and integrate the camera frame.  Returns the voxels,
    the camera counts, the pre-processing counts, the camera-occupied mask the gate uses (or
    None) and the beams to integrate."""
    vox = state.voxels
    zero_counts = cam.CameraCounts(*(jnp.zeros((), jnp.int32),) * 4)
    if params.use_camera:
        def with_frame(v):
            pts, msk, pcounts = pre.preprocess_kernel(obs.cloud, obs.cloud_mask, params.preprocess)
            v, c = cam.update_kernel(v, state.grid, pts, msk, obs.camera_pose, params.voxels)
            # the pre-processing drops NaN / inf points: count them in the frame as it arrived
            bad = obs.cloud_mask & ~jnp.all(jnp.isfinite(obs.cloud), axis=-1)
            return v, eqx.tree_at(lambda k: k.n_nonfinite, c, jnp.sum(bad.astype(jnp.int32))), pcounts

        vox, ccounts, pcounts = jax.lax.cond(obs.has_frame, with_frame,
                                             lambda v: (v, zero_counts, pre.zero_counts()), vox)
        layer = cam.camera_layer_kernel(vox, params.voxels)
    else:
        ccounts, pcounts = zero_counts, pre.zero_counts()
        layer = None

    beams = obs.beams
    if not params.use_ultrasound:
        beams = eqx.tree_at(lambda b: b.range, beams, jnp.full_like(beams.range, jnp.nan))
    cam_occ = (layer == LETHAL) if (params.gate and layer is not None) else None
    return vox, ccounts, pcounts, cam_occ, beams


def check_observation(obs: Observation, lead: tuple = ()) -> None:
    """Check the shapes of an :class:`Observation` built by hand (static, so this also holds under
    ``jit``); ``lead`` are leading batch axes (``(N,)`` for :func:`step_many`).

    Raises:
        ValueError: naming the field and its shape.
    """
    if not isinstance(obs, Observation):
        raise ValueError(f"obs must be an Observation (make_observation), got {type(obs).__name__}")
    n = len(lead)

    def need(name, a, tail):
        shp = tuple(np.shape(a))
        if len(shp) != n + len(tail) or shp[:n] != tuple(lead) or any(
                t is not None and d != t for d, t in zip(shp[n:], tail)):
            want = ", ".join(str(d) for d in (*lead, *("*" if t is None else t for t in tail)))
            raise ValueError(f"obs.{name} must have shape ({want}), got {shp}")
        return shp

    need("robot", obs.robot, (3,))
    pts = need("cloud", obs.cloud, (None, 3))
    need("cloud_mask", obs.cloud_mask, (pts[n],))
    need("camera_pose", obs.camera_pose, (4, 4))
    need("has_frame", obs.has_frame, ())
    b = need("beams.range", obs.beams.range, (None,))
    for f in ("x", "y", "yaw", "min_range", "max_range", "fov", "confidence", "z", "pitch", "fov_v"):
        need(f"beams.{f}", getattr(obs.beams, f), (b[n],))
    if obs.sensor is not None:
        need("sensor", obs.sensor, (b[n],))


def _sensor(params: FusionParams, obs: Observation):
    """The beams' sensor index when ``params`` maps each sensor with its own model."""
    if params.sensor_ids is None:
        return None
    if obs.sensor is None:
        raise ValueError("params map each sensor with its own model (sensor_ids), but the observations carry no "
                         "sensor index (Observation.sensor); replay a jaxfusion log, whose readings name their sensor")
    return obs.sensor


def step(params: FusionParams, state: FusionState, obs: Observation) -> tuple[FusionState, StepInfo]:
    """One pure time step of the fusion pipeline (see the module docs for the stages).

    Raises:
        ValueError: for an observation of the wrong shapes (:func:`check_observation`).
    """
    check_observation(obs)
    state = _move(params, state, obs.robot)
    vox, ccounts, pcounts, cam_occ, beams = _see(params, state, obs)
    L = state.us_logodds
    L_new, kind, gate = fused_update(params.update, state.grid, params.model, beams, L, cam_occ,
                                     chunk=params.chunk, sensor=_sensor(params, obs))
    seen = state.us_observed | (L_new != L)
    info = StepInfo(counts=count_kinds(kind), gate=gate, camera=ccounts, preprocess=pcounts)
    return FusionState(grid=state.grid, us_logodds=L_new, us_observed=seen, voxels=vox), info


def step_many(params: FusionParams, states: FusionState, obs: Observation) -> tuple[FusionState, StepInfo]:
    """:func:`step` of ``N`` runs at once (leaves of ``states`` and ``obs`` with a leading
    ``N`` axis): the per-run stages under ``vmap``, the ultrasound update of all runs' beams as
    one batch (:func:`jaxfusion.indoor.gate.fused_update_many`).  Each run's result equals
    :func:`step` on it alone (gate cases exactly, log-odds to float rounding); this is what
    :func:`jaxfusion.replay` scans over time."""
    check_observation(obs, tuple(np.shape(obs.robot))[:1])
    states = jax.vmap(lambda s, r: _move(params, s, r))(states, obs.robot)
    vox, ccounts, pcounts, cam_occ, beams = jax.vmap(lambda s, o: _see(params, s, o))(states, obs)
    L = states.us_logodds
    L_new, kind, gate = fused_update_many(params.update, states.grid, params.model, beams, L, cam_occ,
                                          chunk=params.chunk, sensor=_sensor(params, obs))
    seen = states.us_observed | (L_new != L)
    info = StepInfo(counts=jax.vmap(count_kinds)(kind), gate=gate, camera=ccounts, preprocess=pcounts)
    return FusionState(grid=states.grid, us_logodds=L_new, us_observed=seen, voxels=vox), info


def merged(params: FusionParams, state: FusionState) -> MergedMap:
    """The fused map of a state (a kernel; :data:`merged_jit` outside one)."""
    layer = cam.camera_layer_kernel(state.voxels, params.voxels)
    if not params.use_camera:
        layer = jnp.full_like(layer, NO_INFORMATION)
    L = state.us_logodds
    seen = state.us_observed
    if not params.use_ultrasound:
        seen = jnp.zeros_like(seen)
    return merge(layer, L, seen, params.threshold)


@eqx.filter_jit
def run(params: FusionParams, state: FusionState, observations: Observation) -> tuple[FusionState, StepInfo]:
    """Drive :func:`step` over a log (``observations`` stacked along a leading time axis)."""
    return jax.lax.scan(lambda s, o: step(params, s, o), state, observations)


step_jit = eqx.filter_jit(step)
merged_jit = eqx.filter_jit(merged)

__all__ = ["MergedMap", "merge", "FusionParams", "fusion_params", "FusionState", "init_state", "Observation", "check_observation",
           "make_observation", "beams_from_mounts", "StepInfo", "step", "step_many", "merged", "run", "step_jit",
           "merged_jit"]
