"""Host-side map figures (PNG, Pillow), in the manner of Figs. 8-10 of Forouher et al.

A figure is one cell per ``scale`` x ``scale`` pixels, north (+y) up, with a text header of
:data:`HEADER_PX` pixels on top (title and a colour legend).  The default ``scale`` is the
smallest that makes the figure at least :data:`MIN_WIDTH_PX` wide (2 at least).  Layers, bottom
to top:

* unknown cells dark (:data:`COLOURS` ``"unknown"``), observed free cells light;
* the ground truth in grey;
* occupied map cells in yellow (olive where they cover a ground-truth cell);
* a 1 m grid (thin lines at every whole metre of the map frame);
* the ultrasound cones (outlines; :func:`cone_polygon`) and the robot's path (blue, with the
  final pose as a small arrow);
* a 1 m scale bar in the lower left corner (where the map is at least 1.5 m and 200 px wide).

Nothing here touches JAX: pass NumPy (or anything ``np.asarray`` takes).  Files are written
atomically (a temporary file in the same folder, then ``os.replace``), so a reader never sees
half a PNG.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from jaxfusion.core.grid import Grid
from jaxfusion.io.atomic import atomic_write

#: height (px) of the text header above the map
HEADER_PX = 58
#: the default scale makes a figure at least this wide (px)
MIN_WIDTH_PX = 1200
#: font sizes (px) of the title and of the legend and scale bar
TITLE_PT, LEGEND_PT = 20, 16

#: RGB colours of the figure's layers
COLOURS = {
    "unknown": (70, 72, 84),
    "free": (238, 238, 238),
    "truth": (140, 140, 140),
    "occupied": (255, 212, 0),
    "hit": (190, 150, 0),
    "grid": (110, 160, 210),
    "path": (30, 90, 230),
    "cone": (220, 40, 40),
    "header": (255, 255, 255),
    "text": (0, 0, 0),
}


def _mask(name, value, shape):
    a = np.asarray(value)
    if a.dtype != np.bool_:
        raise TypeError(f"{name} must be a bool array, got dtype {a.dtype}")
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    return a


def default_scale(grid: Grid) -> int:
    """Pixels per cell of a figure of ``grid`` by default: the smallest making it at least
    :data:`MIN_WIDTH_PX` wide, and at least 2."""
    return max(2, math.ceil(MIN_WIDTH_PX / int(grid.shape[1])))


def figure_size(grid: Grid, scale: int | None = None) -> tuple[int, int]:
    """``(width, height)`` in pixels of a :func:`render_map` figure of ``grid`` (``scale``
    None: :func:`default_scale`)."""
    h, w = tuple(grid.shape)
    scale = default_scale(grid) if scale is None else int(scale)
    return w * scale, h * scale + HEADER_PX


def cone_polygon(x: float, y: float, yaw: float, fov: float, r: float, n: int = 12) -> np.ndarray:
    """Outline of an ultrasound cone: the apex, an arc of ``n + 1`` points, the apex again.

    Args:
        x, y, yaw: the sensor's map-frame pose (m, m, rad).
        fov: full opening angle (rad).
        r: radius (m), e.g. the reading (or the maximum range for no echo).
        n: arc segments.

    Returns:
        ``(n + 3, 2)`` float64 map-frame points (m), a closed polyline.
    """
    a = yaw + np.linspace(-fov / 2, fov / 2, n + 1)
    arc = np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=-1)
    apex = np.array([[x, y]], np.float64)
    return np.concatenate([apex, arc, apex], axis=0)


def render_map(grid: Grid, occupied, *, known=None, truth=None, trajectory=None, cones=(), title: str = "",
               legend: bool = True, scale: int | None = None) -> Image.Image:
    """Render one map as a Pillow image (see the module docs for the layers).

    Args:
        grid: the 2D :class:`~jaxfusion.Grid` the masks live on.
        occupied: ``(H, W)`` bool occupied cells, indexed ``[iy, ix]``.
        known: ``(H, W)`` bool observed cells (default: all known).
        truth: ``(H, W)`` bool ground-truth cells (default: none).
        trajectory: ``(P, 2)`` or ``(P, 3)`` robot positions ``(x, y[, yaw])`` (m, rad); the last
            row with a yaw gets an arrow.
        cones: an iterable of ``(K, 2)`` map-frame polylines (m), e.g. :func:`cone_polygon`.
        title: first header line.
        legend: draw the colour legend as the second header line.
        scale: pixels per cell (int >= 1; None: :func:`default_scale`, at least
            :data:`MIN_WIDTH_PX` wide).

    Returns:
        An RGB image of :func:`figure_size` pixels.

    Raises:
        TypeError / ValueError: for masks that are not ``(H, W)`` bool, a bad path or scale.
    """
    if not isinstance(grid, Grid) or grid.ndim != 2:
        raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
    if scale is None:
        scale = default_scale(grid)
    if isinstance(scale, bool) or int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be an int >= 1, got {scale!r}")
    scale = int(scale)
    shape = tuple(grid.shape)
    h, w = shape
    occ = _mask("occupied", occupied, shape)
    kn = np.ones(shape, bool) if known is None else _mask("known", known, shape)
    tr = np.zeros(shape, bool) if truth is None else _mask("truth", truth, shape)
    origin = np.asarray(grid.origin, np.float64)
    res = float(grid.resolution)

    def up(a):  # cells -> pixels, north up
        return np.repeat(np.repeat(a[::-1], scale, axis=0), scale, axis=1)

    base = np.empty(shape + (3,), np.uint8)
    base[:] = COLOURS["unknown"]
    base[kn] = COLOURS["free"]
    layer = np.zeros(shape + (3,), np.uint8)
    layer[tr] = COLOURS["truth"]
    layer[occ] = COLOURS["occupied"]
    layer[occ & tr] = COLOURS["hit"]
    img = Image.new("RGB", figure_size(grid, scale), COLOURS["header"])
    img.paste(Image.fromarray(up(base), "RGB"), (0, HEADER_PX))
    draw = ImageDraw.Draw(img)

    def px(xy):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        u = (xy[:, 0] - origin[0]) / res * scale
        v = HEADER_PX + (h - (xy[:, 1] - origin[1]) / res) * scale
        return [(float(a), float(b)) for a, b in zip(u, v)]

    # the 1 m grid under the truth and the occupied cells
    x0, x1 = origin[0], origin[0] + w * res
    y0, y1 = origin[1], origin[1] + h * res
    for gx in range(math.ceil(x0), math.floor(x1) + 1):
        draw.line(px([(gx, y0), (gx, y1)]), fill=COLOURS["grid"], width=1)
    for gy in range(math.ceil(y0), math.floor(y1) + 1):
        draw.line(px([(x0, gy), (x1, gy)]), fill=COLOURS["grid"], width=1)
    pix = np.array(img)
    on = up(tr | occ)
    pix[HEADER_PX:][on] = up(layer)[on]
    img = Image.fromarray(pix, "RGB")
    draw = ImageDraw.Draw(img)

    for c in cones:
        c = np.asarray(c, np.float64)
        if c.ndim != 2 or c.shape[1] != 2:
            raise ValueError(f"each cone must be a (K, 2) polyline, got shape {c.shape}")
        draw.line(px(c), fill=COLOURS["cone"], width=max(1, scale // 3))

    if trajectory is not None:
        p = np.asarray(trajectory, np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or p.shape[0] < 1:
            raise ValueError(f"trajectory must be (P, 2) or (P, 3) with P >= 1, got shape {p.shape}")
        if p.shape[0] > 1:
            draw.line(px(p[:, :2]), fill=COLOURS["path"], width=2)
        if p.shape[1] == 3:
            x, y, yaw = p[-1]
            tip = (x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw))
            left = (x + 0.12 * math.cos(yaw + 2.5), y + 0.12 * math.sin(yaw + 2.5))
            right = (x + 0.12 * math.cos(yaw - 2.5), y + 0.12 * math.sin(yaw - 2.5))
            draw.polygon(px([tip, left, right]), fill=COLOURS["path"])

    title_font = ImageFont.load_default(size=TITLE_PT)
    font = ImageFont.load_default(size=LEGEND_PT)
    draw.text((6, 4), title, fill=COLOURS["text"], font=title_font)
    if legend:
        u, top = 6, 32
        for label, key in (("truth", "truth"), ("occupied", "occupied"), ("occupied on truth", "hit"),
                           ("unknown", "unknown"), ("free", "free"), ("path", "path"), ("cones", "cone"),
                           ("1 m grid", "grid")):
            draw.rectangle([u, top, u + 16, top + 16], fill=COLOURS[key], outline=COLOURS["text"])
            draw.text((u + 21, top - 1), label, fill=COLOURS["text"], font=font)
            u += 21 + int(draw.textlength(label, font=font)) + 16
    if w * res >= 1.5 and h * res >= 0.5 and w * scale >= 200:  # a 1 m scale bar, lower left
        bx, by = x0 + 0.05 * w * res, y0 + 0.06 * h * res
        (ua, va), (ub, _) = px([(bx, by), (bx + 1.0, by)])
        lw = max(3, scale)
        label = "1 m"
        tw = int(draw.textlength(label, font=font))
        draw.rectangle([ua - 6, va - LEGEND_PT - 10, ub + 6, va + lw + 4], fill=COLOURS["header"],
                       outline=COLOURS["text"])
        draw.rectangle([ua, va, ub, va + lw], fill=COLOURS["text"])
        draw.text(((ua + ub - tw) / 2, va - LEGEND_PT - 7), label, fill=COLOURS["text"], font=font)
    return img


def save_png(image: Image.Image, path) -> str:
    """Write ``image`` to ``path`` atomically (temporary file, then ``os.replace``); returns
    the path as a string.  The folder is created if needed."""
    return str(atomic_write(path, lambda tmp: image.save(tmp, format="PNG")))


def write_map_png(path, grid: Grid, occupied, **kwargs) -> str:
    """:func:`render_map` then :func:`save_png`; returns the path."""
    return save_png(render_map(grid, occupied, **kwargs), path)


__all__ = ["HEADER_PX", "MIN_WIDTH_PX", "COLOURS", "default_scale", "figure_size", "cone_polygon", "render_map", "save_png", "write_map_png"]
