"""Every reader and writer of jaxfusion (host side: files in, NumPy out, and back).

* :mod:`~jaxfusion.io.log`: the jaxfusion log directory (Parquet tables and a JSON manifest):
  :class:`LogWriter` writes it, :func:`open_log` reads it.
* :mod:`~jaxfusion.io.rosbag`: ROS 1 ``.bag`` and ROS 2 ``.db3`` / ``.mcap`` to a log.
* :mod:`~jaxfusion.io.humminbird`: Humminbird ``.DAT`` / ``.SON`` / ``.IDX`` recordings.
* :mod:`~jaxfusion.io.nmea`: NMEA-0183 depth logs and canboat NMEA-2000 CSV.
* :mod:`~jaxfusion.io.maps`: maps in and out (``.map.npz``, costmap, map_server PGM + YAML,
  GeoTIFF).
* :mod:`~jaxfusion.io.geotiff`: terrain depth as GeoTIFF (and back) and as ``x y depth`` text.
* :mod:`~jaxfusion.io.geo`: latitude and longitude to local metres.
* :mod:`~jaxfusion.io.sources`: the files of a survey (files, folders, patterns).
* :mod:`~jaxfusion.io.tide`: tide tables (time, height above a datum).
* :mod:`~jaxfusion.io.atomic`: the one way jaxfusion writes a file (a temporary file, then a
  rename), so nothing is ever half-written.
"""

from jaxfusion.io.atomic import PendingFile, atomic_bytes, atomic_path, atomic_write
from jaxfusion.io.geotiff import read_geotiff, write_geotiff, write_xyz
from jaxfusion.io.log import Log, LogWriter, open_log
from jaxfusion.io.maps import (
    export_costmap,
    export_geotiff,
    export_map,
    export_occupancy_grid,
    load_map,
    load_occupancy_grid,
    save_map,
    save_terrain,
)
from jaxfusion.io.sources import SurveySources, survey_sources
from jaxfusion.io.tide import TideTable, read_tide_table

__all__ = ["PendingFile", "atomic_bytes", "atomic_path", "atomic_write", "Log", "LogWriter", "open_log",
           "export_costmap", "export_geotiff", "export_map", "export_occupancy_grid", "load_map", "load_occupancy_grid",
           "save_map", "save_terrain", "read_geotiff", "write_geotiff", "write_xyz", "SurveySources", "survey_sources",
           "TideTable", "read_tide_table"]
