"""A survey of many files to one terrain grid: each file read by its own reader, cleaned on its
own, reduced to a datum, all in one UTM frame and one grid.

:func:`survey_files_terrain` is what ``jaxfusion terrain SRC [SRC ...]`` runs:

1. the sources (:func:`jaxfusion.io.sources.survey_sources`): files, folders (their recognised
   files, sorted; a Humminbird folder is one recording) and patterns, each file's format sniffed
   from its content;
2. per file, in order: its reader, then the quality step
   (:func:`jaxfusion.underwater.quality.clean_soundings`) over that file alone (a despiker's
   window never straddles two files); Humminbird recordings get only the no-reading drop (their
   ``p_confidence`` comes from the echo profile);
3. per file: the datum reduction (:func:`jaxfusion.underwater.datum.reduce_to_datum`):
   ``depth + draft - tide(t)``; soundings outside the tide table's span are dropped and counted
   (``outside_tide``), reduced depths at or above the datum too (``above_datum``);
4. one frame: every file with latitude / longitude goes to the UTM zone of its positions, and
   files in different zones are refused (a survey across a zone boundary would need one file's
   zone stretched over the other's: map them separately); files of projected x / y (CRS
   unknown) are used as they are, and cannot be mixed with latitude / longitude;
5. one window (optional), one grid (:func:`jaxfusion.underwater.pipeline.soundings_terrain`);
   the result's ``line`` says which file each sounding came from, ``sources`` the files, so
   :func:`jaxfusion.underwater.pipeline.track_crossings` pairs soundings of different files.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxfusion.io.geo import utm_for
from jaxfusion.underwater.datum import describe, reduce_to_datum, time_of_day_to_unix
from jaxfusion.underwater.pipeline import (
    TerrainResult,
    _busiest_window,
    _fixes_summary,
    humminbird_confidence,
    soundings_terrain,
    straight_filter,
)
from jaxfusion.underwater.quality import clean_soundings

#: The default window of :func:`survey_files_terrain`: by the first file's format.
AUTO = "auto"
_WINDOW = {"nmea0183": 300.0, "n2k": 300.0, "table": None, "humminbird": None}
#: The counts every source's summary carries, summed in ``total``.
COUNTS = ("read", "no_bottom", "zero", "gated", "despiked", "no_position", "outside_tide", "above_datum",
          "not_straight", "outside_window", "used")


@dataclasses.dataclass
class _Source:
    """One file's soundings before the frame: geographic (lat, lon) or projected (a, b = x, y)."""

    path: str
    fmt: str
    a: np.ndarray
    b: np.ndarray
    geographic: bool
    depth: np.ndarray
    valid: np.ndarray
    t: np.ndarray
    clock: str  # "unix", "time_of_day", "relative" or "none"
    summary: dict
    quality: bool = True
    heading: np.ndarray | None = None
    confidence: np.ndarray | None = None
    track_heading: np.ndarray | None = None  # recorded heading for the straight-segment filter (rad)


def _clock(t, source: str) -> str:
    if not source.startswith("column") or not np.all(np.isfinite(t)):
        return "none"
    if np.min(t) > 1e8:
        return "unix"
    return "time_of_day" if np.max(t) < 2 * 86400.0 else "relative"


