"""The plausibility gate and the 4-neighbour filter of Forouher et al.

Forouher et al., "Sensor Fusion of Depth Camera and Ultrasound Data for Obstacle Detection and
Robot Navigation", section II and Figs. 1 and 4: an ultrasound echo marks its cells unless the
camera layer explains it (case A) or contradicts it (case B).  In case C the camera layer holds
no obstacle in the echo's marking or clearing area, whether the camera saw those cells free
(glass) or never saw them at all (out of its view, nearer than its minimum range, blinded): the
echo marks without any camera evidence for it.

* :func:`gate_cases`: per beam, case A (a camera obstacle in the echo's marking area), B (one
  in front of it, in the clearing area: the echo is implausible) or C (neither: the echo
  marks).
* :func:`fused_update` / :func:`fused_update_many`: the one-pass batched log-odds update of
  :func:`jaxfusion.core.update.batched_update` with that gate: clearing cells always count,
  marking cells only in case C.
* :func:`neighbour_filter`: the binary ultrasound layer, a cell occupied only with an
  occupied 4-connected neighbour.

Codes are :class:`jaxfusion.codes.GateCase` (``GATE_NONE``, ``GATE_A``, ``GATE_B``,
``GATE_C``).  Jit convention: all of these are pure, un-jitted kernels; the fusion step that
uses them is jitted at its entry points (:func:`jaxfusion.indoor.fusion.step_jit`,
:func:`jaxfusion.indoor.fusion.run`, :func:`jaxfusion.replay.replay`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxfusion.codes import GATE_A, GATE_B, GATE_C, GATE_NONE
from jaxfusion.core.beams import Beams
from jaxfusion.core.grid import Grid
from jaxfusion.core.models import SensorModel
from jaxfusion.core.update import BeamGate, UpdateConfig, batched_update_many


def gate_cases(marking, clearing, camera_occupied, marks) -> Int[Array, " B"]:
    """The plausibility gate of Forouher et al. (Fig. 4), per beam, from its cells.

    * A: a camera-occupied cell inside the marking area (both sensors saw the object);
    * B: otherwise, a camera-occupied cell inside the clearing area (the ultrasound echo should
      have come from the object in front of it, so it is implausible);
    * C: neither: the echo comes from something the camera missed; only then does the beam mark.

    Beams that do not mark (no echo, ignored) get ``GATE_NONE``.  Arrays are ``(B, ...)``.
    """
    return _decide_cases(_flags(marking, clearing, camera_occupied), marks)


def _flags(marking, clearing, camera_cells):
    """Per beam: a camera-occupied cell in its marking area, in its clearing area (``(B, 2)``)."""
    ax = tuple(range(1, marking.ndim))
    return jnp.stack([jnp.any(marking & camera_cells, axis=ax), jnp.any(clearing & camera_cells, axis=ax)], axis=-1)


def _decide_cases(flags, marks):
    case = jnp.where(flags[:, 0], GATE_A, jnp.where(flags[:, 1], GATE_B, GATE_C))
    return jnp.where(marks, case, GATE_NONE).astype(jnp.int32)


def _decide(flags, marks):
    """The gate as :func:`jaxfusion.core.update.batched_update` calls it: the case of each beam
    of a chunk, and the beams whose marking cells do not count (all but case C).  Without a
    camera layer every marking beam is case C and nothing is vetoed."""
    if flags is None:
        return jnp.where(marks, GATE_C, GATE_NONE).astype(jnp.int32), None
    case = _decide_cases(flags, marks)
    return case, case != GATE_C


_GATE = BeamGate(flags=_flags, decide=_decide)


def fused_update(config: UpdateConfig, grid: Grid, model: SensorModel, beams: Beams,
                 logodds: Float[Array, "H W"], camera_occupied: Bool[Array, "H W"] | None = None,
                 chunk: int = 128, sensor: Int[Array, " B"] | None = None
                 ) -> tuple[Float[Array, "H W"], Int[Array, " B"], Int[Array, " B"]]:
    """The gated batched update as one pass: rasterise, evaluate the model, gate, slice-scatter.

    Pure kernel (not jitted); the pass itself is :func:`jaxfusion.core.update.batched_update`.
    With ``camera_occupied`` the gate decides per beam whether its marking cells count (case C
    only); clearing cells always count.

    Args:
        config, grid, model, beams, logodds: as :func:`jaxfusion.integrate_batched`.
        camera_occupied: ``(H, W)`` bool, the camera layer's occupied cells, or None.
        chunk: beams per chunk of the one-pass update.

    Returns:
        ``(new_logodds, kind, gate)``: the clamped map, each beam's reading kind and its gate
        case (``GATE_C`` for every marking beam when there is no camera layer), both in the
        beams' original order.
    """
    one = lambda a: a[None]  # noqa: E731
    grids = Grid(origin=grid.origin[None], resolution=grid.resolution, shape=grid.shape)
    L, kind, gate = fused_update_many(config, grids, model, jax.tree_util.tree_map(one, beams), logodds[None],
                                      None if camera_occupied is None else camera_occupied[None], chunk=chunk,
                                      sensor=None if sensor is None else sensor[None])
    return L[0], kind[0], gate[0]


def fused_update_many(config: UpdateConfig, grids: Grid, model: SensorModel, beams: Beams,
                      logodds: Float[Array, "N H W"], camera_occupied: Bool[Array, "N H W"] | None = None,
                      chunk: int = 128, sensor: Int[Array, "N B"] | None = None
                      ) -> tuple[Float[Array, "N H W"], Int[Array, "N B"], Int[Array, "N B"]]:
    """:func:`fused_update` of ``N`` maps at once, one batch of ``B`` beams each
    (:func:`jaxfusion.core.update.batched_update_many` with the gate): every map gets the gate
    cases and reading kinds it would get alone, and the log-odds to float rounding.

    Args:
        grids: the maps' grids: one static shape and resolution, ``(N, 2)`` origins (m).
        beams: ``(N, B)`` beams, row ``n`` in map ``n``'s frame.
        logodds: ``(N, H, W)`` maps; camera_occupied: ``(N, H, W)`` camera layers or None.

    Returns:
        ``(new_logodds, kind, gate)`` with shapes ``(N, H, W)``, ``(N, B)``, ``(N, B)``.
    """
    return batched_update_many(config, grids, model, beams, logodds, camera_occupied, _GATE, chunk=chunk,
                               sensor=sensor)


def neighbour_filter(prob: Float[Array, "H W"], threshold) -> Bool[Array, "H W"]:
    """The 4-neighbour filter of Forouher et al.: a cell is occupied if its probability exceeds
    ``threshold`` and so does at least one of its 4-connected neighbours (binary output).
    Cells past the grid's edge count as not exceeding.

    Args:
        prob: ``(H, W)`` occupancy probabilities.
        threshold: scalar probability.

    Returns:
        ``(H, W)`` bool.
    """
    above = prob > threshold
    pad = jnp.pad(above, 1, constant_values=False)
    nb = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
    return above & nb


__all__ = ["gate_cases", "fused_update", "fused_update_many", "neighbour_filter"]
