"""Map files: the ``.npz`` map a replay writes, and exports navigation stacks and GIS read.

* :func:`save_map` / :func:`load_map`: a fused map as ``.npz`` (no pickle): ``costmap`` uint8
  (0 free, 254 lethal, 255 unknown), ``us_prob`` float32, ``origin`` (m, corner of cell 0),
  ``resolution`` (m); rows along y (``[iy, ix]``).  Optionally ``elevation`` (m) for terrain.
* :func:`export_costmap`: the costmap as a binary ``.npy`` plus JSON metadata.
* :func:`export_occupancy_grid`: PGM + YAML exactly as ROS ``map_server`` reads them: the image
  is written top row first (largest y), ``negate: 0``, ``occupied_thresh`` / ``free_thresh``,
  ``origin: [x, y, yaw]`` of the lower-left pixel; pixel values 0 (occupied), 254 (free),
  205 (unknown), which ``map_server`` turns back into 100 / 0 / -1.
  :func:`load_occupancy_grid` reads such a pair back (map_server's trinary rule) in
  :func:`load_map`'s layout.
* :func:`export_geotiff`: a terrain map's depth as GeoTIFF (through :mod:`jaxfusion.io.geotiff`).
* :func:`export_map`: any of them by name (:data:`EXPORT_FORMATS`, as ``jaxfusion export
  --format`` names them).

Every file is written to a temporary name and moved into place.
"""

from __future__ import annotations

import json
import pathlib
import zipfile

import numpy as np

from jaxfusion.codes import FREE_COST, LETHAL, NO_INFORMATION
from jaxfusion.io.atomic import atomic_bytes as _atomic_bytes


def save_map(path, *, costmap, origin, resolution, us_prob=None, elevation=None, crs=None) -> pathlib.Path:
    """Write a map ``.npz`` (see the module docs); returns the path."""
    path = pathlib.Path(path)
    arrays = dict(costmap=np.asarray(costmap, np.uint8), origin=np.asarray(origin, np.float64),
                  resolution=np.asarray(float(resolution)))
    if us_prob is not None:
        arrays["us_prob"] = np.asarray(us_prob, np.float32)
    if elevation is not None:
        arrays["elevation"] = np.asarray(elevation, np.float32)
    if crs is not None:
        arrays["crs"] = np.asarray(str(crs))
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    _atomic_bytes(path, buf.getvalue())
    return path


def load_map(path) -> dict:
    """Read a map ``.npz``.

    Raises:
        ValueError: naming the file, when it is not a readable map (missing ``costmap``,
            ``origin`` or ``resolution``, or not an ``.npz`` at all).
    """
    path = pathlib.Path(path)
    try:
        # open the file here: np.load leaks its handle when the zip is damaged
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such map file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, not a map .npz") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        why = "empty file" if isinstance(e, EOFError) else str(e)
        raise ValueError(f"{path}: not a readable map .npz ({why})") from None
    for k in ("costmap", "origin", "resolution"):
        if k not in d:
            raise ValueError(f"{path}: map file has no '{k}' array")
    if d["costmap"].ndim != 2:
        raise ValueError(f"{path}: costmap must be 2D, got shape {d['costmap'].shape}")
    res = np.asarray(d["resolution"], np.float64)
    if res.size != 1 or not (np.isfinite(res).all() and float(res.reshape(-1)[0]) > 0):
        raise ValueError(f"{path}: resolution must be one finite number > 0, got {res.tolist()}")
    o = np.asarray(d["origin"], np.float64).reshape(-1)
    if o.size < 2 or not np.isfinite(o).all():
        raise ValueError(f"{path}: origin must hold a finite (x, y), got {o.tolist()}")
    return d


