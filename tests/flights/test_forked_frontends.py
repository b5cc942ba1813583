"""The frontends in a forked process (``frontends.forked``): the same frames as in the caller's
process, bit for bit; the frontends' errors raised in the caller; no process left behind."""
import dataclasses
import multiprocessing as mp
import os
import signal

import numpy as np
import pytest

from frontends import forked
from frontends.core.errors import FlightError, UsageError
from frontends.pipeline import FramePipeline
from graph.config import Config
from graph import runner

pytestmark = pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="no fork on this platform")


def _same(a, b, path="frame"):
    """Two values equal to the bit, through dataclasses, tuples and arrays."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    else:
        assert a == b or (a != a and b != b), f"{path}: {a!r} != {b!r}"


@pytest.fixture(scope="module")
def flight(sim_flight):
    """4 s with rendered images (tags detected: ``use_detection`` True in the tests), an IMU."""
    return sim_flight("figure8", 4.0, seed=5)


@pytest.mark.slow
def test_forked_frames_are_the_in_process_frames_to_the_bit(flight):
    cfg = Config()
    here = FramePipeline(flight, cfg, use_detection=True)
    ref = list(here.frames())
    there = FramePipeline(flight, cfg, use_detection=True)
    got = list(forked.forked_frames(there))
    assert len(got) == len(ref) == len(flight)
    assert all(dt >= 0 for _, dt in got)
    for (f, _), g in zip(got, ref):
        _same(f, g, f"frame {g.k}")
    assert sum(f.tag_pose is not None for f, _ in got) > 0.9 * len(ref)
    assert sum(f.twist is not None for f, _ in got) > 0.9 * len(ref)
    # the pipeline reads as after its own frames(): the child's timings, counts and reasons
    assert {k: len(v) for k, v in there.timings.items()} == {k: len(v) for k, v in here.timings.items()}
    assert there.stats == here.stats and there.reasons == here.reasons
    assert not mp.active_children()


@pytest.mark.slow
def test_a_run_with_the_frontends_forked_gives_the_same_estimates(flight):
    a = runner.run(flight, Config(), mode="online", frontend_process=False)
    b = runner.run(flight, Config(), mode="online", frontend_process=True)
    assert list(a.estimates) == list(b.estimates)
    for name in a.estimates:
        x, y = a.estimates[name], b.estimates[name]
        np.testing.assert_array_equal(x.p_world_body, y.p_world_body, err_msg=name)
        np.testing.assert_array_equal(x.R_world_body, y.R_world_body, err_msg=name)
    assert set(a.frontend_timings) == set(b.frontend_timings)
    assert len(b.frontend_frame_s) == len(flight) and b.timing["frontends_s"] > 0
    assert not mp.active_children()


def _failing_pipeline(flight, k_fail, exc):
    pipe = FramePipeline(flight, Config())
    make = pipe._image_frame

    def frame(k, t, skipped):
        if k == k_fail:
            raise exc
        return make(k, t, skipped)
    pipe._image_frame = frame
    return pipe


def test_an_error_of_the_frontends_is_raised_in_the_caller_with_its_type_and_message(flight):
    pipe = _failing_pipeline(flight, 13, FlightError("flight.mat: packet 13: image: 0x0 pixels"))
    got = []
    with pytest.raises(FlightError, match="packet 13: image: 0x0 pixels"):
        for f, _ in forked.forked_frames(pipe):
            got.append(f.k)
    assert got == list(range(13))        # every frame before it, in order
    assert not mp.active_children()


class _NoRebuild(Exception):
    def __init__(self, a, b):                          # pickles, but its args do not rebuild it
        super().__init__(f"{a}-{b}")


@pytest.mark.parametrize("lock", [True, False])
def test_an_exception_that_does_not_pickle_still_reaches_the_caller(flight, lock):
    e = _NoRebuild(1, 2)
    if lock:
        e.lock = __import__("threading").Lock()        # does not pickle at all
    pipe = _failing_pipeline(flight, 2, e)
    with pytest.raises(RuntimeError, match="_NoRebuild: 1-2"):
        list(forked.forked_frames(pipe))
    assert not mp.active_children()


def test_closing_the_frames_early_ends_the_child(flight):
    gen = forked.forked_frames(FramePipeline(flight, Config()))
    next(gen)
    assert len(mp.active_children()) == 1
    gen.close()
    assert not mp.active_children()


def test_a_child_that_dies_without_a_word_is_an_error_not_a_hang(flight):
    pipe = FramePipeline(flight, Config())
    make = pipe._image_frame

    def frame(k, t, skipped):
        if k == 20:
            os.kill(os.getpid(), signal.SIGKILL)
        return make(k, t, skipped)
    pipe._image_frame = frame
    with pytest.raises(RuntimeError, match="frontends process ended without an answer"):
        list(forked.forked_frames(pipe))
    assert not mp.active_children()


def test_wanted_follows_the_environment_then_the_flight_and_the_machine(flight, monkeypatch):
    class Big:
        has_images = True

        def __len__(self):
            return forked.MIN_PACKETS
    monkeypatch.delenv("TAGSMOOTH_FRONTEND_PROCESS", raising=False)
    assert forked.wanted(Big(), cpus=2) and not forked.wanted(Big(), cpus=1)
    assert not forked.wanted(flight, cpus=2)             # 200 packets: not worth a process
    Big.has_images = False
    assert not forked.wanted(Big(), cpus=2)              # given corners only: the frontends are cheap
    monkeypatch.setenv("TAGSMOOTH_FRONTEND_PROCESS", "1")
    assert forked.wanted(flight, cpus=1)
    monkeypatch.setenv("TAGSMOOTH_FRONTEND_PROCESS", "0")
    assert not forked.wanted(Big(), cpus=8)
    monkeypatch.setenv("TAGSMOOTH_FRONTEND_PROCESS", "yes")
    with pytest.raises(UsageError, match="TAGSMOOTH_FRONTEND_PROCESS='yes': must be 0 or 1"):
        forked.wanted(flight)
