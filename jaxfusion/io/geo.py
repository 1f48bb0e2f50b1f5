"""Latitude / longitude to local metres, keeping the projection for export.

A survey a few kilometres across is mapped in a local transverse-Mercator plane centred on the
data (scale factor 1 at the origin, so distances are true to ~1e-6 within 10 km), or in its
UTM zone.  Both return a :class:`LocalProjection` that holds the ``pyproj`` CRS, so a terrain
grid can be written in projected coordinates (``projection.crs.to_wkt()``) and converted back.
Axis order is always ``(x east, y north)`` in metres and ``(lat, lon)`` in degrees (WGS84).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pyproj


@dataclasses.dataclass(frozen=True)
class LocalProjection:
    """A projected CRS with forward and inverse transforms.

    Attributes:
        crs: the projected ``pyproj.CRS`` (metres, east / north).
        lat0_deg, lon0_deg: origin of a local transverse Mercator, or the UTM central
            meridian's latitude 0 / longitude for UTM.
    """

    crs: pyproj.CRS
    lat0_deg: float
    lon0_deg: float

    @property
    def _fwd(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)

    def to_xy(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 latitude, longitude (deg) to ``(x_east_m, y_north_m)``."""
        x, y = self._fwd.transform(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
        return np.asarray(x), np.asarray(y)

    def to_latlon(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """Projected ``(x_east_m, y_north_m)`` back to latitude, longitude (deg)."""
        inv = pyproj.Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)
        lon, lat = inv.transform(np.asarray(x_m, np.float64), np.asarray(y_m, np.float64))
        return np.asarray(lat), np.asarray(lon)


def _check_latlon(lat, lon) -> tuple[np.ndarray, np.ndarray]:
    la = np.asarray(lat, np.float64)
    lo = np.asarray(lon, np.float64)
    if la.shape != lo.shape:
        raise ValueError(f"lat and lon must have the same shape, got {la.shape} and {lo.shape}")
    fin = np.isfinite(la) & np.isfinite(lo)
    if not fin.any():
        raise ValueError("lat and lon must hold at least one finite position")
    if np.any(np.abs(la[fin]) > 90.0):
        raise ValueError(f"lat must lie in [-90, 90] deg, got {la[fin][np.abs(la[fin]) > 90][0]!r}")
    if np.any(np.abs(lo[fin]) > 180.0):
        raise ValueError(f"lon must lie in [-180, 180] deg, got {lo[fin][np.abs(lo[fin]) > 180][0]!r}")
    return la, lo


def local_tm(lat0_deg: float, lon0_deg: float) -> LocalProjection:
    """A transverse Mercator on WGS84 with its origin ``(0, 0)`` at ``(lat0, lon0)``.

    Raises:
        ValueError: naming ``lat0_deg`` / ``lon0_deg`` when out of range or not finite.
    """
    for name, v, lim in (("lat0_deg", lat0_deg, 90.0), ("lon0_deg", lon0_deg, 180.0)):
        if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and abs(v) <= lim):
            raise ValueError(f"{name} must be a finite number in [-{lim:g}, {lim:g}], got {v!r}")
    crs = pyproj.CRS.from_proj4(f"+proj=tmerc +lat_0={float(lat0_deg):.10f} +lon_0={float(lon0_deg):.10f} "
                                "+k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs")
    return LocalProjection(crs=crs, lat0_deg=float(lat0_deg), lon0_deg=float(lon0_deg))


def utm_for(lat_deg: float, lon_deg: float) -> LocalProjection:
    """The WGS84 UTM zone (EPSG 326zz north / 327zz south) containing ``(lat, lon)``.

    Norway / Svalbard zone exceptions are not applied.
    """
    la, lo = _check_latlon(lat_deg, lon_deg)
    la, lo = float(la), float(lo)
    zone = min(int((lo + 180.0) // 6.0) + 1, 60)
    epsg = (32600 if la >= 0 else 32700) + zone
    return LocalProjection(crs=pyproj.CRS.from_epsg(epsg), lat0_deg=0.0, lon0_deg=zone * 6.0 - 183.0)


def to_local_metres(lat_deg, lon_deg, *, kind: str = "tm", origin=None
                    ) -> tuple[np.ndarray, np.ndarray, LocalProjection]:
    """Project positions to metres, choosing the projection from the data.

    Args:
        lat_deg, lon_deg: arrays of the same shape (deg, WGS84); NaN entries stay NaN.
        kind: ``"tm"`` for a local transverse Mercator centred on ``origin`` (default: the
            mean of the finite positions) or ``"utm"`` for the UTM zone of that centre.
        origin: optional ``(lat0, lon0)`` (deg) for ``kind="tm"``.

    Returns:
        ``(x_east_m, y_north_m, projection)``.

    Raises:
        ValueError: naming the argument for mismatched shapes, no finite position, positions
            out of range, or an unknown ``kind``.
    """
    la, lo = _check_latlon(lat_deg, lon_deg)
    if kind not in ("tm", "utm"):
        raise ValueError(f"kind must be 'tm' or 'utm', got {kind!r}")
    fin = np.isfinite(la) & np.isfinite(lo)
    if origin is None:
        lat0, lon0 = float(np.mean(la[fin])), float(np.mean(lo[fin]))
    else:
        try:
            lat0, lon0 = (float(v) for v in origin)
        except (TypeError, ValueError):
            raise ValueError(f"origin must be (lat0, lon0) in degrees, got {origin!r}") from None
    proj = local_tm(lat0, lon0) if kind == "tm" else utm_for(lat0, lon0)
    x = np.full(la.shape, np.nan)
    y = np.full(la.shape, np.nan)
    xf, yf = proj.to_xy(la[fin], lo[fin])
    x[fin], y[fin] = xf, yf
    return x, y, proj


def projected_crs(epsg) -> pyproj.CRS:
    """The projected CRS of an EPSG code, for easting / northing in metres (UTM 32632, a
    national grid such as 25832 or 3006, ...).

    Raises:
        ValueError: naming ``epsg`` when it is not a positive integer, pyproj does not know it,
            or the CRS is not projected in metres (4326 is latitude / longitude, not metres).
    """
    text = str(epsg).strip().upper().removeprefix("EPSG:")
    code = int(text) if text.isdigit() and not isinstance(epsg, bool) else -1
    if code < 1:
        raise ValueError(f"epsg must be a positive integer EPSG code such as 32632, got {epsg!r}")
    try:
        crs = pyproj.CRS.from_epsg(code)
    except pyproj.exceptions.CRSError:
        raise ValueError(f"epsg {code} is not an EPSG code pyproj knows") from None
    if not crs.is_projected:
        raise ValueError(f"epsg {code} ({crs.name}) is not a projected CRS; easting/northing in metres need one, "
                         f"e.g. a UTM zone (326zz north, 327zz south)")
    units = {a.unit_name for a in crs.axis_info}
    if not units <= {"metre", "meter"}:
        raise ValueError(f"epsg {code} ({crs.name}) measures in {', '.join(sorted(units))}, not metres")
    return crs


__all__ = ["LocalProjection", "local_tm", "utm_for", "to_local_metres", "projected_crs"]
