"""Test configuration: strict promotion as optimistix runs its tests, warnings are errors
(set in pyproject.toml), fixed seeds, and a fixture for the shared real recordings."""

import json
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


# Seconds each test file took in one worker of a measured `make test` (tests/file_seconds.json).
# `make test` hands the files out longest first (`--dist loadfile --no-loadscope-reorder` and the
# order below), so the last files to run are short and neither worker waits long for the other
# at the end; xdist's own order (most tests first) can leave a file of one or two minute-long
# end-to-end tests for last.  The figures set the order only, never what runs; a file they lack
# (a new one) goes first, as if it were the longest.  JAXFUSION_TEST_SECONDS=write updates the
# table with the files a run ran (the xdist controller sums each file's setup, call and teardown
# durations); the others keep their figures.
_SECONDS_FILE = pathlib.Path(__file__).resolve().parent / "file_seconds.json"


def _file_seconds() -> dict:
    try:
        return {k: float(v) for k, v in json.loads(_SECONDS_FILE.read_text())["seconds"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def pytest_collection_modifyitems(config, items):
    """Everything under ``tests/integration`` is an end-to-end run: it carries the ``slow``
    marker, so ``pytest -m "not slow"`` (``make test-fast``) leaves it out.  Files are ordered
    longest first (:data:`_SECONDS_FILE`), each file's tests in their own order."""
    root = pathlib.Path(__file__).resolve().parent / "integration"
    for item in items:
        if root in pathlib.Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.slow)
    seconds = _file_seconds()
    if seconds:
        new = max(seconds.values()) + 1.0
        first = {}
        for i, item in enumerate(items):
            first.setdefault(item.nodeid.split("::", 1)[0], i)
        items.sort(key=lambda it: (-seconds.get(it.nodeid.split("::", 1)[0], new), first[it.nodeid.split("::", 1)[0]]))


_SPENT: dict = {}


def pytest_runtest_logreport(report):
    if os.environ.get("JAXFUSION_TEST_SECONDS") == "write":
        f = report.nodeid.split("::", 1)[0]
        _SPENT[f] = _SPENT.get(f, 0.0) + float(report.duration)


def pytest_sessionfinish(session, exitstatus):
    if os.environ.get("JAXFUSION_TEST_SECONDS") == "write" and _SPENT and not hasattr(session.config, "workerinput"):
        from jaxfusion.io.atomic import atomic_bytes

        table = {"about": "seconds per test file in one worker of `make test` (2 workers, 2 cores); only the "
                          "order in which the files run depends on it (tests/conftest.py)",
                 "seconds": dict(sorted({**_file_seconds(), **{k: round(v, 1) for k, v in _SPENT.items()}}.items()))}
        atomic_bytes(_SECONDS_FILE, (json.dumps(table, indent=1) + "\n").encode())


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
