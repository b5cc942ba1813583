"""Shared by every test folder: the repository on sys.path (so the tests import the package
from any folder, installed or not), the real-data fixture, and the markers given by folder.

Where tests go (README, Development): tests/unit (pure, fast), tests/flights (simulated flights
through the frontends and estimators), tests/real (the real course flight, ``rob6213``),
tests/system (the command line, subprocesses, notebooks); tests/bench holds the bench_*.py
scripts (run by hand, never collected). Markers (pyproject.toml): ``slow`` (more than ~2 s),
``real`` (reads ../shared/data), ``system`` (runs the CLI or subprocesses); ``real`` and
``system`` are given here to every test of their folder, and per test elsewhere.
"""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TESTS = ROOT / "tests"
SHARED_DATA = ROOT.parent / "shared" / "data" / "rob6213"
FOLDER_MARKERS = {"real": "real", "system": "system"}


@pytest.hookimpl(tryfirst=True)   # before ``-m`` deselects by marker
def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.is_relative_to(TESTS):
            marker = FOLDER_MARKERS.get(item.path.relative_to(TESTS).parts[0])
            if marker:
                item.add_marker(marker)


@pytest.fixture(scope="session")
def rob6213():
    """The real course flight in ../shared/data/rob6213 (read in place, never copied)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA
