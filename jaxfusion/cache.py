"""JAX's persistent compilation cache for jaxfusion's command line and scripts.

Most of a short replay or ``terrain`` call is XLA compiling the same kernels as last time. The
cache keeps the compiled executables on disk, keyed by the program, its static shapes, the
device and the XLA flags, so a second call with the same shapes skips compilation.

Where it lives:

* ``JAXFUSION_CACHE_DIR=/some/folder``: there;
* ``JAXFUSION_CACHE_DIR=off`` (or ``0``, ``false``, ``no``, empty): no cache;
* unset: ``$XDG_CACHE_HOME/jaxfusion/xla`` (``~/.cache/jaxfusion/xla`` by default).

``jaxfusion`` (the CLI) turns it on at start; a program of your own calls
:func:`enable_compilation_cache` once, before its first ``jit`` call.  Importing jaxfusion never
changes JAX's configuration by itself.
"""

from __future__ import annotations

import os
import pathlib
import sys

ENV = "JAXFUSION_CACHE_DIR"
_OFF = {"off", "0", "false", "no", ""}
#: compilations shorter than this are not written.  0: every one is.  A call that maps also runs
#: about 50 small programs outside its jitted kernels (array set-up, conversions), each 30-50 ms
#: to compile on the 2-core AMD EPYC and 10-15 ms to read back.  At the 0.2 s threshold used
#: before, none was kept: `benchmarks/bench_cold_start.py`'s second replay took 11.9-12.4 s then
#: (the final merge also ran op by op) against 9.5-10.2 s now (18 Dec, quiet, alternating runs).
MIN_COMPILE_SECONDS = 0.0


def cache_dir(environ=None) -> pathlib.Path | None:
    """The folder :func:`enable_compilation_cache` uses, from ``JAXFUSION_CACHE_DIR`` (see the
    module docs); None when the cache is switched off."""
    env = os.environ if environ is None else environ
    v = env.get(ENV)
    if v is not None:
        return None if v.strip().lower() in _OFF else pathlib.Path(v).expanduser()
    base = env.get("XDG_CACHE_HOME") or str(pathlib.Path.home() / ".cache")
    return pathlib.Path(base) / "jaxfusion" / "xla"


def enable_compilation_cache(path=None, *, quiet: bool = False) -> pathlib.Path | None:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`cache_dir`).

    Returns:
        the folder in use, or None when the cache is off or the folder cannot be created (then
        a one-line warning goes to stderr unless ``quiet``, and jaxfusion compiles as usual).
    """
    import jax

    folder = cache_dir() if path is None else pathlib.Path(path).expanduser()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK):
            raise PermissionError(f"{folder} is not writable")
    except OSError as e:
        if not quiet:
            print(f"warning: no compilation cache ({e}); set {ENV}=off to silence this", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


__all__ = ["ENV", "MIN_COMPILE_SECONDS", "cache_dir", "enable_compilation_cache"]
