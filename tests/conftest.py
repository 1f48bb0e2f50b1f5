"""Test configuration: strict promotion as optimistix runs its tests, warnings are errors
(set in pyproject.toml), fixed seeds, and a fixture for the shared real recordings."""

import os
import pathlib
import shutil
import tempfile

import jax
import pytest
from hypothesis import settings

# property tests draw the same examples on every run (fixed seeds), as CI must be repeatable
settings.register_profile("jaxfusion", derandomize=True, print_blob=True)
settings.load_profile("jaxfusion")

# One persistent compilation cache for the whole run, shared by the xdist workers and by the
# CLI processes the end-to-end tests start: most of the suite's time is XLA compiling, and many
# files compile the same kernels at the same shapes (the fusion step of a scenario's grid, the
# terrain update, the calibration's fits). The folder is new for each run (keyed by the pytest
# process: xdist's controller, the parent of its workers), so every run starts cold as CI does,
# and it is removed at the end; the CLI's own default (~/.cache) is never touched.
# JAXFUSION_TEST_XLA_CACHE=off runs the suite without it; a test that sets JAXFUSION_CACHE_DIR
# itself keeps its own folder.
_RUN = os.getppid() if os.environ.get("PYTEST_XDIST_WORKER") else os.getpid()
_TEST_CACHE = (None if os.environ.get("JAXFUSION_TEST_XLA_CACHE", "on").strip().lower() in ("off", "0", "no")
               else pathlib.Path(tempfile.gettempdir()) / f"jaxfusion-test-xla-{_RUN}")
if _TEST_CACHE is None:
    os.environ.setdefault("JAXFUSION_CACHE_DIR", "off")
else:
    os.environ.setdefault("JAXFUSION_CACHE_DIR", str(_TEST_CACHE))
    from jaxfusion.cache import enable_compilation_cache

    enable_compilation_cache(quiet=True)  # where JAXFUSION_CACHE_DIR says ("off": none)

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

DATA = pathlib.Path(os.environ.get("JAXFUSION_DATA",
                                   pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data():
    """Path to ``../shared/data``; skips the test with a reason where that folder is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real recordings not available: {DATA} is absent")
    return DATA.resolve()


def pytest_collection_modifyitems(config, items):
    """Everything under ``tests/integration`` is an end-to-end run: it carries the ``slow``
    marker, so ``pytest -m "not slow"`` (``make test-fast``) leaves it out."""
    root = pathlib.Path(__file__).resolve().parent / "integration"
    for item in items:
        if root in pathlib.Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def column_grid():
    """A 3D grid of 2 x 2 columns at 0.5 m (z centres -0.75, -0.25, 0.25, 0.75) and its log-odds:
    two occupied cells in column (0, 0) and one weak one (0.5) in column (1, 1)."""
    import numpy as np

    import jaxfusion as jf

    g = jf.make_grid((0.0, 0.0, -1.0), 0.5, (4, 2, 2))
    L = np.full(g.shape, -1.0, np.float32)
    L[1, 0, 0] = 2.0
    L[0, 0, 0] = 3.0
    L[0, 1, 1] = 0.5
    return g, L


def pytest_unconfigure(config):
    """The run's compilation cache goes when the run ends (by the xdist controller, or by a
    run without workers)."""
    if _TEST_CACHE is not None and not hasattr(config, "workerinput"):
        shutil.rmtree(_TEST_CACHE, ignore_errors=True)
