"""XLA flags the library sets for the CPU backend, before JAX starts it.

XLA's CPU backend vectorises with 256-bit registers by default.  On CPUs with AVX-512 the
per-cell loops of the ultrasound and sonar updates run 1.2-1.35 times faster when LLVM may use
512-bit ones.  Measured on the 2-core AMD EPYC, alternating runs:

* sonar-only replay of 64 one-minute logs: 5.23 / 5.11 s at 256 bits, 3.71 / 3.94 s at 512.

So importing :mod:`jaxfusion` adds ``--xla_cpu_prefer_vector_width=512`` to ``XLA_FLAGS`` when
the CPU has AVX-512.  This is skipped when the variable already names that flag, or when
``JAXFUSION_CPU_VECTOR_WIDTH`` is ``256``.  The flag only takes effect if JAX has not started
its CPU backend yet, that is, if :mod:`jaxfusion` is imported before any array is made.
(A ``compiler_options`` argument to ``jax.jit`` would not need that, but JAX refuses it on a
jitted function called inside another ``jit``.)  :data:`VECTOR_WIDTH` says what was asked for.
"""

from __future__ import annotations

import os

FLAG = "--xla_cpu_prefer_vector_width"


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split(":", 1)[1].split()
    except OSError:
        pass
    return False


def _apply() -> int | None:
    want = os.environ.get("JAXFUSION_CPU_VECTOR_WIDTH", "")
    if want not in ("", "256", "512"):
        raise ValueError(f"JAXFUSION_CPU_VECTOR_WIDTH must be 256 or 512, got {want!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return None  # the user chose
    width = int(want) if want else (512 if _has_avx512() else None)
    if width == 512:
        os.environ["XLA_FLAGS"] = f"{flags} {FLAG}=512".strip()
    return width


#: the vector width this import asked XLA for (None: XLA's default, or the user's own flag)
VECTOR_WIDTH = _apply()
