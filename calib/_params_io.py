"""Fitted parameters on disk: one JSON file the mapping pipeline reads.

Layout (``format = "jaxfusion.calibration"``, ``version = 1``)::

    {
      "format": "jaxfusion.calibration", "version": 1,
      "inverse_model": {"type": "ForouherGaussian", "params": {"amp_occ": 0.37, ...}},
      "fov": 0.61,                                   # optional: beam opening angle (rad)
      "range_model": {"sensors": [{"fov": ..., "sigma": ..., ...}, ...]},   # optional
      "sensors": {"/sonar:sonar0": {"fov": 0.6, "inverse_model": {"type": ..., "params": {...}}}},  # optional:
                                                     # per sensor (topic:frame), what replay --params maps it with
      "underwater": {"absorption_db_per_m": 0.2, "reflection": {"Clay": 0.67}},  # optional
      "fits": {...}                                  # optional: FitResult.to_json() records
    }

:func:`save_params` writes atomically (:func:`jaxfusion.io.atomic.atomic_bytes`: a temporary
file in the same folder, then ``os.replace``); :func:`load_params` checks the layout and
raises ``ValueError`` naming the file and the place (line and column of a syntax error, or
the key path of a bad value).  :func:`model_from_params` and :func:`fusion_kwargs` turn a
loaded file into a :class:`jaxfusion.SensorModel` and keyword arguments of
:func:`jaxfusion.fusion_params`.
"""

from __future__ import annotations

import json
import math
import os
import pathlib

from jaxfusion.core.models import (
    ForouherGaussian,
    LeeSonarModel,
    Nav2RangeModel,
    SensorModel,
    TextbookModel,
    check_model,
)
from jaxfusion.io.atomic import atomic_bytes

FORMAT = "jaxfusion.calibration"
VERSION = 1
MODEL_TYPES = {"ForouherGaussian": ForouherGaussian, "LeeSonarModel": LeeSonarModel,
               "TextbookModel": TextbookModel, "Nav2RangeModel": Nav2RangeModel}


def model_to_params(model: SensorModel) -> dict:
    """``{"type": ..., "params": {...}}`` of a model's array fields (host floats)."""
    name = type(model).__name__
    if name not in MODEL_TYPES:
        raise ValueError(f"model must be one of {sorted(MODEL_TYPES)}, got {name}")
    fields = [f for f in model.__dataclass_fields__]
    return {"type": name, "params": {f: float(getattr(model, f)) for f in fields}}


def save_params(path, params: dict) -> pathlib.Path:
    """Write ``params`` (a dict in the layout above; ``format``/``version`` are added) to
    ``path`` atomically.  Non-finite floats are written as ``null``.

    Raises:
        ValueError: when ``params`` does not pass :func:`validate_params`.
    """
    p = pathlib.Path(path)
    doc = {"format": FORMAT, "version": VERSION, **{k: v for k, v in params.items() if k not in ("format", "version")}}
    doc = _clean(doc)
    validate_params(doc, str(p))
    atomic_bytes(p, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode())
    return p


def _clean(v):
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:
        return _clean(v.item())
    if hasattr(v, "tolist"):
        return _clean(v.tolist())
    return v


def load_params(path) -> dict:
    """Read and check a calibration file.

    Raises:
        ValueError: naming the file and the place: ``"<file>: line 3 column 5: ..."`` for
            malformed JSON, ``"<file>: at inverse_model.params.sigma_r: ..."`` for a bad value.
            A file that is not UTF-8 names the line and the byte.
        FileNotFoundError: when the file does not exist.
    """
    from jaxfusion._validate import read_json_object

    p = pathlib.Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such params file")
    doc = read_json_object(p, "params file")
    validate_params(doc, str(p))
    return doc


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an int past the float range (JSON allows any number of digits)
        return False


