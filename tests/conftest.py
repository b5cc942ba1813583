"""Shared by every test folder: the repository on sys.path (the tests import the package, and
each other's helpers as ``tests.<folder>.<module>``, from any folder, installed or not), the
real-data fixture, the markers given by folder, and the simulated flights built once per session.

Where tests go (README, Development): tests/unit (pure, fast), tests/flights (simulated flights
through the frontends and estimators), tests/real (the real course flight, ``rob6213``),
tests/system (the command line, subprocesses, notebooks); tests/bench holds the bench_*.py
scripts (run by hand, never collected). Markers (pyproject.toml): ``slow`` (more than ~0.3 s
here, or needs a module fixture that is), ``real`` (reads ../shared/data), ``system`` (runs the
CLI or subprocesses); ``real`` and ``system`` are given here to every test of their folder, and
per test elsewhere.
"""
import dataclasses
import os
import sys
from pathlib import Path

import pytest

# the figures of in-process runs drawn in the test's own process (tests/system/test_first_run.py
# checks the figure workers themselves): a test that calls main() should not spawn interpreters
os.environ.setdefault("TAGSMOOTH_FIGURE_WORKERS", "0")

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


# ---- simulated flights shared by the tests: each one built once per session ---------------------
@pytest.fixture(scope="session", autouse=True)
def demo_cache(tmp_path_factory):
    """The demo flight's cache for this session: XDG_CACHE_HOME points at a session folder, in this
    process and every process it starts (command lines, notebook kernels), so the demo flight is
    simulated once per session by this code, and the tests neither read nor write the user's
    cache (which checkouts of other code share, each regenerating it)."""
    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg-cache"))
    yield Path(os.environ["XDG_CACHE_HOME"])
    if old is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = old


@pytest.fixture
def demo_flight(demo_cache):
    """The demo flight (``frontends.sim.demo.demo_flight``: made once, then a copy per call)."""
    from frontends.sim import demo
    return demo.demo_flight()


def _once(made: dict, make, *args, **kw):
    key = repr(args) + repr(sorted(kw.items()))
    if key not in made:
        made[key] = make(*args, **kw)
    return made[key]


@pytest.fixture(scope="session")
def sim_flight():
    """``sim_flight(preset, duration, **options)``: ``frontends.sim.simulate``'s flight of a preset
    trajectory with ``SimOptions(**options)``, simulated once per session for each set of
    arguments. Each call returns a copy (``Flight.subset``): its lists (tags, images, skipped)
    and per-packet arrays are the caller's to change; the arrays they hold are shared."""
    from frontends.sim import trajectory
    from frontends.sim.simulate import SimOptions, simulate
    made = {}

    def get(preset, duration, **options):
        f = _once(made, lambda p, d, **o: simulate(trajectory.make(p, duration=d), opts=SimOptions(**o)),
                  preset, duration, **options)
        return f.subset(range(len(f)))
    return get


@pytest.fixture(scope="session")
def sim_frames():
    """``sim_frames(preset, duration, **kw)``: ``frontends.sim.frames.simulate_frames`` of a preset
    trajectory, made once per session for each set of arguments; each call returns its own list
    of the (frozen) frames."""
    from frontends.sim import trajectory
    from frontends.sim.frames import simulate_frames
    made = {}

    def get(preset, duration, **kw):
        s = _once(made, lambda p, d, **k: simulate_frames(trajectory.make(p, duration=d), **k), preset, duration, **kw)
        return dataclasses.replace(s, frames=list(s.frames))
    return get


@pytest.fixture(autouse=True)
def _kernels_as_they_were():
    """A test that selects the compiled kernels (the bench does) leaves the next test the ones it
    found (``frontends.core.backend``: numpy unless TAGSMOOTH_KERNELS says otherwise)."""
    from frontends.core import backend
    before = backend.active()
    yield
    if backend.active() != before and before:
        backend.select(before)
