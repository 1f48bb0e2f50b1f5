"""The 3D log-odds update of a survey's pings with Lee et al.'s pencil-beam model ("Development
of Advanced Sonar Sensor Model for Underwater Terrain Mapping based on Occupancy Grids").

For each ping: rasterise its cone into the static 3D window (:mod:`jaxfusion.core.raster3d`),
evaluate :class:`jaxfusion.LeeSonarModel` on ``(r, a2)`` with the ping's confidence
(:func:`jaxfusion.underwater.scan.ping_confidence`), add ``logit(p) - logit(prior)``, clamp
(:func:`jaxfusion.core.update.add_then_clamp`).  Each cell changes at most once per ping.

* :func:`make_sonar_config` builds the static settings (:class:`Sonar3DConfig`).
* :func:`integrate_batched_3d`: one batch, its increments summed, then clamped (order-free).
* :func:`integrate_survey_3d`: a survey's pings as consecutive batches, clamping after each
  batch, in one call.
* :func:`integrate_sequential_3d`: ping by ping, clamping after each.

The pure kernels under them (:func:`beam_updates_3d`, :func:`accumulate_3d`,
:func:`apply_sequential_3d`) are not jitted; the three ``integrate_*`` functions are the jitted
entry points, and check their inputs first.  Frames: ``x`` east, ``y`` north, ``z`` up (m).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxfusion import _validate as V
from jaxfusion.codes import CLEARING, MARKING
from jaxfusion.core.beams import Beams, ReadingCounts, count_kinds, sanitise_beams
from jaxfusion.core.grid import Grid
from jaxfusion.core.models import LeeSonarModel, SensorModel, check_model
from jaxfusion.core.raster2d import beam_limits
from jaxfusion.core.raster3d import (
    ALL_TILTS,
    RUN_BLOCK,
    RUN_MULTIPLE,
    ConeWindow3D,
    add_runs_3d,
    cells_3d,
    cone_window_3d,
    crop_runs_3d,
    prepare_3d,
    rasterise_3d,
    run_buffer_size_3d,
    run_columns_3d,
    run_heads_3d,
)
from jaxfusion.core.update import add_then_clamp, add_then_clamp_sequential, as_f32, check_update_inputs, logit
from jaxfusion.underwater.scan import beam_axis


class Sonar3DConfig(eqx.Module):
    """Settings of a 3D update.

    Attributes:
        window: the static per-beam window (:func:`jaxfusion.core.raster3d.cone_window_3d`).
        prior: prior occupancy probability; clamp_min, clamp_max: log-odds bounds (float32
            array leaves, as in :class:`jaxfusion.core.update.UpdateConfig`: another prior or
            clamp runs the same compiled program).
        chunk: beams rasterised together inside the scan over a batch (memory vs overhead).
        group: kept for compatibility (a positive multiple of ``chunk``); the update computes
            per-run values per chunk and block.
        block: runs of each beam's own cone a loop step evaluates
            (:data:`jaxfusion.core.raster3d.RUN_BLOCK`); each chunk of beams walks as many
            blocks as its largest beam needs.
    """

    window: ConeWindow3D
    prior: Float[Array, ""] = eqx.field(default=0.5, converter=as_f32)
    clamp_min: Float[Array, ""] = eqx.field(default=-2.0, converter=as_f32)
    clamp_max: Float[Array, ""] = eqx.field(default=3.5, converter=as_f32)
    chunk: int = eqx.field(static=True, default=128)
    group: int = eqx.field(static=True, default=256)
    block: int = eqx.field(static=True, default=RUN_BLOCK)


def make_sonar_config(resolution: float, max_range: float, fov: float, fov_v: float,
                      model: SensorModel, *, prior: float = 0.5, clamp_min: float = -2.0,
                      clamp_max: float = 3.5, max_tilt: float | None = None, chunk: int = 128,
                      group: int = 256, block: int = RUN_BLOCK) -> Sonar3DConfig:
    """Build a :class:`Sonar3DConfig` for beams up to ``max_range`` (m) and openings ``fov``
    (across) x ``fov_v`` (vertical) (rad), with ``model``'s marking band.

    Args:
        max_tilt: largest angle (rad) of a beam axis from its dominant grid axis (see
            :func:`jaxfusion.core.raster3d.cone_window_3d`); ``None`` = any orientation.
        chunk: beams per step of the scan over a batch.
        block: runs (columns of ``n_v`` cells) of a beam's own cone evaluated per loop step;
            one loop body serves every reach, so the compile time does not grow with it.

    Raises:
        ValueError: naming the argument, for a prior outside (0, 1), ``clamp_min >= clamp_max``,
            a prior whose log-odds lie outside the clamp, a non-positive ``chunk`` / ``group``
            or one that does not divide the other, a non-positive ``block``, or bad window
            settings.
    """
    p, lo, hi = V.prior_in_clamp(prior, clamp_min, clamp_max)
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    if int(group) != group or group < chunk or group % chunk:
        raise ValueError(f"group must be a positive multiple of chunk ({chunk}), got {group!r}")
    if isinstance(block, bool) or int(block) != block or block < 1:
        raise ValueError(f"block must be a positive int, got {block!r}")
    check_model(model)
    res = V.positive("resolution", resolution)
    band = model.max_band(V.positive("max_range", max_range), res)
    win = cone_window_3d(res, max_range, fov, fov_v, band, max_tilt, run_multiple=RUN_MULTIPLE)
    return Sonar3DConfig(window=win, prior=p, clamp_min=lo, clamp_max=hi, chunk=int(chunk), group=int(group),
                         block=int(block))


class BeamUpdates3D(eqx.Module):
    """Per-cell log-odds increments of ``B`` beams (window ``U x Wn x V``).

    Attributes:
        start: ``(B, U, Wn)`` int32 run-buffer offsets.
        flat: ``(B, U, Wn, V)`` int32 flat cell index (``D * H * W`` where not touched).
        delta: ``(B, U, Wn, V)`` float32 log-odds increment (0 where not touched).
        marking, clearing: ``(B, U, Wn, V)`` bool classes.
        kind: ``(B,)`` int32 reading kind (``IGNORED`` also for non-finite poses).
    """

    start: Int[Array, "B U Wn"]
    flat: Int[Array, "B U Wn V"]
    delta: Float[Array, "B U Wn V"]
    marking: Bool[Array, "B U Wn V"]
    clearing: Bool[Array, "B U Wn V"]
    kind: Int[Array, " B"]


def _sanitise(beams: Beams, model: SensorModel, res: float):
    """Reading kinds, ranges and bands; beams with a non-finite pose or angle become ``IGNORED``
    with a harmless pose (:func:`jaxfusion.core.beams.sanitise_beams`)."""
    kind, R, b = sanitise_beams(beams, vertical=True)
    band = model.band(R, res)
    return kind, R, band, [b.x, b.y, b.z, b.yaw, b.pitch, b.fov, b.fov_v, b.confidence, b.max_range]


def beam_updates_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams) -> BeamUpdates3D:
    """Rasterise ``beams`` and evaluate ``model`` on all their cells (pure kernel, not jitted;
    materialises ``B`` windows: use :func:`integrate_batched_3d` for large batches)."""
    res = grid.resolution
    kind, R, band, (x, y, z, yaw, pitch, fov, fov_v, conf, rmax) = _sanitise(beams, model, res)
    l0 = logit(config.prior)

    def one(x, y, z, yaw, pitch, fh, fv, R, band, kind, rmax, conf):
        ras = rasterise_3d(config.window, grid, x, y, z, yaw, pitch, fh / 2, fv / 2, R, band, kind, rmax)
        marking = ras.cone == MARKING
        p = model.prob(ras.r, ras.a2, ras.theta, R, conf, marking, res)
        delta = jnp.where(ras.klass > 0, jnp.log(p / (1.0 - p)) - l0, 0.0)
        return ras.start, ras.flat, delta, ras.klass == MARKING, ras.klass == CLEARING

    start, flat, delta, marking, clearing = jax.vmap(one)(x, y, z, yaw, pitch, fov, fov_v, R, band, kind,
                                                          rmax, conf)
    return BeamUpdates3D(start=start, flat=flat, delta=delta, marking=marking, clearing=clearing, kind=kind)


def accumulate_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams
                  ) -> tuple[Float[Array, "D H W"], Int[Array, " B"]]:
    """Sum of all beams' log-odds increments on the grid, and the reading kinds (pure kernel;
    :func:`_accumulate_runs` folded back onto the grid)."""
    buf, used, kind = _accumulate_runs(config, grid, model, beams)
    return crop_runs_3d(grid, config.window, buf, used), kind


def _add_clamp_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams, logodds):
    """``add_then_clamp(logodds, accumulate_3d(...))`` with the clamp fused into the fold of the
    run buffer; the new map and the reading kinds."""
    buf, used, kind = _accumulate_runs(config, grid, model, beams)
    out = crop_runs_3d(grid, config.window, buf, used,
                       into=lambda a: add_then_clamp(logodds, a, config.clamp_min, config.clamp_max))
    return out, kind


def _accumulate_runs(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams):
    """The run buffer of all beams' log-odds increments, which of its layouts (run axes x, y, z)
    any beam's runs lie in (:func:`jaxfusion.core.raster3d.crop_runs_3d`), and the reading kinds.

    Each beam is prepared once (:func:`jaxfusion.core.raster3d.prepare_3d`: its frame and, per
    slice of the window, the columns its own cone can touch); beams are sorted by how many runs
    (columns of ``n_v`` cells) their cone needs and cut into chunks of ``config.chunk``, and
    each chunk walks its beams' runs in blocks of ``config.block``
    (:func:`jaxfusion.core.raster3d.run_columns_3d`), as many blocks as its largest beam needs (a
    run-time trip count): one loop body for every reach, slice-scattered into one run buffer.
    A short echo is not evaluated over the whole window, nor a narrow section over the
    widest one.  The sum does not depend on the order, so sorting changes nothing but speed.
    """
    res = grid.resolution
    win = config.window
    G = config.block
    kind, R, band, (x, y, z, yaw, pitch, fov, fov_v, conf, rmax) = _sanitise(beams, model, res)
    n = kind.shape[0]
    marks, clears, clear_limit = beam_limits(kind, R, rmax, band)
    reach = jnp.where(marks, R + band, jnp.where(clears, clear_limit, 0.0))
    hh, hv = fov / 2, fov_v / 2
    bp_all = jax.vmap(lambda *a: prepare_3d(win, grid, *a))(x, y, z, yaw, pitch, hh, hv, reach)
    need = jnp.sum(bp_all.run_n, axis=-1)
    # at least two chunks: a loop that runs once is inlined by XLA, which then fuses the
    # chunk's gathers into the per-cell loop
    C = max(1, min(config.chunk, -(-n // 2)))
    n_chunks = -(-n // C)
    pad = n_chunks * C - n
    # the chunks' padding repeats the largest beam with ``real`` False, which zeroes its
    # increments (and needs no block more than its own chunk walks)
    order = jnp.argsort(need, stable=True)
    take = jnp.concatenate([order, jnp.broadcast_to(order[-1:], (pad,))]) if pad else order

    def chunked(a):
        return a.reshape((n_chunks, C) + a.shape[1:])

    blocks = (jnp.max(chunked(need[take]), axis=1) + (G - 1)) // G
    xs = (chunked(take), chunked(jnp.arange(n + pad) < n), blocks)
    l0 = logit(config.prior)
    resf = jnp.float32(res)

    def body(ci, buf):
        idx, real, nb = jax.tree_util.tree_map(lambda a: jax.lax.dynamic_index_in_dim(a, ci, keepdims=False), xs)
        per = jax.tree_util.tree_map(lambda a: a[idx], (bp_all, hh, hv, R, band, kind, rmax, conf))
        # (the boundary keeps the chunk's inputs materialised: fused into the per-cell loop,
        # their gathers are recomputed there)
        per, real, nb = jax.lax.optimization_barrier((per, real, nb))
        bp, *cell_args = per

        def cells(col, hh, hv, R, band, kind, rmax, conf):
            r, a2, theta, cone = cells_3d(win, resf, col, hh, hv, R, band, kind, rmax)
            p = model.prob(r, a2, theta, R, conf, cone == MARKING, res)
            return jnp.where(cone > 0, jnp.log(p / (1.0 - p)) - l0, 0.0)

        def heads(b):
            return jax.vmap(lambda p: run_heads_3d(win, p, G, b * G))(bp)

        # each block's run heads (their first cells' integers) are computed one step ahead and
        # carried, so the cells' geometry and the runs' addresses read the same values: XLA
        # recomputes them in each fusion otherwise, and a float rounding apart there wrote a
        # run one cell off (raster3d._columns_at)
        def add_block(b, carry):
            buf, hd = carry
            col = jax.vmap(lambda p, h: run_columns_3d(win, grid, p, G, heads=h))(bp, hd)
            delta = jax.vmap(cells)(col, *cell_args)
            delta = jnp.where(real[:, None, None], delta, 0.0)
            return add_runs_3d(buf, win, col.start, delta), heads(b + 1)

        return jax.lax.fori_loop(0, nb, add_block, (buf, heads(0)))[0]

    buf = jnp.zeros((run_buffer_size_3d(grid, win),), jnp.float32)
    buf = jax.lax.fori_loop(0, n_chunks, body, buf)
    axis = bp_all.perm[:, 1]
    used = jnp.stack([jnp.any((axis == i) & (need > 0)) for i in range(3)])
    return buf, used, kind


def apply_sequential_3d(config: Sonar3DConfig, logodds: Float[Array, "D H W"], upd: BeamUpdates3D
                        ) -> Float[Array, "D H W"]:
    """Apply beams one at a time (``lax.scan``): add each beam's increments, clamp the cells it
    touched (each at most once), as a ROS layer would
    (:func:`jaxfusion.core.update.add_then_clamp_sequential`)."""
    return add_then_clamp_sequential(logodds, upd.flat, upd.delta, config.clamp_min, config.clamp_max)


def _check_inputs(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams, logodds):
    win = config.window
    if not check_update_inputs(grid, model, beams, logodds, ndim=3, resolution=win.resolution, reach=win.reach,
                               half_angles={"fov": win.max_half_h, "fov_v": win.max_half_v}):
        return
    if win.max_tilt < ALL_TILTS - 1e-9:
        ax = np.abs(beam_axis(np.asarray(beams.yaw), np.asarray(beams.pitch)))
        tilt = np.arccos(np.clip(ax.max(-1), 0.0, 1.0))
        # 1e-4 rad of slack for float32 poses; the window is sized with 1 % of margin
        if np.any(tilt > win.max_tilt + 1e-4):
            raise ValueError(f"beams tilted {np.degrees(tilt.max()):.2f} deg from their dominant axis exceed the "
                             f"window's max_tilt {np.degrees(win.max_tilt):.2f} deg")


def _check_batch(batch) -> int:
    """``batch`` as an int, or a ``ValueError`` naming it unless it is a positive int."""
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    return int(batch)


@eqx.filter_jit
def _integrate(config, grid, model, beams, logodds, sequential: bool):
    if sequential:
        upd = beam_updates_3d(config, grid, model, beams)
        return apply_sequential_3d(config, logodds, upd), count_kinds(upd.kind)
    out, kind = _add_clamp_3d(config, grid, model, beams, logodds)
    return out, count_kinds(kind)


def integrate_batched_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams,
                         logodds: Float[Array, "D H W"]) -> tuple[Float[Array, "D H W"], ReadingCounts]:
    """Integrate ``B`` pings at once: sum their log-odds increments, then clamp.

    Args:
        config: window and clamping settings (:func:`make_sonar_config`).
        grid: the 3D grid the map lives on.
        model: the inverse sensor model (:class:`jaxfusion.LeeSonarModel` for Lee et al.).
        beams: ``B`` readings with 3D poses (:func:`jaxfusion.make_beams` with ``z``, ``pitch``,
            ``fov_v``); ``confidence`` carries ``p_confidence``.
        logodds: ``(D, H, W)`` float32 map.

    Returns:
        ``(new_logodds, counts)``; NaN / out-of-range readings and beams with a non-finite pose
        are counted as ignored and never touch the map.

    Raises:
        ValueError: for a map of the wrong shape or dtype, a grid whose resolution differs from
            the config's, or beams that reach, open or tilt past the config's window.
    """
    _check_inputs(config, grid, model, beams, logodds)
    return _integrate(config, grid, model, beams, logodds, False)


@eqx.filter_jit
def _integrate_survey(config, grid, model, beams, logodds, batch: int):
    n = beams.n
    k = -(-n // batch)
    pad = k * batch - n

    def split(v, fill):
        v = jnp.concatenate([v, jnp.full((pad,), fill, v.dtype)]) if pad else v
        return v.reshape(k, batch)

    # padding readings are NaN with a zero opening: IGNORED, they touch no cell
    fills = {"range": jnp.nan}
    stacked = Beams(**{f: split(getattr(beams, f), fills.get(f, 0.0)) for f in beams.__dataclass_fields__})

    def body(L, b):
        out, kind = _add_clamp_3d(config, grid, model, b, L)
        return out, count_kinds(kind)

    out, counts = jax.lax.scan(body, logodds, stacked)
    total = jax.tree_util.tree_map(lambda c: jnp.sum(c, axis=0), counts)
    return out, ReadingCounts(total.hit, total.no_echo, total.too_close, total.ignored - pad)


def integrate_survey_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams,
                        logodds: Float[Array, "D H W"], *, batch: int = 2048
                        ) -> tuple[Float[Array, "D H W"], ReadingCounts]:
    """Integrate a survey's ``B`` pings as consecutive batches of ``batch``, clamping after each
    batch, in one call (a ``lax.scan`` over the batches).

    The result equals calling :func:`integrate_batched_3d` on ``beams[0:batch]``,
    ``beams[batch:2 * batch]``, ... in turn (each batch's increments summed, then clamped), but
    the scratch memory of the update (a run buffer of three grid layouts, several times the
    map) is allocated once per call instead of once per batch, which the allocator would map
    and the kernel zero-fill afresh on every call.  Use it for a survey's pings when no host
    work is needed between batches.

    Args:
        config, grid, model, logodds: as :func:`integrate_batched_3d`.
        beams: ``B`` readings in time order; the last batch may be shorter.
        batch: pings summed before each clamp (a positive int).

    Returns:
        ``(new_logodds, counts)`` as :func:`integrate_batched_3d`, counts over all ``B``.

    Raises:
        ValueError: as :func:`integrate_batched_3d`, and for a ``batch`` that is not a positive
            int.
    """
    batch = _check_batch(batch)
    _check_inputs(config, grid, model, beams, logodds)
    if not beams.n:
        return jnp.clip(jnp.asarray(logodds), config.clamp_min, config.clamp_max), ReadingCounts.zeros()
    return _integrate_survey(config, grid, model, beams, logodds, min(batch, beams.n))


def integrate_sequential_3d(config: Sonar3DConfig, grid: Grid, model: SensorModel, beams: Beams,
                            logodds: Float[Array, "D H W"]) -> tuple[Float[Array, "D H W"], ReadingCounts]:
    """Integrate pings one by one (``lax.scan``), clamping after each.  Same arguments,
    returns and errors as :func:`integrate_batched_3d`."""
    _check_inputs(config, grid, model, beams, logodds)
    return _integrate(config, grid, model, beams, logodds, True)


def default_lee_model(eps: float = 0.15) -> LeeSonarModel:
    """Lee et al.'s model with a band of ``eps`` (m)."""
    return LeeSonarModel(eps=eps)


__all__ = ["Sonar3DConfig", "make_sonar_config", "BeamUpdates3D", "beam_updates_3d", "accumulate_3d",
           "apply_sequential_3d", "integrate_batched_3d", "integrate_survey_3d", "integrate_sequential_3d",
           "default_lee_model"]
