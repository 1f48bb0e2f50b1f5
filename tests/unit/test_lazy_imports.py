"""Importing jaxfusion starts no JAX: ``--help``, usage errors and ``inspect`` answer at once,
and every public name still imports on first use (``jaxfusion._lazy``)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _run(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; it prints one JSON line last."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_importing_jaxfusion_and_its_indoor_defaults_starts_no_jax():
    out = _run("import json, sys\nimport jaxfusion, jaxfusion.indoor.defaults as D, jaxfusion.viz.record\n"
               "print(json.dumps({'jax': 'jax' in sys.modules, 'threshold': D.THRESHOLD}))")
    assert out == {"jax": False, "threshold": 0.9}


@pytest.mark.parametrize("argv, code", [(["--help"], 0), (["replay", "--help"], 0), (["replay"], 2),
                                        (["inspect", "/nonexistent/x.rrd"], 3),
                                        (["export", "/nonexistent/x.map.npz", "--format", "costmap"], 3)])
def test_the_cli_answers_help_usage_errors_inspect_and_export_without_jax(argv, code):
    out = _run("import contextlib, io, json, sys\nfrom jaxfusion import cli\n"
               "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
               "    try:\n        rc = cli.main(" + repr(argv) + ")\n"
               "    except SystemExit as e:\n        rc = e.code\n"
               "print(json.dumps({'rc': rc, 'jax': 'jax' in sys.modules}))")
    assert out == {"rc": code, "jax": False}


def test_inspecting_a_real_recording_and_exporting_a_real_map_import_no_jax(tmp_path):
    import numpy as np

    from jaxfusion import make_grid, viz
    from jaxfusion.io.maps import save_map

    grid = make_grid((0.0, 0.0), 0.1, (8, 8))
    with viz.MapRecorder(tmp_path / "r.rrd", grid) as rec:  # a recording as replay writes one
        rec.set_time(0, 0.0)
        rec.log_maps(np.zeros((8, 8), np.uint8), np.full((8, 8), 255, np.uint8), np.full((8, 8), 0.5, np.float32))
    m = save_map(tmp_path / "m.map.npz", costmap=np.zeros((8, 8), np.uint8), origin=(0.0, 0.0), resolution=0.1)
    out = _run("import contextlib, io, json, sys\nfrom jaxfusion import cli\nbuf = io.StringIO()\n"
               "with contextlib.redirect_stdout(buf):\n"
               f"    a = cli.main(['inspect', {str(tmp_path / 'r.rrd')!r}])\n"
               f"    b = cli.main(['export', {str(m)!r}, '--format', 'costmap', '-o', {str(tmp_path / 'c')!r}])\n"
               "print(json.dumps({'rc': [a, b], 'loads': 'loads;' in buf.getvalue(), 'jax': 'jax' in sys.modules}))")
    assert out == {"rc": [0, 0], "loads": True, "jax": False}


def test_a_submodule_is_an_attribute_of_its_lazy_package():
    out = _run("import json, sys\nimport jaxfusion.indoor as I\nbefore = 'jaxfusion.indoor.forward' in sys.modules\n"
               "f = I.forward.forward_map\nprint(json.dumps({'before': before, 'after': 'jaxfusion.indoor.forward' in "
               "sys.modules}))")
    assert out == {"before": False, "after": True}


def test_every_public_name_imports_on_first_use_and_is_then_bound():
    import jaxfusion
    import jaxfusion.indoor
    import jaxfusion.viz

    for mod in (jaxfusion, jaxfusion.indoor, jaxfusion.viz):
        for name in mod.__all__:
            value = getattr(mod, name)
            assert vars(mod)[name] is value  # bound after the first access
        assert set(mod.__all__) <= set(dir(mod))
    from jaxfusion import step  # noqa: F401  the from-import form
    from jaxfusion.indoor.fusion import step as s2
    assert jaxfusion.step is s2 and jaxfusion.indoor.step is s2
    assert jaxfusion.indoor.preprocess.KNN_CAP > 0  # a submodule as an attribute
    with pytest.raises(AttributeError, match="module 'jaxfusion' has no attribute 'no_such_name'"):
        jaxfusion.no_such_name  # noqa: B018