def export_costmap(m: dict, out) -> list[pathlib.Path]:
    """The costmap as ``<out>.npy`` (uint8, rows along y) plus ``<out>.json`` metadata."""
    out = pathlib.Path(out)
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(m["costmap"], np.uint8))
    npy = out.with_suffix(".npy")
    _atomic_bytes(npy, buf.getvalue())
    meta = dict(resolution=float(m["resolution"]), origin=[float(v) for v in np.asarray(m["origin"])[:2]],
                convention="costmap_2d: 0 free, 254 lethal, 255 unknown; rows along y from the origin",
                shape=list(np.asarray(m["costmap"]).shape))
    js = out.with_suffix(".json")
    _atomic_bytes(js, json.dumps(meta, indent=2).encode())
    return [npy, js]


def export_occupancy_grid(m: dict, out, *, occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> list[pathlib.Path]:
    """PGM + YAML for ROS ``map_server`` (see the module docs)."""
    out = pathlib.Path(out)
    cm = np.asarray(m["costmap"], np.uint8)
    img = np.full(cm.shape, 205, np.uint8)  # unknown
    img[cm == LETHAL] = 0  # occupied: black
    img[cm == FREE_COST] = 254  # free: white (map_server reads 254 as free)
    img = img[::-1]  # PGM row 0 is the top of the map (largest y)
    H, W = img.shape
    pgm = out.with_suffix(".pgm")
    _atomic_bytes(pgm, f"P5\n# jaxfusion map\n{W} {H}\n255\n".encode() + img.tobytes())
    o = np.asarray(m["origin"], np.float64)
    yaml = (f"image: {pgm.name}\nmode: trinary\nresolution: {float(m['resolution']):.6g}\n"
            f"origin: [{float(o[0])!r}, {float(o[1])!r}, 0.0]\nnegate: 0\noccupied_thresh: {occupied_thresh}\n"
            f"free_thresh: {free_thresh}\n")
    ym = out.with_suffix(".yaml")
    _atomic_bytes(ym, yaml.encode())
    return [pgm, ym]


def load_occupancy_grid(path) -> dict:
    """Read a ``map_server`` map (its ``.yaml`` and the image it names) as :func:`load_map` reads
    a ``.npz``: ``costmap`` (0 free, 254 lethal, 255 unknown, rows along y), ``origin``,
    ``resolution``, and ``frame`` when the YAML has a ``frame_id`` key (map_server has none;
    jaxfusion reads it to check a reference's frame).

    Cells follow map_server's trinary rule: ``p = (255 - v) / 255`` (``1 - p`` with
    ``negate: 1``), occupied where ``p > occupied_thresh``, free where ``p < free_thresh``,
    unknown between.  The image row 0 is the top of the map (largest y).

    Raises:
        ValueError: naming the file and the key or problem: a missing file, malformed YAML, a
            missing ``image`` / ``resolution`` / ``origin``, a rotated origin (yaw != 0: not
            supported), or an image that cannot be read.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such map file")
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    try:
        doc = YAML(typ="safe", pure=True).load(path.read_text(encoding="utf-8"))
    except (YAMLError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable map YAML ({_one_line(e)})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a map YAML must be a mapping of keys (image, resolution, origin, ...)")
    for k in ("image", "resolution", "origin"):
        if k not in doc:
            raise ValueError(f"{path}: at {k}: missing (map_server needs image, resolution and origin)")
    try:
        res = float(doc["resolution"])
        origin = [float(v) for v in doc["origin"]]
        occ_t = float(doc.get("occupied_thresh", 0.65))
        free_t = float(doc.get("free_thresh", 0.196))
        negate = int(doc.get("negate", 0))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: a map key is not a number ({e})") from None
    if not (np.isfinite(res) and res > 0):
        raise ValueError(f"{path}: at resolution: must be a finite number > 0, got {doc['resolution']!r}")
    if len(origin) < 2 or not np.all(np.isfinite(origin)):
        raise ValueError(f"{path}: at origin: must be [x, y, yaw] with finite numbers, got {doc['origin']!r}")
    if len(origin) > 2 and abs(origin[2]) > 1e-9:
        raise ValueError(f"{path}: at origin: a rotated map (yaw {origin[2]!r}) is not supported")
    img_path = pathlib.Path(str(doc["image"]))
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    try:
        from PIL import Image

        with Image.open(img_path) as im:
            v = np.asarray(im.convert("L"), np.float64)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: at image: {img_path} is not a readable image ({_one_line(e)})") from None
    p = (255.0 - v) / 255.0
    if negate:
        p = 1.0 - p
    cm = np.full(v.shape, NO_INFORMATION, np.uint8)
    cm[p > occ_t] = LETHAL
    cm[p < free_t] = FREE_COST
    out = dict(costmap=cm[::-1].copy(), origin=np.asarray(origin[:2], np.float64), resolution=np.asarray(res))
    if doc.get("frame_id") is not None:
        out["frame"] = np.asarray(str(doc["frame_id"]))
    return out


def _one_line(e) -> str:
    return " ".join(str(e).split())


def save_terrain(path, result) -> pathlib.Path:
    """Write a :class:`jaxfusion.underwater.pipeline.TerrainResult` as a terrain map ``.npz``: ``depth``
    (m, positive down, NaN unobserved), ``origin`` in projected metres (the UTM corner of
    cell 0), ``resolution``, ``epsg`` and ``crs_wkt``; ``costmap`` marks observed columns
    (0) and unobserved ones (255)."""
    g = result.grid
    depth = np.asarray(result.depth, np.float32)
    origin = np.asarray(result.offset, np.float64) + np.asarray(g.origin, np.float64)[:2]
    path = pathlib.Path(path)
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, costmap=np.where(np.isfinite(depth), FREE_COST, NO_INFORMATION).astype(np.uint8), depth=depth,
                        origin=origin, resolution=np.asarray(float(g.resolution)), epsg=np.asarray(int(result.epsg)),
                        crs_wkt=np.asarray(str(result.crs_wkt)))
    _atomic_bytes(path, buf.getvalue())
    return path


def export_geotiff(m: dict, out) -> list[pathlib.Path]:
    """Terrain depth as GeoTIFF (+ ``.tfw``, ``.prj``); needs a terrain map (:func:`save_terrain`).
    Written by :func:`jaxfusion.io.geotiff.write_depth_geotiff`."""
    if "depth" not in m or "epsg" not in m:
        raise ValueError("geotiff export needs a terrain map (with 'depth' and 'epsg'), e.g. from "
                         "`jaxfusion terrain`; this map has none")
    from jaxfusion.io.geotiff import write_depth_geotiff

    out = pathlib.Path(out).with_suffix(".tif")
    return [write_depth_geotiff(out, np.asarray(m["depth"]), origin_xy=np.asarray(m["origin"], np.float64),
                                resolution=float(m["resolution"]), epsg=int(m["epsg"]), crs_wkt=str(m["crs_wkt"]))]


#: the exporters by the name ``jaxfusion export --format`` gives them
EXPORT_FORMATS = {"costmap": export_costmap, "occupancy-grid": export_occupancy_grid, "geotiff": export_geotiff}


def export_map(m: dict, format: str, out) -> list[pathlib.Path]:
    """Export a map (as :func:`load_map` reads it) in one of :data:`EXPORT_FORMATS` to ``out``
    (a path without extension); returns the files written.

    Raises:
        ValueError: for an unknown ``format``, or a map the format cannot hold (a geotiff of a
            map without terrain).
    """
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {list(EXPORT_FORMATS)}, got {format!r}")
    return EXPORT_FORMATS[format](m, out)


def default_export_path(map_path) -> str:
    """Where ``jaxfusion export`` writes by default: beside the map, its name without
    ``.npz`` and a ``.map`` before it (``run.map.npz`` -> ``run``)."""
    return str(pathlib.Path(map_path).with_suffix("")).removesuffix(".map")


__all__ = ["save_map", "save_terrain", "load_map", "load_occupancy_grid", "export_costmap", "export_occupancy_grid", "export_geotiff",
           "EXPORT_FORMATS", "export_map", "default_export_path"]