def _read(path, fmt, *, columns, beam) -> _Source:
    p = str(path)
    if fmt == "humminbird":
        from jaxfusion.io.humminbird import read_recording

        rec = read_recording(path)
        if beam not in rec.beams:
            raise ValueError(f"beam must be one of {sorted(rec.beams)} (in {p}), got {beam!r}")
        bm = rec.beams[beam]
        t = np.asarray(bm.time_s, np.float64)
        start = (rec.header or {}).get("unix_time_s")
        clock = "unix" if start else "relative"
        if start:
            t = t + float(start)
        lat, lon = np.asarray(bm.latitude_deg, np.float64), np.asarray(bm.longitude_deg, np.float64)
        return _Source(p, fmt, lat, lon, True, np.asarray(bm.depth_m, np.float64), np.ones(len(t), bool), t, clock,
                       {"path": p, "format": f"Humminbird (beam {beam})", "lines": bm.n_pings,
                        "skipped_lines": len(bm.skipped), "skipped": bm.skipped[:5],
                        "missing_records": bm.n_missing_records, "index_problems": len(bm.index_problems),
                        "time": "recording start + ping time" if start else "ping time (no .DAT start time)"},
                       quality=False, heading=np.pi / 2 - np.asarray(bm.heading_rad, np.float64),
                       confidence=humminbird_confidence(bm),
                       track_heading=np.pi / 2 - np.asarray(bm.heading_rad, np.float64))
    if fmt in ("nmea0183", "n2k"):
        from jaxfusion.io.nmea import read_n2k_depths, read_nmea_depths

        fx = read_nmea_depths(path) if fmt == "nmea0183" else read_n2k_depths(path)
        fx, n_dup = fx.one_per_fix()  # one depth sentence kind per fix (DPT over DBS over DBT)
        label = "NMEA-0183" if fmt == "nmea0183" else "NMEA-2000 (canboat CSV)"
        sm = _fixes_summary(p, fx, label, n_dup)
        t = np.asarray(fx.time_s, np.float64)
        clock = _clock(t, sm["time"])
        if fmt == "nmea0183" and clock != "none":
            clock = "time_of_day"
        lat = np.where(fx.has_position, fx.latitude_deg, np.nan)
        lon = np.where(fx.has_position, fx.longitude_deg, np.nan)
        return _Source(p, fmt, lat, lon, True, np.asarray(fx.reference_depth_m(), np.float64),
                       np.asarray(fx.valid, bool), t, clock, sm, track_heading=np.radians(fx.heading_deg))
    from jaxfusion.io.soundings import read_soundings_table

    tab = read_soundings_table(path, columns=columns)
    sm = {"path": p, "format": f"table ({tab.delimiter}-separated, {tab.encoding})", "lines": tab.n_lines,
          "skipped_lines": len(tab.skipped), "skipped": tab.skipped[:5],
          "repeated_positions": tab.n_repeated_positions, "time": tab.time_source, "columns": dict(tab.columns)}
    for k in ("comment_lines", "blank_lines"):
        sm[k] = int(getattr(tab, f"n_{k}", 0))
    a, b = (tab.latitude_deg, tab.longitude_deg) if tab.geographic else (tab.x_m, tab.y_m)
    hd = getattr(tab, "heading_deg", None)
    return _Source(p, "table", np.asarray(a, np.float64), np.asarray(b, np.float64), bool(tab.geographic),
                   np.asarray(tab.depth_m, np.float64), np.asarray(tab.valid, bool),
                   np.asarray(tab.time_s, np.float64), _clock(tab.time_s, tab.time_source), sm,
                   track_heading=None if hd is None else np.radians(np.asarray(hd, np.float64)))


def _frame(srcs, crs_epsg=None):
    """``(x list, y list, offset, epsg, wkt, text)``: every source in one frame (module docstring);
    ``crs_epsg`` names the projected CRS of x / y sources."""
    geo = [s.geographic for s in srcs]
    if crs_epsg is not None and any(geo):
        a = next(s.path for s in srcs if s.geographic)
        raise ValueError(f"crs_epsg={crs_epsg!r} applies to easting/northing tables; {a} has latitude/longitude, "
                         f"which go to their UTM zone")
    if any(geo) and not all(geo):
        a = next(s.path for s in srcs if s.geographic)
        b = next(s.path for s in srcs if not s.geographic)
        raise ValueError(f"paths {a} (latitude / longitude) and {b} (projected x / y, CRS unknown) cannot share "
                         f"one frame; map them separately")
    pos = [np.isfinite(s.a) & np.isfinite(s.b) for s in srcs]
    if not any(p.any() for p in pos):
        raise ValueError(f"path {srcs[0].path} holds no depth with a position" if len(srcs) == 1 else
                         f"none of the {len(srcs)} paths holds a depth with a position")
    if all(geo):
        zones = []
        for s, p in zip(srcs, pos):
            if p.any():
                proj = utm_for(float(np.mean(s.a[p])), float(np.mean(s.b[p])))
                zones.append((s.path, int(proj.crs.to_epsg() or 0), proj))
        first = zones[0]
        other = next((z for z in zones if z[1] != first[1]), None)
        if other is not None:
            raise ValueError(f"paths {first[0]} (EPSG:{first[1]}) and {other[0]} (EPSG:{other[1]}) lie in different "
                             f"UTM zones; one grid needs one zone: map them separately")
        proj = first[2]
        xs, ys = [], []
        for s, p in zip(srcs, pos):
            x = np.full(len(s.a), np.nan)
            y = np.full(len(s.a), np.nan)
            if p.any():
                x[p], y[p] = proj.to_xy(s.a[p], s.b[p])
            xs.append(x)
            ys.append(y)
        epsg, wkt = first[1], proj.crs.to_wkt()
        text = f"EPSG:{epsg} ({proj.crs.name})"
    else:
        xs, ys = [s.a.copy() for s in srcs], [s.b.copy() for s in srcs]
        if crs_epsg is not None:
            from jaxfusion.io.geo import projected_crs

            crs = projected_crs(crs_epsg)
            epsg, wkt = int(crs.to_epsg() or 0), crs.to_wkt()
            text = f"EPSG:{epsg} ({crs.name}, --epsg)"
        else:
            epsg, wkt, text = 0, "", "projected x / y as given (CRS unknown, EPSG 0; --epsg names it)"
    allx = np.concatenate([x[np.isfinite(x)] for x in xs])
    ally = np.concatenate([y[np.isfinite(y)] for y in ys])
    off = np.array([np.floor(allx.min() / 100.0) * 100.0, np.floor(ally.min() / 100.0) * 100.0])
    return [x - off[0] for x in xs], [y - off[1] for y in ys], off, epsg, wkt, text


