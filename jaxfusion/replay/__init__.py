"""Replay of logged runs: readings binned into fixed time steps, many logs and parameter
settings mapped at once, in chunks that can resume.

* :mod:`~jaxfusion.replay.timeline`: a log's readings and frames into fixed ``dt`` steps.
* :mod:`~jaxfusion.replay.driver`: observation sources (a log directory, a simulated log),
  :func:`replay` and :func:`sweep_params`; :func:`run_chunked`, one log in chunks.
"""

from jaxfusion.replay.driver import (METRIC_NAMES, FileLogSource, ObservationSource, ReplayResult, replay,
                                     run_chunked, simlog_source, sweep_params)
from jaxfusion.replay.timeline import TimelineInfo, build_timeline, observations_from_simlog

__all__ = ["METRIC_NAMES", "FileLogSource", "ObservationSource", "ReplayResult", "replay", "run_chunked",
           "simlog_source", "sweep_params", "TimelineInfo", "build_timeline", "observations_from_simlog"]
