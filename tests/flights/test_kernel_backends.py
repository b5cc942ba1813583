"""The two implementations of the frontends' kernels (frontends.core.backend: numpy by default,
numba with the [fast] extra) give the same frames on whole flights -- rendered images with given
corners, wrong ids (the consensus over tags), a distorted camera, tags detected in the images --
and the switch between them behaves: numpy unless asked, numba refused with what to install
when it is absent, the environment variable read once at start-up."""
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from frontends.core import backend
from frontends.core.flight import Tags
from frontends.core.geometry import pose_error
from frontends.pipeline import FramePipeline, warm_up
from graph.config import Config

needs_numba = pytest.mark.skipif(not backend.numba_available(), reason="numba not installed")
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def restore():
    before = backend.active()
    yield
    backend.select(before)


@pytest.mark.slow
def test_numpy_is_the_default_and_the_switch_says_what_it_chose(restore):
    assert backend.select("numpy") == "numpy" and backend.active() == "numpy"   # unset: numpy (below)
    from frontends.flow import kernels as flow_numpy
    assert backend.flow.ransac_batch is flow_numpy.ransac_batch
    assert backend.select("auto") == ("numba" if backend.numba_available() else "numpy")
    with pytest.raises(ValueError, match="numpy, numba, auto"):
        backend.select("fortran")


def test_numba_absent_is_refused_with_what_to_install(monkeypatch, restore):
    monkeypatch.setattr(backend, "numba_available", lambda: False)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[fast\]'"):
        backend.select("numba")
    assert backend.select("auto") == "numpy"


@pytest.mark.slow
@pytest.mark.system
@pytest.mark.parametrize("value, impl, note", [
    ("", "numpy", ""),
    ("bogus", "numpy", "not one of numpy, numba, auto"),
    pytest.param("numba", "numba", "", marks=needs_numba),
    pytest.param("AUTO", "numba", "", marks=needs_numba),
])
def test_the_environment_variable_picks_at_start_up(value, impl, note):
    code = "from frontends.core import backend; print(backend.active()); print(backend.environment_note)"
    env = {**os.environ, "TAGSMOOTH_KERNELS": value}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[0] == impl
    assert note in out[1] and (bool(note) == bool(out[1]))
    assert "numba" not in subprocess.run(
        [sys.executable, "-c", "import sys, frontends.pipeline; print(sorted(m for m in sys.modules if 'numba' in m))"],
        cwd=ROOT, env={**os.environ, "TAGSMOOTH_KERNELS": "numpy"}, capture_output=True, text=True,
        check=True).stdout.replace("kernels_numba", "")


def _frames(flight, impl, **kw):
    backend.select(impl)
    return list(FramePipeline(flight, Config(), **kw).frames())


def _assert_same(fa, fb):
    """Frame by frame: the same measurements, to rounding (sums run in another order)."""
    assert len(fa) == len(fb)
    n = 0
    for a, b in zip(fa, fb):
        assert (a.tag_pose is None) == (b.tag_pose is None), a.k
        if a.tag_pose is not None:
            n += 1
            assert np.abs(pose_error(a.tag_pose.T_world_body, b.tag_pose.T_world_body)).max() < 1e-10
            np.testing.assert_allclose(a.tag_pose.cov, b.tag_pose.cov, rtol=1e-8, atol=1e-9 * np.abs(b.tag_pose.cov).max())
            assert a.tag_pose.tag_ids == b.tag_pose.tag_ids and a.tag_pose.n_rejected == b.tag_pose.n_rejected
        assert (a.twist is None) == (b.twist is None), a.k
        if a.twist is not None:
            np.testing.assert_allclose(np.r_[a.twist.omega_body, a.twist.v_body], np.r_[b.twist.omega_body, b.twist.v_body],
                                       atol=1e-9)
            np.testing.assert_allclose(a.twist.cov, b.twist.cov, rtol=1e-7, atol=1e-9 * np.abs(b.twist.cov).max())
            assert a.twist.n_inliers == b.twist.n_inliers
        assert [s.kind for s in a.skipped] == [s.kind for s in b.skipped]
    return n


@pytest.fixture(scope="module")
def rendered():
    from frontends.sim import trajectory
    from frontends.sim.simulate import SimOptions, simulate
    return simulate(trajectory.figure_eight(duration=4.0), opts=SimOptions(seed=3, wrong_id_rate=0.05))


@needs_numba
@pytest.mark.slow
def test_numpy_and_numba_give_the_same_frames(rendered, restore):
    backend.select("numba")
    warm_up(rendered.calib, Config())
    n = _assert_same(_frames(rendered, "numpy"), _frames(rendered, "numba"))
    assert n > 0.9 * len(rendered)
    # tags detected in the images instead of the given corners
    stripped = replace(rendered, tags=[Tags.empty() for _ in rendered.tags])
    short = stripped.subset(np.arange(60))
    assert _assert_same(_frames(short, "numpy"), _frames(short, "numba")) > 50


@needs_numba
@pytest.mark.slow
def test_numpy_and_numba_agree_with_a_distorted_camera(rendered, restore):
    from frontends.core.calib import resolve
    calib = resolve(rendered.calib, [("test", {"camera": {"dist": [-0.05, 0.01, 0.0, 0.0, 0.0]}})])
    assert calib.camera.has_distortion
    fl = replace(rendered.subset(np.arange(80)), calib=calib)
    assert _assert_same(_frames(fl, "numpy"), _frames(fl, "numba")) > 40
