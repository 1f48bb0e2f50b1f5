"""Importing jaxfusion asks XLA for 512-bit vectors on AVX-512 CPUs, unless told otherwise."""

import os
import subprocess
import sys

import pytest

from jaxfusion._xla_flags import FLAG, _has_avx512

PROBE = "import os, jaxfusion; print(os.environ.get('XLA_FLAGS', '')); print(jaxfusion._xla_flags.VECTOR_WIDTH)"


def _probe(**env):
    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXFUSION_CPU_VECTOR_WIDTH")}
    e.update(env)
    out = subprocess.run([sys.executable, "-c", PROBE], env=e, capture_output=True, text=True, timeout=120)
    return out


def test_import_sets_the_vector_width_flag_only_where_the_cpu_has_avx512():
    flags, width = _probe().stdout.splitlines()
    if _has_avx512():
        assert f"{FLAG}=512" in flags and width == "512"
    else:
        assert FLAG not in flags and width == "None"


def test_import_keeps_the_users_own_flag_and_the_256_opt_out():
    flags, width = _probe(XLA_FLAGS=f"{FLAG}=256").stdout.splitlines()
    assert flags == f"{FLAG}=256" and width == "None"
    flags, width = _probe(JAXFUSION_CPU_VECTOR_WIDTH="256").stdout.splitlines()
    assert FLAG not in flags and width == "256"
    flags, width = _probe(JAXFUSION_CPU_VECTOR_WIDTH="512", XLA_FLAGS="--xla_cpu_enable_fast_math=false").stdout.splitlines()
    assert flags == f"--xla_cpu_enable_fast_math=false {FLAG}=512" and width == "512"


def test_import_rejects_a_bad_vector_width(monkeypatch):
    from jaxfusion import _xla_flags
    monkeypatch.setenv("JAXFUSION_CPU_VECTOR_WIDTH", "128")
    with pytest.raises(ValueError, match="JAXFUSION_CPU_VECTOR_WIDTH must be 256 or 512, got '128'"):
        _xla_flags._apply()
    assert _probe(JAXFUSION_CPU_VECTOR_WIDTH="128").returncode != 0
