"""Terrain depth for GIS: GeoTIFF and ``x y depth`` text, written and read back.

* :func:`write_geotiff` / :func:`read_geotiff`: a float32 GeoTIFF (tifffile) with
  ``ModelPixelScale``, ``ModelTiepoint`` and a ``GeoKeyDirectory`` naming the projected CRS by
  EPSG code, plus ``.tfw`` and ``.prj`` sidecars.
* :func:`write_xyz`: ``easting northing depth`` text in the projected coordinates, one observed
  cell a line.

Both writers take a depth raster in the map's own layout (``(H, W)``, rows along y from the
origin, NaN where unobserved) with the projected coordinates of its corner:
:func:`write_depth_geotiff` / :func:`write_depth_xyz` take them as arrays (what a terrain map
``.npz`` holds, see :func:`jaxfusion.io.maps.export_geotiff`), :func:`write_geotiff` /
:func:`write_xyz` from a :class:`jaxfusion.underwater.pipeline.TerrainResult`.  Every file is
written atomically (:mod:`jaxfusion.io.atomic`).
"""

from __future__ import annotations

import pathlib

import numpy as np

from jaxfusion.io.atomic import atomic_write

#: Nodata value of exported rasters.
NODATA = -9999.0


def _corner(result) -> np.ndarray:
    """Projected ``(x, y)`` (m) of the corner of cell 0 of a terrain result: its ``offset``
    plus its grid's local origin."""
    return np.asarray(result.offset, np.float64) + np.asarray(result.grid.origin, np.float64)[:2]


def _north_up(depth, origin_xy, resolution):
    """North-up float32 raster (rows from north to south, nodata for NaN), its west and north
    edges (m)."""
    depth = np.asarray(depth)
    H = depth.shape[0]
    img = np.where(np.isfinite(depth), depth, NODATA).astype(np.float32)[::-1]
    west = origin_xy[0]
    north = origin_xy[1] + H * resolution
    return img, west, north


def write_depth_geotiff(path, depth, *, origin_xy, resolution: float, epsg: int, crs_wkt: str = "") -> pathlib.Path:
    """Write a depth raster (m, positive down; nodata -9999) as a GeoTIFF with GeoKeys.

    Args:
        depth: ``(H, W)`` depth, rows along y from ``origin_xy`` (the map's layout), NaN where
            unobserved; it is stored north up.
        origin_xy: projected ``(x, y)`` (m) of the corner of cell ``(0, 0)``.
        resolution: cell size (m).
        epsg: EPSG code of the projected CRS; crs_wkt: its WKT for the ``.prj`` (none if empty).

    Tags: ``ModelPixelScaleTag`` (33550), ``ModelTiepointTag`` (33922), ``GeoKeyDirectoryTag``
    (34735: GTModelType projected, RasterType PixelIsArea, ProjectedCSType = the EPSG code,
    linear unit metre) and ``GDAL_NODATA`` (42113); beside it a ``.tfw`` world file and a
    ``.prj`` holding the CRS's WKT.  Returns the path.

    Raises:
        ValueError: for an ``epsg`` of 0 (no projected CRS).
    """
    import tifffile

    if not epsg:
        raise ValueError(f"epsg must name the projected CRS (an EPSG code) to write a GeoTIFF, got {epsg!r}")
    p = pathlib.Path(path)
    res = resolution
    img, west, north = _north_up(depth, origin_xy, res)
    geokeys = [1, 1, 0, 4,
               1024, 0, 1, 1,            # GTModelTypeGeoKey = projected
               1025, 0, 1, 1,            # GTRasterTypeGeoKey = PixelIsArea
               3072, 0, 1, int(epsg),    # ProjectedCSTypeGeoKey
               3076, 0, 1, 9001]         # ProjLinearUnitsGeoKey = metre
    extratags = [(33550, "d", 3, (res, res, 0.0), True),
                 (33922, "d", 6, (0.0, 0.0, 0.0, west, north, 0.0), True),
                 (34735, "H", len(geokeys), tuple(geokeys), True),
                 (42113, "s", 0, f"{NODATA:g}", True)]

    def w(tmp):
        tifffile.imwrite(tmp, img, photometric="minisblack", extratags=extratags)

    atomic_write(p, w)
    tfw = f"{res:.6f}\n0.0\n0.0\n{-res:.6f}\n{west + res / 2:.4f}\n{north - res / 2:.4f}\n"
    atomic_write(p.with_suffix(".tfw"), lambda tmp: pathlib.Path(tmp).write_text(tfw))
    if crs_wkt:
        atomic_write(p.with_suffix(".prj"), lambda tmp: pathlib.Path(tmp).write_text(crs_wkt))
    return p


def write_geotiff(path, result) -> pathlib.Path:
    """Write a terrain result's depth as a GeoTIFF (:func:`write_depth_geotiff`).

    Args:
        result: a :class:`jaxfusion.underwater.pipeline.TerrainResult` (its ``depth``,
            ``grid``, ``offset``, ``epsg`` and ``crs_wkt``).

    Raises:
        ValueError: when the result carries no EPSG code.
    """
    if not result.epsg:
        raise ValueError("result.epsg must name the projected CRS (an EPSG code) to write a GeoTIFF")
    return write_depth_geotiff(path, result.depth, origin_xy=_corner(result), resolution=result.grid.resolution,
                               epsg=result.epsg, crs_wkt=result.crs_wkt)


def read_geotiff(path) -> dict:
    """Read back a GeoTIFF written by :func:`write_geotiff`: ``{"depth", "scale", "tiepoint",
    "epsg", "nodata"}`` (depth as stored: north-up rows, nodata replaced by NaN)."""
    import tifffile

    with tifffile.TiffFile(str(path)) as tf:
        page = tf.pages[0]
        img = page.asarray().astype(np.float64)
        tags = page.tags
        scale = tuple(tags["ModelPixelScaleTag"].value)
        tie = tuple(tags["ModelTiepointTag"].value)
        keys = list(tags["GeoKeyDirectoryTag"].value)
        nod = float(tags[42113].value) if 42113 in tags else NODATA
    epsg = 0
    for k in range(4, len(keys), 4):
        if keys[k] == 3072:
            epsg = int(keys[k + 3])
    img = np.where(img == nod, np.nan, img)
    return {"depth": img, "scale": scale, "tiepoint": tie, "epsg": epsg, "nodata": nod}


def write_depth_xyz(path, depth, *, origin_xy, resolution: float, epsg: int = 0) -> pathlib.Path:
    """Write ``easting northing depth`` (m, projected CRS, one observed cell centre a line) of a
    depth raster laid out as for :func:`write_depth_geotiff`."""
    p = pathlib.Path(path)
    depth = np.asarray(depth)
    iy, ix = np.nonzero(np.isfinite(depth))
    e = origin_xy[0] + (ix + 0.5) * resolution
    n = origin_xy[1] + (iy + 0.5) * resolution
    arr = np.stack([e, n, depth[iy, ix].astype(np.float64)], -1)

    def w(tmp):
        np.savetxt(tmp, arr, fmt="%.3f", header=f"easting northing depth_m  EPSG:{epsg}")

    atomic_write(p, w)
    return p


def write_xyz(path, result) -> pathlib.Path:
    """Write a terrain result's depth as ``easting northing depth`` text (:func:`write_depth_xyz`)."""
    return write_depth_xyz(path, result.depth, origin_xy=_corner(result), resolution=result.grid.resolution,
                           epsg=result.epsg)


__all__ = ["NODATA", "write_depth_geotiff", "write_geotiff", "read_geotiff", "write_depth_xyz", "write_xyz"]