def _num(doc_name, place, v, *, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
        raise ValueError(f"{doc_name}: at {place}: must be a finite number, got {v!r}")
    if positive and float(v) <= 0:
        raise ValueError(f"{doc_name}: at {place}: must be > 0, got {v!r}")
    return float(v)


def _check_inverse(name, place, inv):
    if not isinstance(inv, dict):
        raise ValueError(f"{name}: at {place}: must be an object")
    t = inv.get("type")
    if not isinstance(t, str) or t not in MODEL_TYPES:
        raise ValueError(f"{name}: at {place}.type: must be one of {sorted(MODEL_TYPES)}, got {t!r}")
    ps = inv.get("params", {})
    if not isinstance(ps, dict):
        raise ValueError(f"{name}: at {place}.params: must be an object")
    fields = MODEL_TYPES[t].__dataclass_fields__
    for k, v in ps.items():
        if k not in fields:
            raise ValueError(f"{name}: at {place}.params.{k}: {t} has no parameter {k!r}")
        _num(name, f"{place}.params.{k}", v)
    try:
        check_model(MODEL_TYPES[t](**ps))
    except ValueError as e:
        raise ValueError(f"{name}: at {place}.params: {e}") from None


def _check_fov(name, place, v):
    f = _num(name, place, v, positive=True)
    if f >= math.pi:
        raise ValueError(f"{name}: at {place}: must lie in (0, pi) rad, got {f!r}")


def validate_params(doc, name: str = "<params>") -> dict:
    """Check the layout of a calibration dict (see the module docs); returns it.

    Raises:
        ValueError: ``"<name>: at <key path>: <problem>"``.
    """
    if not isinstance(doc, dict):
        raise ValueError(f"{name}: at top level: must be a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise ValueError(f"{name}: at format: must be {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != VERSION:
        raise ValueError(f"{name}: at version: must be {VERSION}, got {doc.get('version')!r}")
    if doc.get("inverse_model") is not None:
        _check_inverse(name, "inverse_model", doc["inverse_model"])
    if "fov" in doc and doc["fov"] is not None:
        _check_fov(name, "fov", doc["fov"])
    sensors = doc.get("sensors")
    if sensors is not None:
        if not isinstance(sensors, dict) or not sensors:
            raise ValueError(f"{name}: at sensors: must be a non-empty object of sensor id -> "
                             "{{fov, inverse_model}}")
        types = set()
        for sid, entry in sensors.items():
            if not isinstance(entry, dict) or not isinstance(entry.get("inverse_model"), dict):
                raise ValueError(f"{name}: at sensors.{sid}: must be an object with an inverse_model")
            _check_inverse(name, f"sensors.{sid}.inverse_model", entry["inverse_model"])
            types.add(entry["inverse_model"].get("type"))
            if entry.get("fov") is not None:
                _check_fov(name, f"sensors.{sid}.fov", entry["fov"])
        if len(types) > 1:
            raise ValueError(f"{name}: at sensors: every sensor's inverse model must be of one type (the mapper "
                             f"maps all beams with one kind of model), got {sorted(types)}")
    rm = doc.get("range_model")
    if rm is not None:
        if not isinstance(rm, dict) or not isinstance(rm.get("sensors"), list):
            raise ValueError(f"{name}: at range_model.sensors: must be a list of objects")
        for i, s in enumerate(rm["sensors"]):
            if not isinstance(s, dict):
                raise ValueError(f"{name}: at range_model.sensors[{i}]: must be an object")
            for k, v in s.items():
                if v is not None:
                    _num(name, f"range_model.sensors[{i}].{k}", v)
    uw = doc.get("underwater")
    if uw is not None:
        if not isinstance(uw, dict):
            raise ValueError(f"{name}: at underwater: must be an object")
        if "absorption_db_per_m" in uw:
            a = _num(name, "underwater.absorption_db_per_m", uw["absorption_db_per_m"])
            if a < 0:
                raise ValueError(f"{name}: at underwater.absorption_db_per_m: must be >= 0, got {a!r}")
        refl = uw.get("reflection")
        if refl is not None:
            if not isinstance(refl, dict):
                raise ValueError(f"{name}: at underwater.reflection: must be an object of bottom material -> "
                                 f"reflection coefficient, got {refl!r}")
            for k, v in refl.items():
                c = _num(name, f"underwater.reflection.{k}", v)
                if not -1.0 <= c <= 1.0:
                    raise ValueError(f"{name}: at underwater.reflection.{k}: a reflection coefficient lies in "
                                     f"[-1, 1], got {v!r}")
    return doc


def _as_doc(params) -> dict:
    if isinstance(params, (str, os.PathLike)):
        return load_params(params)
    return validate_params(params)


def model_from_params(params) -> SensorModel:
    """The :class:`jaxfusion.SensorModel` of a calibration (a loaded dict or a path).

    Raises:
        ValueError: when the calibration holds no ``inverse_model`` (or is malformed).
    """
    doc = _as_doc(params)
    inv = doc.get("inverse_model")
    if inv is None:
        where = f"{params}: " if isinstance(params, (str, os.PathLike)) else ""
        raise ValueError(f"{where}params hold no inverse_model")
    return check_model(MODEL_TYPES[inv["type"]](**inv.get("params", {})))


def fusion_kwargs(params) -> dict:
    """Keyword arguments of :func:`jaxfusion.fusion_params` from a calibration: ``model`` and,
    when the file has a ``fov``, ``max_fov`` (the beams must be built with ``beam_fov``)."""
    doc = _as_doc(params)
    out = {"model": model_from_params(doc)}
    if doc.get("fov") is not None:
        out["max_fov"] = float(doc["fov"])
    return out


def sensor_models(params) -> dict:
    """``{sensor id: (model, fov or None)}`` of a calibration's per-sensor section
    (``sensors``, as ``calibrate ultrasound LOG --reference REF`` writes it); ``{}`` without one.

    Raises:
        ValueError: for a malformed file (see :func:`load_params`).
    """
    doc = _as_doc(params)
    out = {}
    for sid, entry in (doc.get("sensors") or {}).items():
        inv = entry["inverse_model"]
        fov = entry.get("fov")
        out[str(sid)] = (check_model(MODEL_TYPES[inv["type"]](**inv.get("params", {}))),
                         None if fov is None else float(fov))
    return out


def beam_fov(params, default: float) -> float:
    """The calibrated beam opening angle (rad), or ``default`` when the file has none."""
    doc = _as_doc(params)
    return float(doc["fov"]) if doc.get("fov") is not None else float(default)


__all__ = ["FORMAT", "VERSION", "MODEL_TYPES", "model_to_params", "save_params", "load_params",
           "validate_params", "model_from_params", "fusion_kwargs", "beam_fov", "sensor_models"]
