import os
import sys
from pathlib import Path

import pytest

# the figures of in-process runs drawn in the test's own process (tests/system/test_first_run.py
# checks the figure workers themselves): a test that calls main() should not spawn interpreters
os.environ.setdefault("TAGSMOOTH_FIGURE_WORKERS", "0")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED_DATA = ROOT.parent / "shared" / "data" / "rob6213"


@pytest.fixture(scope="session")
def rob6213():
    """The real course flight in ../shared/data/rob6213 (read in place, never copied)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _kernels_as_they_were():
    """A test that selects the compiled kernels (the bench does) leaves the next test the ones it
    found (``frontends.core.backend``: numpy unless TAGSMOOTH_KERNELS says otherwise)."""
    from frontends.core import backend
    before = backend.active()
    yield
    if backend.active() != before and before:
        backend.select(before)
