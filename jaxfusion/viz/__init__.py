"""What a person looks at: PNG figures (:mod:`~jaxfusion.viz.png`) and rerun recordings of how
the map evolves (:mod:`~jaxfusion.viz.record`: :class:`MapRecorder` writes them,
:class:`SegmentedRecorder` in segments that survive a killed run, :func:`read_recording` reads
their series back, :func:`inspect_recording` summarises them)."""

from jaxfusion.viz.png import cone_polygon, render_map, save_png, write_map_png
from jaxfusion.viz.record import (
    MapRecorder,
    RecordingError,
    SegmentedRecorder,
    Series,
    cone_radius,
    default_blueprint,
    inspect_recording,
    read_recording,
)

__all__ = ["cone_polygon", "render_map", "save_png", "write_map_png", "MapRecorder", "SegmentedRecorder", "Series", "cone_radius",
           "default_blueprint", "RecordingError", "inspect_recording", "read_recording"]
