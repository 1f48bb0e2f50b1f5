"""The forward-model map of a logged run: ``jaxfusion replay --mapper forward``.

The inverse models update each cell on its own as readings arrive; the forward model of
:mod:`jaxfusion.indoor.forward` (after Thrun, "Learning Occupancy Grid Maps with Forward Sensor
Models") asks which map makes *all* readings of the run jointly most likely.  It is an offline
mapper: it needs every reading first.  :func:`log_readings` gathers them from a log source (the
same beams, in the map frame, that the replay fed the inverse pipeline, padding dropped), and
:func:`forward_map_of_log` fits the map on the replay's fixed grid, started from the replay's
ultrasound layer; with the camera in use, the camera layer's occupied cells are fixed evidence
(the fused mode of :func:`jaxfusion.indoor.forward.forward_map`).

Shapes stay stable across logs: the readings are padded with ignored beams (NaN range) up to a
multiple of :data:`READING_BUCKET`, and the fit pads its length classes and unknowns to a ladder of
sizes, so logs of similar length often reuse one compilation (not always: each class has its own count).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from jaxfusion.core.beams import Beams
from jaxfusion.core.grid import Grid

#: readings are padded to a multiple of this many (stable shapes, one compilation per size class)
READING_BUCKET = 1024
#: the mappers ``jaxfusion replay --mapper`` offers
MAPPERS = ("inverse", "forward")


def check_mapper(mapper, *, rolling: bool = False) -> None:
    """Check a ``mapper`` argument (one of :data:`MAPPERS`) against the map it would work on.

    Raises:
        ValueError: for an unknown mapper, or ``"forward"`` in the rolling window (the forward
            model fits every reading of the run at once, so it needs the run's fixed grid).
    """
    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    if mapper == "forward" and rolling:
        raise ValueError("mapper='forward' needs the fixed grid of the whole run; it cannot map in the rolling window")


def log_readings(src, max_beams: int | None = None) -> Beams:
    """Every ultrasound reading of a replay source as one flat :class:`Beams` batch (host NumPy),
    in the order the replay met them; the padding beams of each step (NaN range) are dropped,
    readings with a NaN field of their own are kept (the forward model ignores them, as the
    inverse one does).

    Args:
        src: a :class:`jaxfusion.replay.FileLogSource` or :class:`jaxfusion.replay.ObservationSource`.
        max_beams: beams per step of the chunks read (default the source's own).
    """
    from jaxfusion.replay.driver import _chunk_steps

    steps = getattr(src, "steps_per_chunk", None) or src.n_steps
    n_chunks = getattr(src, "n_chunks", None) or max(1, -(-src.n_steps // steps))
    mb = int(max_beams or src.max_beams)
    parts = []
    for i in range(n_chunks):
        cs = _chunk_steps(src, i, steps, mb, 1)
        b = jax.tree_util.tree_map(np.asarray, cs.obs.beams)
        # the first ``readings[t]`` beams of step t are its readings, the rest is padding
        keep = np.arange(mb)[None, :] < np.asarray(cs.readings)[:, None]
        parts.append(jax.tree_util.tree_map(lambda a, keep=keep: a[keep], b))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs).astype(np.float32), *parts)


def pad_readings(beams: Beams, bucket: int = READING_BUCKET) -> Beams:
    """``beams`` padded to a multiple of ``bucket`` with ignored beams (NaN range, zero fov).

    Raises:
        ValueError: for a ``bucket`` below 1.
    """
    if isinstance(bucket, bool) or int(bucket) != bucket or bucket < 1:
        raise ValueError(f"bucket must be an int >= 1, got {bucket!r}")
    n = int(np.asarray(beams.x).shape[0])
    total = max(bucket, int(math.ceil(n / bucket)) * bucket)

    def pad(a, fill):
        a = np.asarray(a, np.float32)
        return np.concatenate([a, np.full(total - n, fill, np.float32)])

    out = {f.name: pad(getattr(beams, f.name), 0.0) for f in dataclasses.fields(beams)}
    out["range"] = pad(beams.range, np.nan)
    # a padding beam still needs a positive interval, or the model's max range would be 0
    out["max_range"] = pad(beams.max_range, float(np.nanmax(np.asarray(beams.max_range))) if n else 1.0)
    out["min_range"] = pad(beams.min_range, float(np.nanmin(np.asarray(beams.min_range))) if n else 0.0)
    return Beams(**out)


@dataclasses.dataclass(frozen=True)
class ForwardReplay:
    """What :func:`forward_map_of_log` gives: the map and how its fit went.

    Attributes:
        occupied, known: ``(H, W)`` bool, the forward map's occupied and observed cells
            (the camera's fixed cells included in fused mode).
        prob: ``(H, W)`` float32 occupancy probability.
        readings: the readings fitted (padding excluded).
        fused: camera-occupied cells were fixed evidence (False without a camera, or where it saw no obstacle).
        fallback: what the cells the readings leave to the prior took (``"band"``, ``"inverse"``
            or ``"prior"``; :func:`jaxfusion.indoor.forward.resolve_fallback`).
        fallback_reach: the band's reach (m) under ``"band"``, else None.
        result: per round, the optimistix result code (0 = successful).
        steps: per round, L-BFGS steps.
        log_likelihood: sum log-likelihood of the readings at the start and after each round.
        log_posterior: per round, ``(before, after)`` of what the fit maximises (likelihood
            minus the prior's penalty; see :class:`jaxfusion.indoor.forward.ForwardFit`).
        seconds: wall time of the solve (s; includes compilation on a new shape).
    """

    occupied: np.ndarray
    known: np.ndarray
    prob: np.ndarray
    readings: int
    fused: bool
    fallback: str
    fallback_reach: float | None
    result: tuple
    steps: tuple
    log_likelihood: tuple
    log_posterior: tuple
    seconds: float

    @property
    def converged(self) -> bool:
        """Every round ended with optimistix's ``successful`` (0)."""
        return all(r == 0 for r in self.result)

    def summary(self) -> dict:
        """The JSON-ready record ``replay_summary.json`` keeps under ``forward``."""
        return {"readings": self.readings, "fused": self.fused, "fallback": self.fallback,
                "fallback_reach": self.fallback_reach, "result": list(self.result),
                "converged": self.converged, "steps": list(self.steps),
                "log_likelihood": [float(v) for v in self.log_likelihood],
                "log_posterior": [[float(a), float(b)] for a, b in self.log_posterior],
                "seconds": round(self.seconds, 3),
                "occupied_cells": int(self.occupied.sum()), "known_cells": int(self.known.sum())}


def forward_map_of_log(src, grid: Grid, us_prob, *, camera_occupied=None, model=None, fallback_occupied=None,
                       fallback: str = "auto", inverse_model=None, bucket: int = READING_BUCKET,
                       **fit_kw) -> ForwardReplay:
    """The forward-model map of every reading of ``src`` on ``grid``.

    Args:
        src: the replay's source (see :func:`log_readings`).
        grid: the fixed 2D grid the replay mapped on.
        us_prob: ``(H, W)`` the replay's ultrasound occupancy probability (the start).
        camera_occupied: ``(H, W)`` bool camera-occupied cells held fixed, or None.
        model: a :class:`jaxfusion.indoor.forward.ForwardModel` (default: its defaults with the
            readings' largest max range).
        fallback_occupied: ``(H, W)`` bool, the replay's own (inverse-model) map, whose state the
            cells the readings leave to the prior take under ``fallback``; None: none does.
        fallback: :data:`jaxfusion.indoor.forward.FALLBACKS`; ``"auto"`` (default) the band where
            the camera holds cells and every such cell otherwise
            (:func:`jaxfusion.indoor.forward.fallback_for`, the reasons in
            :mod:`jaxfusion.indoor.defaults`).
        inverse_model: the replay's ultrasound inverse model, whose range band
            (``SensorModel.max_band``) the ``"band"`` fallback reaches; needed only then.
        bucket: readings are padded to a multiple of this (see the module docs).
        fit_kw: passed to :func:`jaxfusion.indoor.forward.fit_forward_map`.

    Raises:
        jaxfusion.io.log.LogError: (a ValueError) when the log has no ultrasound reading.
        ValueError: for maps not of the grid's shape.
    """
    from jaxfusion.indoor.forward import forward_map

    beams = log_readings(src)
    n = int(beams.x.shape[0])
    if n == 0:
        from jaxfusion.io.log import LogError  # the log's own content: bad input, not a failed fit

        raise LogError(f"{getattr(src, 'path', src.name)}: the log has no ultrasound reading to fit a "
                       "forward-model map to")
    shape = tuple(grid.shape)
    if np.shape(us_prob) != shape:
        raise ValueError(f"us_prob must have the grid's shape {shape}, got {np.shape(us_prob)}")
    if camera_occupied is not None and np.shape(camera_occupied) != shape:
        raise ValueError(f"camera_occupied must have the grid's shape {shape}, got {np.shape(camera_occupied)}")
    from jaxfusion.indoor.forward import resolve_fallback

    fb, fb_occ, reach = resolve_fallback(fallback, camera_occupied, fallback_occupied, inverse_model,
                                         float(np.nanmax(np.asarray(beams.max_range))), float(grid.resolution))
    fit = forward_map(grid, pad_readings(beams, bucket), us_prob, camera_occupied=camera_occupied, model=model,
                      fallback_occupied=fb_occ, fallback_reach=reach, **fit_kw)
    return ForwardReplay(occupied=np.asarray(fit.occupied), known=np.asarray(fit.known),
                         prob=np.asarray(fit.prob, np.float32), readings=n,
                         fused=camera_occupied is not None and bool(np.any(camera_occupied)), fallback=fb,
                         fallback_reach=reach,
                         result=tuple(fit.result), steps=tuple(fit.steps),
                         log_likelihood=tuple(fit.log_likelihood), log_posterior=tuple(fit.log_posterior),
                         seconds=float(fit.seconds))


__all__ = ["READING_BUCKET", "MAPPERS", "check_mapper", "log_readings", "pad_readings", "ForwardReplay", "forward_map_of_log"]
