"""Test configuration: strict promotion as optimistix runs its tests, warnings are errors
(set in pyproject.toml), fixed seeds, and a fixture for the shared real recordings."""

import os
import pathlib

import jax
import pytest
from hypothesis import settings

# property tests draw the same examples on every run (fixed seeds), as CI must be repeatable
settings.register_profile("jaxfusion", derandomize=True, print_blob=True)
settings.load_profile("jaxfusion")

# the CLI turns on JAX's persistent compilation cache (jaxfusion.cache); in-process CLI tests
# must not point this test process's JAX at ~/.cache, so the suite runs without it unless a
# test sets the variable itself
os.environ.setdefault("JAXFUSION_CACHE_DIR", "off")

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