def survey_files_terrain(paths, *, columns=None, resolution: float = 0.5, max_depth_m: float | None = 200.0,
                         despike_window: int = 11, draft_m: float = 0.0, tide=None, tide_offset_s: float = 0.0,
                         window_m=AUTO, centre=None, min_revisit_s: float = 300.0, beam: str = "B001",
                         fov_deg: float = 20.0, straight_only: bool = False, crs_epsg: int | None = None,
                         **kw) -> TerrainResult:
    """Terrain of a survey of one or many files, in one UTM frame and one grid (module docstring).

    Args:
        paths: a path, or a sequence of files, folders and patterns
            (:func:`jaxfusion.io.sources.survey_sources`).
        columns: a column map for tables without a usable header (every file is then a table).
        resolution, fov_deg: as :func:`jaxfusion.underwater.pipeline.soundings_terrain`.
        max_depth_m, despike_window: the quality step, per echo-sounder file.
        draft_m: transducer depth below the waterline (m), added to every depth.
        tide: optional tide table: a path (:func:`jaxfusion.io.tide.read_tide_table`) or a
            :class:`jaxfusion.io.tide.TideTable`; heights above the datum (m) are subtracted.
            Every file then needs a clock: Unix times, or UTC times of day (NMEA-0183, and a
            table's times under 1e8 s: put on the tide table's day,
            :func:`jaxfusion.underwater.datum.time_of_day_to_unix`; the summary's ``time`` says so).
        tide_offset_s: seconds added to the tide table's times.
        window_m: side (m) of the square mapped, None for everything; ``"auto"``: 300 m when the
            first file is an NMEA log (a long passage), else everything.
        centre, min_revisit_s: the window's centre, as :func:`jaxfusion.underwater.pipeline.nmea_terrain`.
        beam: the Humminbird beam.
        straight_only: drop the soundings in turns, per file
            (:func:`jaxfusion.underwater.pipeline.straight_filter`: from the recorded heading, else
            the course over ground).
        crs_epsg: the projected CRS (EPSG code) of easting / northing tables
            (:func:`jaxfusion.io.geo.projected_crs`); refused with latitude / longitude files.
        kw: as :func:`jaxfusion.underwater.pipeline.soundings_terrain` (``max_cells``, ...);
            ``resolution`` may be ``"auto"``.

    Returns:
        a :class:`~jaxfusion.underwater.pipeline.TerrainResult` with ``line``, ``sources`` and
        the per-file ``summary`` filled in.

    Raises:
        ValueError: naming the path and value: as :func:`~jaxfusion.io.sources.survey_sources`
            and each file's reader; files in different UTM zones, or latitude / longitude mixed
            with projected x / y; a tide table with a file that has no usable clock, or whose
            soundings all fall outside the table's span; no usable sounding in all the files;
            ``draft_m`` / ``tide_offset_s`` as :func:`~jaxfusion.underwater.datum.reduce_to_datum`.
    """
    from jaxfusion.io.sources import survey_sources
    from jaxfusion.io.tide import TideTable, read_tide_table

    found = survey_sources(paths, columns=columns)
    table = None
    if tide is not None:
        table = tide if isinstance(tide, TideTable) else read_tide_table(tide)
    reduce_to_datum(np.zeros(0), np.zeros(0), draft_m=draft_m, tide=table, tide_offset_s=tide_offset_s)  # checks
    srcs = [_read(p, f, columns=columns, beam=beam) for p, f in zip(found.paths, found.formats)]
    keeps, depths, times = [], [], []
    datum = None
    for s in srcs:
        if s.quality:
            q = clean_soundings(s.depth, valid=s.valid, max_depth_m=max_depth_m, despike_window=despike_window)
        else:
            q = clean_soundings(s.depth, valid=s.valid, max_depth_m=None, despike_window=0)
        has_pos = np.isfinite(s.a) & np.isfinite(s.b)
        keep = q.keep & has_pos
        s.summary.update(q.counts)
        s.summary.update(no_position=int(np.sum(q.keep & ~has_pos)), **q.settings)
        t = s.t
        if table is not None:
            if s.clock == "time_of_day":
                t, day = time_of_day_to_unix(t, table, tide_offset_s=tide_offset_s, what=f"path {s.path}")
                s.summary["time"] += f"; UTC times of day on {day} (the tide table's day)"
            elif s.clock != "unix":
                why = {"none": f"its time is {s.summary['time']}",
                       "relative": "its times are neither Unix time nor a UTC time of day"}[s.clock]
                raise ValueError(f"path {s.path} cannot be reduced with the tide table: {why}; the tide needs "
                                 f"each sounding's time")
        red = reduce_to_datum(s.depth, t, draft_m=draft_m, tide=table, tide_offset_s=tide_offset_s)
        datum = red.settings
        out_tide = keep & ~red.inside
        keep = keep & red.inside
        above = keep & ~(red.depth > 0)
        keep = keep & ~above
        s.summary.update(outside_tide=int(out_tide.sum()), above_datum=int(above.sum()))
        if table is not None and out_tide.all() and q.keep.any():
            raise ValueError(f"path {s.path}: every sounding lies outside the tide table's span "
                             f"({red.settings['tide_span']}; soundings {_span(t[q.keep])}); check the clocks "
                             f"(--tide-offset) or the table")
        keeps.append(keep)
        depths.append(red.depth)
        times.append(np.where(np.isfinite(t), t, np.arange(len(t)) * 2.0))
    xs, ys, off, epsg, wkt, frame = _frame(srcs, crs_epsg)
    for s, x, y, k, t in zip(srcs, xs, ys, keeps, times):
        if straight_only:
            straight_filter(x, y, t, k, s.track_heading, s.summary)
        else:
            s.summary.update(not_straight=0, straight="off")
    if not any(k.any() for k in keeps):
        s = srcs[0]
        raise ValueError(f"path {s.path} holds no usable sounding with a position "
                         f"({', '.join(f'{k} {s.summary.get(k, 0)}' for k in COUNTS[:-2])})" if len(srcs) == 1 else
                         f"none of the {len(srcs)} paths holds a usable sounding with a position")
    x, y = np.concatenate(xs), np.concatenate(ys)
    keep, d, t = np.concatenate(keeps), np.concatenate(depths), np.concatenate(times)
    line = np.concatenate([np.full(len(k), i, np.int64) for i, k in enumerate(keeps)])
    hd = np.concatenate([np.zeros(len(s.depth)) if s.heading is None else s.heading for s in srcs])
    conf = np.concatenate([np.ones(len(s.depth)) if s.confidence is None else s.confidence for s in srcs])
    # what soundings_terrain itself would drop, dropped here so that line stays aligned
    keep &= np.isfinite(hd) & np.isfinite(conf)
    if window_m == AUTO:
        window_m = _WINDOW[found.formats[0]]
    inside = np.ones(len(x), bool)
    if window_m is not None:
        cx, cy = centre if centre is not None else _busiest_window(x[keep], y[keep], t[keep], window_m, min_revisit_s)
        inside = (np.abs(x - cx) <= window_m / 2) & (np.abs(y - cy) <= window_m / 2)
        if not (keep & inside).any():
            raise ValueError(f"no sounding falls in the {window_m} m window around ({cx:.1f}, {cy:.1f})")
    for i, s in enumerate(srcs):
        m = line == i
        s.summary["outside_window"] = int(np.sum(keep[m] & ~inside[m]))
        s.summary["used"] = int(np.sum(keep[m] & inside[m]))
        s.summary["line"] = i
    keep &= inside
    res = soundings_terrain(x[keep], y[keep], d[keep], t=t[keep], heading=hd[keep], confidence=conf[keep],
                            resolution=resolution, fov_deg=fov_deg, offset=off, epsg=epsg, crs_wkt=wkt, **kw)
    if len(res.x) != int(keep.sum()):  # soundings_terrain dropped what this function kept
        raise ValueError(f"soundings_terrain kept {len(res.x)} of {int(keep.sum())} soundings; line would not align")
    total = {k: sum(int(s.summary.get(k, 0)) for s in srcs) for k in COUNTS}
    summary = {**res.summary, "sources": [s.summary for s in srcs], "total": total,
               "datum": {**datum, "text": describe(datum)}, "frame": frame, "skipped_files": list(found.skipped),
               "window_m": window_m}
    return dataclasses.replace(res, summary=summary, line=line[keep], sources=tuple(s.path for s in srcs))


def _span(t) -> str:
    from jaxfusion.io.tide import iso_utc

    t = t[np.isfinite(t)]
    return f"{iso_utc(t.min())} to {iso_utc(t.max())}" if len(t) and t.min() > 1e8 else "no time"


__all__ = ["survey_files_terrain", "AUTO", "COUNTS"]
