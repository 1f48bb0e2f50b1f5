"""Which files a survey is: the sources a user names on the command line, expanded.

A survey is often many files (one per line, per hour, per day).  :func:`survey_sources` turns
what a user types into a list of recordings, each read later by its own reader:

* a file: itself (its format is sniffed when it is read);
* a folder holding ``.SON`` files: one Humminbird recording;
* any other folder: the files directly in it that hold a sounding format
  (:func:`jaxfusion.io.soundings.sniff_format`), sorted by name; the others are listed in
  ``skipped`` (sub-folders too), never read;
* a pattern with ``*``, ``?`` or ``[`` that names no existing path: the paths it matches,
  sorted (shells on Windows pass patterns through unexpanded), each as above.

The same file named twice (a file and its folder) is read once, at its first place.
"""

from __future__ import annotations

import dataclasses
import glob
import pathlib

_GLOB = set("*?[")


@dataclasses.dataclass(frozen=True)
class SurveySources:
    """The recordings of a survey, in the order they are read.

    Attributes:
        paths: the recordings (files, or Humminbird folders).
        formats: ``(len(paths),)`` the :data:`jaxfusion.io.soundings.FORMATS` key of each.
        skipped: ``[(path, reason), ...]`` files in named folders that hold no sounding format.
    """

    paths: tuple
    formats: tuple
    skipped: list


def _is_humminbird_folder(p: pathlib.Path) -> bool:
    return any(c.is_file() and c.suffix.lower() == ".son" for c in p.iterdir())


def survey_sources(paths, *, columns=None) -> SurveySources:
    """Expand files, folders and patterns into the survey's recordings (module docstring).

    Args:
        paths: a path or a sequence of paths / patterns (str or ``pathlib.Path``).
        columns: as :func:`jaxfusion.io.soundings.read_soundings_table`: given, every file is
            a table (in a folder: every file but hidden ones).

    Raises:
        ValueError: naming the path when it does not exist, a pattern that matches nothing, a
            folder that holds no recording, a named file in no sounding format (as
            :func:`~jaxfusion.io.soundings.sniff_format`), or when ``paths`` is empty.
    """
    from jaxfusion.io.soundings import sniff_format

    items = [paths] if isinstance(paths, (str, pathlib.Path)) else list(paths)
    if not items:
        raise ValueError("paths must name at least one file, folder or pattern, got none")
    out: list[pathlib.Path] = []
    fmts: list[str] = []
    skipped: list = []
    seen: set = set()

    def add(p: pathlib.Path, fmt: str):
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            out.append(p)
            fmts.append(fmt)

    def one(p: pathlib.Path):
        if p.is_dir():
            if _is_humminbird_folder(p):
                add(p, "humminbird")
                return
            n0 = len(out)
            for c in sorted(p.iterdir(), key=lambda c: c.name):
                if c.is_dir():
                    if _is_humminbird_folder(c) and not (p / f"{c.name}.DAT").exists() \
                            and not (p / f"{c.name}.dat").exists():
                        add(c, "humminbird")
                    else:
                        skipped.append((str(c), "a folder"))
                    continue
                if c.name.startswith("."):
                    skipped.append((str(c), "a hidden file"))
                    continue
                try:
                    fmt = sniff_format(c, columns=columns)
                except ValueError:
                    skipped.append((str(c), "not a sounding format"))
                    continue
                add(c, fmt)
            if len(out) == n0:
                n_skip = sum(pathlib.Path(s[0]).parent == p for s in skipped)
                raise ValueError(f"folder {p} holds no recording in a sounding format ({n_skip} entries skipped)")
            return
        add(p, sniff_format(p, columns=columns))

    for item in items:
        p = pathlib.Path(item)
        if p.exists():
            one(p)
            continue
        s = str(item)
        if _GLOB & set(s):
            hits = sorted(glob.glob(s))
            if not hits:
                raise ValueError(f"pattern {s} matches no file")
            for h in hits:
                one(pathlib.Path(h))
            continue
        raise ValueError(f"path {p} does not exist")
    return SurveySources(paths=tuple(out), formats=tuple(fmts), skipped=skipped)


__all__ = ["SurveySources", "survey_sources"]
