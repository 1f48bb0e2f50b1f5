"""Log-odds updates of a grid from batches of beams (add, then clamp; OctoMap's rule).

* :func:`beam_updates` turns beams into per-cell log-odds increments in their windows
  (rasterise, then ask the sensor model); each cell is touched at most once per beam because
  the window holds each grid cell at most once.
* :func:`integrate_batched` adds the increments of all ``B`` beams at once (one scatter-add),
  then clamps: the order of beams within the batch does not matter.
* :func:`integrate_sequential` applies beams one by one through ``lax.scan``, clamping after
  each, as a ROS layer would.  The two agree whenever no clamp bound is reached.

``delta = logit(p) - logit(prior)``.  Log-odds are float32; clamping bounds default to
OctoMap's ``[-2.0, 3.5]``.  Conversions clip probabilities to ``[1e-6, 1 - 1e-6]`` and log-odds
to ``[-30, 30]``, so they never give NaN or inf.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxfusion import _validate as V
from jaxfusion.core.beams import Beams, ReadingCounts, count_kinds, sanitise_beams
from jaxfusion.core.grid import Grid
from jaxfusion.core.models import SensorModel, check_model
from jaxfusion.core.raster2d import (
    CLEARING,
    MARKING,
    SEG_BLOCK,
    SEG_CELLS,
    ConeWindow,
    add_runs,
    cone_windows,
    crop_runs,
    gather_runs,
    prepare_beam,
    prepare_columns,
    rasterise,
    run_buffer,
    run_buffer_shape,
    scatter_runs,
    segment_bound,
    segment_cells,
    segment_columns,
    segment_count,
)

P_EPS = 1e-6


# logit and expit are jitted so that a call outside a kernel (a state's prior, a map's
# probabilities) runs one compiled program, not one per operation
@jax.jit
def logit(p):
    """Log-odds of probability ``p`` (clipped to ``[1e-6, 1 - 1e-6]``; never inf or NaN)."""
    p = jnp.clip(jnp.nan_to_num(jnp.asarray(p, jnp.float32), nan=0.5), P_EPS, 1.0 - P_EPS)
    return jnp.log(p) - jnp.log1p(-p)


@jax.jit
def expit(l):
    """Probability from log-odds ``l`` (NaN maps to 0.5)."""
    l = jnp.clip(jnp.nan_to_num(jnp.asarray(l, jnp.float32), nan=0.0), -30.0, 30.0)
    return jax.nn.sigmoid(l)


def _logit_fast(p):
    """Log-odds of a probability already inside (0, 1) (models clip their output)."""
    return jnp.log(p / (1.0 - p))


def as_f32(v) -> np.ndarray:
    """``v`` as a float32 NumPy array: a setting held as an array leaf, so that configurations
    differing only in its value share one compiled program (and can be swept)."""
    return np.asarray(v, np.float32)


class UpdateConfig(eqx.Module):
    """Settings of a log-odds update.

    Attributes:
        windows: the static per-beam windows, of growing reach (:func:`cone_windows`); the
            last one holds any beam.
        max_range: the largest sensor range the windows were sized for (m; static).
        prior: prior occupancy probability (the map's "unknown").
        clamp_min, clamp_max: log-odds clamping bounds.

    ``prior`` and the clamps are float32 array leaves, not static fields: a map at another
    prior or clamp runs the program compiled for the first one (the windows and the range set
    the shapes, so they stay static).
    """

    windows: tuple[ConeWindow, ...]
    max_range: float = eqx.field(static=True, default=0.0)
    prior: Float[Array, ""] = eqx.field(default=0.5, converter=as_f32)
    clamp_min: Float[Array, ""] = eqx.field(default=-2.0, converter=as_f32)
    clamp_max: Float[Array, ""] = eqx.field(default=3.5, converter=as_f32)

    @property
    def window(self) -> ConeWindow:
        """The largest window (the one every beam fits)."""
        return self.windows[-1]


def make_config(resolution: float, max_range: float, max_fov: float, model: SensorModel, *,
                prior: float = 0.5, clamp_min: float = -2.0, clamp_max: float = 3.5,
                buckets: int = 4) -> UpdateConfig:
    """Build an :class:`UpdateConfig` whose window fits beams up to ``max_range`` (m) and
    ``max_fov`` (rad) with ``model``'s marking band, checking every argument.  ``buckets``
    windows of growing reach let short readings use small windows (1 = a single window).

    Raises:
        ValueError: naming the argument, for a prior outside (0, 1), ``clamp_min >= clamp_max``,
            a prior whose log-odds lie outside the clamp, or a bad resolution / range / angle.
    """
    p, lo, hi = V.prior_in_clamp(prior, clamp_min, clamp_max)
    check_model(model)
    res = V.positive("resolution", resolution)
    band = model.max_band(V.positive("max_range", max_range), res)
    windows = cone_windows(res, max_range, max_fov, band, buckets)
    return UpdateConfig(windows=windows, max_range=float(max_range), prior=p, clamp_min=lo, clamp_max=hi)


class BeamUpdates(eqx.Module):
    """Per-cell log-odds increments of a batch of beams.

    Attributes:
        row, start: ``(B, n_u)`` int32 run addresses (see :class:`jaxfusion.Raster`).
        flip: ``(B,)`` bool, the beam's runs hold its cells in reverse order.
        flat: ``(B, n_u, n_v)`` int32 flat cell index (``H * W`` where the cell is not touched).
        delta: ``(B, n_u, n_v)`` float32 log-odds increment (0 where not touched).
        marking: ``(B, n_u, n_v)`` bool, the cell is in the beam's marking area.
        clearing: ``(B, n_u, n_v)`` bool, the cell is in the beam's clearing area.
        kind: ``(B,)`` int32 reading kind.
    """

    row: Int[Array, "B U"]
    start: Int[Array, "B U"]
    flip: Bool[Array, " B"]
    flat: Int[Array, "B U V"]
    delta: Float[Array, "B U V"]
    marking: Bool[Array, "B U V"]
    clearing: Bool[Array, "B U V"]
    kind: Int[Array, " B"]


def stack_models(models) -> SensorModel:
    """One model of ``S`` sensors: the models (all of one type) with their array leaves stacked
    along a leading axis, ``(S,)``; pass it with a per-beam ``sensor`` index to the updates.

    Raises:
        ValueError: for no model, or models of different types.
    """
    models = list(models)
    if not models:
        raise ValueError("models must hold at least one SensorModel")
    kinds = {type(m).__name__ for m in models}
    if len(kinds) > 1:
        raise ValueError(f"models must all be of one type to be stacked, got {sorted(kinds)}")
    for i, m in enumerate(models):
        try:
            check_model(m)
        except ValueError as e:
            raise ValueError(f"models[{i}]: {e}") from None
    return jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *models)


def model_of_beam(model: SensorModel, sensor) -> SensorModel:
    """The per-sensor ``model`` (leaves ``(S,)``, :func:`stack_models`) gathered at each beam's
    ``sensor`` index (any shape): leaves of ``sensor``'s shape."""
    idx = jnp.asarray(sensor, jnp.int32)
    return jax.tree_util.tree_map(lambda a: a[idx], model)


def beam_updates(config: UpdateConfig, grid: Grid, model: SensorModel, beams: Beams,
                 sensor: Int[Array, " B"] | None = None) -> BeamUpdates:
    """Rasterise ``beams`` and evaluate ``model`` on their cells (pure kernel, not jitted).

    ``sensor``: optional ``(B,)`` index of each beam's model in a per-sensor ``model`` whose
    leaves are stacked ``(S,)`` (:func:`stack_models`); None: one model for every beam."""
    kind, R, beams = sanitise_beams(beams)
    res = grid.resolution
    l_prior = logit(config.prior)

    def one(model, x, y, yaw, fov, R, band, kind, rmax, conf):
        ras = rasterise(config.window, grid, x, y, yaw, fov / 2, R, band, kind, rmax)
        marking = ras.cone == MARKING
        p = model.prob(ras.r, ras.a2, ras.theta, R, conf, marking, res)
        delta = jnp.where(ras.cone > 0, _logit_fast(p) - l_prior, 0.0)
        return ras.row, ras.start, ras.flip, ras.flat, delta, marking, ras.cone == CLEARING

    args = (beams.x, beams.y, beams.yaw, beams.fov, R)
    rest = (kind, beams.max_range, beams.confidence)
    if sensor is None:
        band = model.band(R, res)
        out = jax.vmap(lambda *a: one(model, *a))(*args, band, *rest)
    else:  # each beam's own model, gathered per beam and mapped over with the beam
        per = model_of_beam(model, sensor)
        out = jax.vmap(one)(per, *args, per.band(R, res), *rest)
    row, start, flip, flat, delta, marking, clearing = out
    return BeamUpdates(row=row, start=start, flip=flip, flat=flat, delta=delta, marking=marking,
                       clearing=clearing, kind=kind)


def gated_delta(upd: BeamUpdates, mark_ok: Bool[Array, " B"] | None) -> Float[Array, "B U V"]:
    """Increments with the marking cells of beams whose ``mark_ok`` is False zeroed."""
    if mark_ok is None:
        return upd.delta
    return jnp.where(upd.marking & ~mark_ok[:, None, None], 0.0, upd.delta)


def apply_batched(config: UpdateConfig, grid: Grid, logodds: Float[Array, "H W"], upd: BeamUpdates,
                  mark_ok: Bool[Array, " B"] | None = None) -> Float[Array, "H W"]:
    """Add all increments at once, then clamp.  ``mark_ok`` (per beam) suppresses marking cells."""
    acc = scatter_runs(grid, config.window, upd.row, upd.start, gated_delta(upd, mark_ok))
    return add_then_clamp(logodds, acc, config.clamp_min, config.clamp_max)


def apply_sequential(config: UpdateConfig, grid: Grid, logodds: Float[Array, "H W"], upd: BeamUpdates,
                     mark_ok: Bool[Array, " B"] | None = None) -> Float[Array, "H W"]:
    """Apply beams one at a time with ``lax.scan``, clamping after each
    (:func:`add_then_clamp_sequential`)."""
    return add_then_clamp_sequential(logodds, upd.flat, gated_delta(upd, mark_ok), config.clamp_min,
                                     config.clamp_max)


# ---------------------------------------------------------------------------------------------
# Shared by the 2D update here and the 3D one (jaxfusion.underwater.sonar3d): the rule and the
# checks at the boundary
# ---------------------------------------------------------------------------------------------


def add_then_clamp(logodds, delta, clamp_min: float, clamp_max: float):
    """OctoMap's rule for a batch: add the summed increments ``delta`` (the map's shape), then
    clamp every cell to ``[clamp_min, clamp_max]`` (pure kernel)."""
    return jnp.clip(logodds + delta, clamp_min, clamp_max)


def add_then_clamp_sequential(logodds, flat, delta, clamp_min: float, clamp_max: float):
    """OctoMap's rule beam by beam (``lax.scan``, pure kernel): the map is clamped, then each
    beam adds its increments to the cells it touches and clamps them.

    Args:
        logodds: the map, any shape (2D or 3D).
        flat: ``(B, ...)`` int32 flat cell index of each beam's window cells; an index past the
            map's last cell (``logodds.size``) marks a cell the beam does not touch.  A beam
            touches each cell at most once (its window holds each grid cell once).
        delta: ``(B, ...)`` float32 increments, the shape of ``flat``.

    Returns:
        the new map, the shape of ``logodds``.  Whenever the map starts inside the bounds this
        equals clamping the whole map after every beam, cell for cell.
    """
    shape = logodds.shape

    def body(m, xs):
        f, d = xs
        f, d = f.reshape(-1), d.reshape(-1)
        cur = m.at[f].get(mode="fill", fill_value=0.0, unique_indices=True)
        m = m.at[f].set(jnp.clip(cur + d, clamp_min, clamp_max), mode="drop", unique_indices=True)
        return m, None

    out, _ = jax.lax.scan(body, jnp.clip(logodds, clamp_min, clamp_max).reshape(-1), (flat, delta))
    return out.reshape(shape)


def check_update_inputs(grid: Grid, model: SensorModel, beams: Beams, logodds, *, ndim: int, resolution: float,
                        reach: float, half_angles: dict[str, float]) -> bool:
    """The checks every log-odds update makes at its boundary, in plain Python (before jit).

    Args:
        grid: must be a :class:`Grid` of ``ndim`` dimensions at ``resolution`` (the config's).
        model: must be a :class:`SensorModel`.
        beams: their largest ``max_range`` plus the model's band must lie within ``reach`` (m),
            and for each ``field, half`` of ``half_angles`` (``{"fov": ...}``) their widest
            opening ``beams.<field>`` within ``2 * half`` (rad), the window's.
        logodds: a float32 map of the grid's shape.

    Returns:
        True when ``beams`` holds at least one beam with values on the host (not traced), so
        that a caller may check more of them (the 3D update: their tilt).

    Raises:
        ValueError: naming the argument, for any of the above.
    """
    if not isinstance(grid, Grid) or grid.ndim != ndim:
        raise ValueError(f"grid must be a {ndim}D Grid, got shape {getattr(grid, 'shape', None)}")
    if abs(grid.resolution - resolution) > 1e-12:
        raise ValueError(f"grid.resolution {grid.resolution} differs from the config's {resolution}")
    if not isinstance(model, SensorModel):
        raise ValueError(f"model must be a SensorModel, got {type(model).__name__}")
    lo = V.array("logodds", logodds, shape=grid.shape)
    if V.is_concrete(logodds) and np.asarray(lo).dtype != np.float32:
        raise ValueError(f"logodds must be float32, got {np.asarray(lo).dtype}")
    if not V.is_concrete(beams.max_range) or not beams.n:
        return False
    rmax = float(np.max(np.asarray(beams.max_range)))
    if rmax + model.max_band(rmax, grid.resolution) > reach + 1e-6:
        raise ValueError(f"beams.max_range {rmax} plus the model's band exceeds the window's reach "
                         f"{reach}; build the config with a larger max_range")
    for field, half in half_angles.items():
        widest = float(np.max(np.asarray(getattr(beams, field))))
        if widest / 2 > half + 1e-6:
            raise ValueError(f"beams.{field} {widest} exceeds the window's max_{field} {2 * half}")
    return True


def _check_inputs(config: UpdateConfig, grid: Grid, model: SensorModel, beams: Beams, logodds):
    w = config.window
    check_update_inputs(grid, model, beams, logodds, ndim=2, resolution=w.resolution, reach=w.reach,
                        half_angles={"fov": w.max_half_angle})


class BeamGate(NamedTuple):
    """A per-beam rule of :func:`batched_update` that reads a layer on each beam's cells.

    Attributes:
        flags: ``flags(marking, clearing, layer_cells) -> (C, F) bool``, per beam, from
            ``(C, ...)`` bool arrays of some of its cells; a beam's flags are the OR over all
            its cells (so any-reductions only).
        decide: ``decide(flags, marks) -> (tag, veto)``: ``flags`` ``(C, F)`` bool (None
            without a layer), ``marks`` ``(C,)`` bool; a ``(C,)`` int32 tag and a ``(C,)`` bool
            ``veto`` (that beam's marking cells do not count) or None.
    """

    flags: Callable
    decide: Callable


def batched_update(config: UpdateConfig, grid: Grid, model: SensorModel, beams: Beams,
                   logodds: Float[Array, "H W"], layer: Bool[Array, "H W"] | None = None, gate=None,
                   chunk: int = 128, sensor: Int[Array, " B"] | None = None
                   ) -> tuple[Float[Array, "H W"], Int[Array, " B"], Int[Array, " B"]]:
    """The batched update as one pass: rasterise, evaluate the model, (gate,) slice-scatter.

    Pure kernel (not jitted).  Each beam's scalars are prepared
    (:func:`jaxfusion.core.raster2d.prepare_beam`), the beams sorted by how many segments of
    :data:`~jaxfusion.core.raster2d.SEG_CELLS` cells their own cone needs
    (:func:`~jaxfusion.core.raster2d.segment_count`) and cut into chunks of ``chunk`` beams;
    each chunk prepares its beams' columns (:func:`~jaxfusion.core.raster2d.prepare_columns`)
    and evaluates their segments
    in blocks of :data:`~jaxfusion.core.raster2d.SEG_BLOCK` (as many as its largest beam needs:
    a dynamic trip count, so one loop body serves every count) and adds them into a run
    buffer.  The ``(B, n_u, n_v)`` cell arrays never exist at once, and a short echo is not
    evaluated over a long window.  The sum does not depend on the order, so sorting changes
    nothing but speed.

    Args:
        layer: optional ``(H, W)`` bool layer that ``gate`` reads on each beam's cells.
        gate: optional per-beam rule, a :class:`BeamGate`: over a chunk of ``C`` beams,
            ``gate.flags(marking, clearing, layer_cells)`` (``(C, ...)`` bool cells of a block
            of each beam's segments) gives ``(C, F)`` bool flags, OR-ed over the blocks (a
            beam's cone spans several), and ``gate.decide(flags, marks)`` (``flags`` None
            without a layer; ``marks``: ``(C,)`` bool, the beam has an echo to mark) a
            ``(C,)`` int32 tag and a ``(C,)`` bool ``veto`` (those beams' marking cells do not
            count) or None.  The fusion gate of Forouher et al. is
            :func:`jaxfusion.indoor.gate.fused_update`.
        sensor: optional ``(B,)`` int index of each beam's model in a per-sensor ``model``
            (leaves stacked ``(S,)``, :func:`stack_models`), gathered per beam; None: one model
            for every beam (and the same program as before the option existed).

    Returns:
        ``(new_logodds, kind, tag)``: the clamped map, each beam's reading kind and its tag
        from ``gate`` (without a gate, 1 for a beam that marks and 0 otherwise), both in the
        beams' original order.
    """
    one = lambda a: a[None]  # noqa: E731
    grids = Grid(origin=grid.origin[None], resolution=grid.resolution, shape=grid.shape)
    L, kind, tag = batched_update_many(config, grids, model, jax.tree_util.tree_map(one, beams), logodds[None],
                                       None if layer is None else layer[None], gate, chunk=chunk,
                                       sensor=None if sensor is None else sensor[None])
    return L[0], kind[0], tag[0]


def batched_update_many(config: UpdateConfig, grids: Grid, model: SensorModel, beams: Beams,
                        logodds: Float[Array, "N H W"], layer: Bool[Array, "N H W"] | None = None, gate=None,
                        chunk: int = 128, sensor: Int[Array, "N B"] | None = None
                        ) -> tuple[Float[Array, "N H W"], Int[Array, "N B"], Int[Array, "N B"]]:
    """:func:`batched_update` of ``N`` maps at once, one batch of ``B`` beams each.

    Args:
        grids: the maps' grids: one static shape and resolution, ``(N, 2)`` origins (m).
        beams: ``(N, B)`` beams, row ``n`` in map ``n``'s frame.
        logodds: ``(N, H, W)`` maps; layer: ``(N, H, W)`` layers for ``gate``, or None.
        gate: the per-beam rule of :func:`batched_update`, or None.
        sensor: ``(N, B)`` per-beam model index, or None (see :func:`batched_update`).

    All ``N * B`` beams are sorted by their segment counts (stably) and cut into chunks, each
    walking as many blocks as its own beams need (under ``vmap`` over maps every chunk would
    walk the most blocks of any map).  Each beam is
    rasterised in its own map's frame and added into its map's rows of one stacked run buffer.
    A map's beams keep their relative order (a stable sort) and a cell's geometry is
    bit-identical in every window of a set, so every map gets the sums it would get alone, the
    tags and reading kinds exactly and the log-odds to float rounding (XLA may contract a
    window's per-cell arithmetic into fused multiply-adds differently from another's: 1 ulp in a
    few cells, measured).

    Returns:
        ``(new_logodds, kind, tag)`` with shapes ``(N, H, W)``, ``(N, B)``, ``(N, B)``.
    """
    if layer is not None and gate is None:
        raise ValueError("a layer needs a gate that reads it: pass gate=")
    big = config.window
    N, B = beams.range.shape
    if N * B == 0:  # an empty batch is a no-op (bar the clamp every update applies)
        empty = jnp.zeros((N, B), jnp.int32)
        return add_then_clamp(logodds, jnp.zeros_like(logodds), config.clamp_min, config.clamp_max), empty, empty
    H, W = grid_shape = grids.shape
    res = grids.resolution
    flat = jax.tree_util.tree_map(lambda a: a.reshape((N * B,) + a.shape[2:]), beams)
    map_of = jnp.repeat(jnp.arange(N, dtype=jnp.int32), B)
    kind, R, flat = sanitise_beams(flat)
    if sensor is None:
        band = model.band(R, res)
        sid = None
    else:  # per-beam models: each beam's parameters are gathered with its chunk (leaves (C,))
        sid = jnp.asarray(sensor, jnp.int32).reshape(N * B)
        band = model_of_beam(model, sid).band(R, res)
    origin = grids.origin[map_of]

    def prep_one(org, x, y, yaw, fov, R, band, kind, rmax):
        g = Grid(origin=org, resolution=res, shape=grid_shape)
        return prepare_beam(big, g, x, y, yaw, fov / 2, R, band, kind, rmax)

    grid = Grid(origin=grids.origin[0], resolution=res, shape=grid_shape)  # shape and resolution only
    n = N * B
    # at least two chunks: a loop that runs once is inlined by XLA, which then fuses the
    # preparation into the per-segment gathers (one chunk of 64 beams took 19 ms, two 2.3)
    C = max(1, min(chunk, -(-n // 2)))
    n_chunks = -(-n // C)
    pad = n_chunks * C - n
    # sort the beams by how many segments their own cone needs; only the beams' scalars are
    # sorted and cut into chunks (a beam's columns are prepared inside its chunk's loop step:
    # gathering each chunk's columns of all beams' prepared arrays cost more than preparing
    # them there); the chunks' padding repeats the largest beam with ``real`` False, which
    # zeroes its increments and its tag
    bs_all = jax.vmap(prep_one)(origin, flat.x, flat.y, flat.yaw, flat.fov, R, band, kind, flat.max_range)
    need = jax.vmap(lambda b: segment_count(big, grid, b))(bs_all)
    order = jnp.argsort(need, stable=True)
    take = jnp.concatenate([order, jnp.broadcast_to(order[-1:], (pad,))]) if pad else order

    def chunked(a):
        return a.reshape((n_chunks, C) + a.shape[1:])

    G = SEG_BLOCK
    rows_n, width = run_buffer_shape(grid, big)
    xs = (jax.tree_util.tree_map(lambda a: chunked(a[take]), bs_all), chunked(flat.confidence[take]),
          chunked(jnp.arange(n + pad) < n), chunked(map_of[take] * rows_n), None if sid is None else chunked(sid[take]))
    l_prior = logit(config.prior)
    layer_buf = None
    if layer is not None:
        layer_buf = jax.vmap(lambda c: run_buffer(grid, big, c, False))(layer).reshape(N * rows_n, width)

    n_seg_all = -(-segment_bound(big) // G) * G

    def block_cells(b, pp, cols, row0):
        c = jax.lax.dynamic_slice_in_dim(cols, b * G, G, axis=1)
        ras = jax.vmap(lambda p, c: segment_cells(big, grid, p, G, b * G, c))(pp, c)
        return ras, ras.row + row0[:, None]

    def block_delta(b, pp, cols, conf, real, row0, veto, sid_c):
        ras, row = block_cells(b, pp, cols, row0)
        marking = ras.cone == MARKING
        # per-beam models: leaves (C, 1, 1), broadcast over each beam's cells
        m = model if sid_c is None else jax.tree_util.tree_map(lambda a: a[:, None, None], model_of_beam(model, sid_c))
        p = m.prob(ras.r, ras.a2, ras.theta, pp.R[:, None, None], conf[:, None, None], marking, res)
        keep = (ras.cone > 0) & real[:, None, None]
        if veto is not None:
            keep = keep & ~(marking & veto[:, None, None])
        return row, ras.start, jnp.where(keep, _logit_fast(p) - l_prior, 0.0)

    def block_flags(b, pp, cols, row0):
        ras, row = block_cells(b, pp, cols, row0)
        cells_on = gather_runs(layer_buf, big, row, ras.start, SEG_CELLS)
        return gate.flags(ras.cone == MARKING, ras.cone == CLEARING, cells_on)

    # Chunk by chunk (one loop), each chunk's beams block by block of SEG_BLOCK segments (an
    # inner loop of as many blocks as the chunk's largest beam needs): one loop body for any
    # segment count.  A gate that reads a layer needs each beam's whole cone before its marking
    # cells count, so it first walks the blocks for its flags (any-reductions per beam).
    def body(ci, carry):
        buf, cases = carry
        bs, conf, real, row0, sid_c = jax.tree_util.tree_map(
            lambda a: jax.lax.dynamic_index_in_dim(a, ci, keepdims=False), xs)
        pp = jax.vmap(lambda b: prepare_columns(big, grid, b))(bs)
        # blocks of the chunk: as many as its largest beam's segments need (counted on the
        # columns prepared here; the sort key only has to be close, for speed)
        nb = (jnp.max(jnp.sum(pp.seg_n, axis=-1)) + (G - 1)) // G
        # the column of every segment, once for all the chunk's blocks
        cols = jax.vmap(lambda p: segment_columns(p, n_seg_all))(pp)
        # (the boundary keeps the chunk's prepared columns materialised: fused into the
        # per-cell loop, their gathers are recomputed there, several times slower)
        pp, cols, conf, real, row0, nb, sid_c = jax.lax.optimization_barrier((pp, cols, conf, real, row0, nb, sid_c))
        marks = pp.marks & real
        if gate is None:
            case, veto = marks.astype(jnp.int32), None
        else:
            flags = None
            if layer_buf is not None:
                shape = jax.eval_shape(lambda p, c, r: block_flags(0, p, c, r), pp, cols, row0)
                flags = jax.lax.fori_loop(0, nb, lambda b, f: f | block_flags(b, pp, cols, row0),
                                          jnp.zeros(shape.shape, jnp.bool_))
            case, veto = gate.decide(flags, marks)

        def add_block(b, buf):
            return add_runs(buf, big, *block_delta(b, pp, cols, conf, real, row0, veto, sid_c))

        buf = jax.lax.fori_loop(0, nb, add_block, buf)
        return buf, jax.lax.dynamic_update_index_in_dim(cases, case, ci, 0)

    carry = (jnp.zeros((N * rows_n, width), jnp.float32), jnp.zeros((n_chunks, C), jnp.int32))
    carry = jax.lax.fori_loop(0, n_chunks, body, carry)
    buf, cases = carry
    # the fold under a conditional (whose two branches are the same): its output is then
    # materialised once; fused into each consumer instead (the caller's ``new != old`` as well
    # as the new map), XLA re-read the run buffer and its transposed half for each (profile)
    def fold(buf, logodds):
        acc = jax.vmap(lambda b: crop_runs(grid, big, b))(buf.reshape(N, rows_n, width))
        return jnp.clip(logodds + acc, config.clamp_min, config.clamp_max)

    out = jax.lax.cond(need[0] < 0, fold, fold, buf, logodds)
    cases = jnp.zeros(n, jnp.int32).at[order].set(cases.reshape(-1)[:n])
    return out, kind.reshape(N, B), cases.reshape(N, B)


@eqx.filter_jit
def _integrate(config, grid, model, beams, logodds, sequential: bool, sensor=None):
    if sequential:
        upd = beam_updates(config, grid, model, beams, sensor)
        return apply_sequential(config, grid, logodds, upd), count_kinds(upd.kind)
    out, kind, _ = batched_update(config, grid, model, beams, logodds, sensor=sensor)
    return out, count_kinds(kind)


def _check_sensor(model: SensorModel, beams: Beams, sensor):
    """``sensor``: None, or a ``(B,)`` int index into the ``(S,)`` leaves of a per-sensor model."""
    if sensor is None:
        return None
    s = np.asarray(sensor)
    if s.shape != np.shape(beams.range) or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"sensor must be a ({beams.n},) int array, got {s.dtype} of shape {s.shape}")
    leaves = [a for a in jax.tree_util.tree_leaves(model) if hasattr(a, "shape")]
    n_s = {int(np.shape(a)[0]) if np.ndim(a) else 0 for a in leaves}
    if len(n_s) != 1 or 0 in n_s:
        raise ValueError("a sensor index needs a per-sensor model (every leaf stacked (S,), see stack_models)")
    (S,) = n_s
    if s.size and (s.min() < 0 or s.max() >= S):
        raise ValueError(f"sensor indices must lie in [0, {S}), got {int(s.min())}..{int(s.max())}")
    return jnp.asarray(s, jnp.int32)


def integrate_batched(config: UpdateConfig, grid: Grid, model: SensorModel, beams: Beams,
                      logodds: Float[Array, "H W"], sensor=None) -> tuple[Float[Array, "H W"], ReadingCounts]:
    """Integrate ``B`` beams at once: sum their log-odds increments, then clamp.

    Args:
        config: window and clamping settings (:func:`make_config`).
        grid: the 2D grid the map lives on.
        model: the inverse sensor model.
        beams: ``B`` readings (:func:`make_beams`).
        logodds: ``(H, W)`` float32 map.
        sensor: optional ``(B,)`` int index of each beam's model in a per-sensor ``model``
            (:func:`stack_models`); None: ``model`` maps every beam.

    Returns:
        ``(new_logodds, counts)``: the clamped map and how many readings of each kind the batch
        held (NaN / out-of-range readings are counted as ignored and never touch the map).

    Raises:
        ValueError: for a map of the wrong shape or dtype, a grid whose resolution differs from
            the config's, beams that reach past the config's window, or a ``sensor`` index
            that does not fit the model.
    """
    sensor = _check_sensor(model, beams, sensor)
    _check_inputs(config, grid, model, beams, logodds)
    return _integrate(config, grid, model, beams, logodds, False, sensor)


def integrate_sequential(config: UpdateConfig, grid: Grid, model: SensorModel, beams: Beams,
                         logodds: Float[Array, "H W"], sensor=None) -> tuple[Float[Array, "H W"], ReadingCounts]:
    """Integrate beams one by one (``lax.scan``), clamping after each.  Same arguments and
    returns as :func:`integrate_batched`."""
    sensor = _check_sensor(model, beams, sensor)
    _check_inputs(config, grid, model, beams, logodds)
    return _integrate(config, grid, model, beams, logodds, True, sensor)


def empty_logodds(grid: Grid, prior: float = 0.5) -> Float[Array, "..."]:
    """A map at the prior, float32 of ``grid.shape``."""
    return jnp.full(grid.shape, logit(V.probability("prior", prior)), jnp.float32)


__all__ = ["logit", "expit", "as_f32", "UpdateConfig", "make_config", "BeamUpdates", "stack_models", "model_of_beam",
           "beam_updates", "gated_delta",
           "BeamGate", "batched_update", "batched_update_many", "apply_batched", "apply_sequential", "integrate_batched",
           "integrate_sequential", "empty_logodds", "add_then_clamp", "add_then_clamp_sequential",
           "check_update_inputs"]
