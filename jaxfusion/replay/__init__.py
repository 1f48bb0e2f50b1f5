"""Replay of logged runs: readings binned into fixed time steps, many logs and parameter
settings mapped at once, in chunks that can resume.

* :mod:`~jaxfusion.replay.timeline`: a log's readings and frames into fixed ``dt`` steps.
* :mod:`~jaxfusion.replay.driver`: observation sources (a log directory, a simulated log),
  :func:`replay` and :func:`sweep_params`; :func:`run_chunked`, one log in chunks.
* :mod:`~jaxfusion.replay.jobs`: what ``jaxfusion replay`` and ``jaxfusion sweep`` do: logs
  mapped into an output folder (:func:`replay_logs_to_folder`), a sweep table
  (:func:`sweep_table`).
* :mod:`~jaxfusion.replay.distributed`: the same folder of maps from a ``jax.distributed`` job of
  several processes or hosts (:func:`replay_logs_distributed`).
* :mod:`~jaxfusion.replay.forward`: the forward-model map of a whole run
  (``jaxfusion replay --mapper forward``, :func:`forward_map_of_log`).
"""

from jaxfusion.replay.distributed import replay_logs_distributed
from jaxfusion.replay.driver import (
    METRIC_NAMES,
    ChunkSteps,
    FileLogSource,
    ObservationSource,
    ReplayResult,
    default_workers,
    grid_around,
    metrics_by_name,
    replay,
    run_chunked,
    simlog_source,
    sweep_params,
)
from jaxfusion.replay.forward import MAPPERS, ForwardReplay, forward_map_of_log, log_readings
from jaxfusion.replay.jobs import (
    FolderReplay,
    LogReplay,
    SweepTable,
    replay_logs_to_folder,
    replay_to_folder,
    sweep_table,
)
from jaxfusion.replay.timeline import TimelineInfo, build_timeline, observations_from_simlog

__all__ = ["METRIC_NAMES", "ChunkSteps", "FileLogSource", "ObservationSource", "ReplayResult", "default_workers", "grid_around",
           "metrics_by_name", "replay", "run_chunked", "simlog_source", "sweep_params", "FolderReplay", "LogReplay",
           "SweepTable", "replay_logs_to_folder", "replay_logs_distributed", "replay_to_folder", "sweep_table",
           "TimelineInfo", "build_timeline", "observations_from_simlog", "MAPPERS", "ForwardReplay",
           "forward_map_of_log", "log_readings"]
