"""What a person looks at: PNG figures (:mod:`~jaxfusion.viz.png`) and rerun recordings of how
the map evolves (:mod:`~jaxfusion.viz.record`: :class:`MapRecorder` writes them,
:class:`SegmentedRecorder` in segments that survive a killed run, :func:`read_recording` reads
their series back, :func:`inspect_recording` summarises them)."""

from jaxfusion._lazy import attach

# imported on first use (jaxfusion._lazy): ``jaxfusion inspect`` reads a recording without JAX
__getattr__, __dir__, __all__ = attach(__name__, {
    "jaxfusion.viz.png": ("cone_polygon", "render_map", "save_png", "write_map_png"),
    "jaxfusion.viz.record": ("MapRecorder", "SegmentedRecorder", "Series", "cone_radius", "default_blueprint",
                             "RecordingError", "inspect_recording", "read_recording"),
}, ("png", "record"))
