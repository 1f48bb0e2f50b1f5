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
