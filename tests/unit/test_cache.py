"""The persistent compilation cache's folder rules (jaxfusion.cache)."""

import os
import pathlib
import subprocess
import sys

import pytest

from jaxfusion.cache import ENV, cache_dir, enable_compilation_cache


@pytest.mark.parametrize("value", ["off", "OFF", "0", "false", "no", ""])
def test_the_cache_is_switched_off_by_its_variable(value):
    assert cache_dir({ENV: value}) is None
    assert cache_dir({ENV: value, "XDG_CACHE_HOME": "/tmp/x"}) is None


def test_the_variable_names_the_folder_and_xdg_is_the_default(tmp_path):
    assert cache_dir({ENV: str(tmp_path / "c")}) == tmp_path / "c"
    assert cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "jaxfusion" / "xla"
    assert cache_dir({}) == pathlib.Path.home() / ".cache" / "jaxfusion" / "xla"


def test_an_unwritable_folder_warns_and_leaves_the_cache_off(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert enable_compilation_cache(blocker / "sub") is None
    assert "no compilation cache" in capsys.readouterr().err
    assert enable_compilation_cache(blocker / "sub", quiet=True) is None
    assert capsys.readouterr().err == ""


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_the_cache_keeps_a_compiled_kernel_for_the_next_process(tmp_path):
    # a fresh process with the cache on writes the executables it compiled, the small ones too
    # (an eager add compiles in milliseconds; MIN_COMPILE_SECONDS = 0 keeps it); a second one
    # finds them (it writes nothing new) and computes the same result
    script = (
        "import jax, jax.numpy as jnp, numpy as np\n"
        "from jaxfusion.cache import enable_compilation_cache\n"
        "enable_compilation_cache()\n"
        "f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) ** 2))\n"
        "print(float(f(jnp.arange(1000.0))[-1]), int((jnp.arange(7) + 1)[-1]))\n"
    )
    env = dict(os.environ, **{ENV: str(tmp_path / "cache")})
    first = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    entries = [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert entries, "the first process wrote nothing to the cache"
    assert any(p.name.startswith("jit_add-") for p in entries), [p.name for p in entries]  # the small one too
    second = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-2000:]
    assert first.stdout == second.stdout
    assert sorted(p for p in (tmp_path / "cache").rglob("*") if p.is_file()) == sorted(entries)
    off = subprocess.run([sys.executable, "-c", script], env=dict(env, **{ENV: "off"}),
                         capture_output=True, text=True, timeout=300)
    assert off.returncode == 0 and off.stdout == first.stdout
