"""Inputs shared by the system tests (every test of this folder is marked ``system`` by
tests/conftest.py)."""
import pytest

from frontends.sim.studentdata import write_studentdata


@pytest.fixture(scope="session")
def short_log(tmp_path_factory, sim_flight):
    """A 2 s course log (figure eight: IMU, Vicon, given corners, no images), written once per
    session: the input of the run-folder and interrupt tests (they check files, exit codes and
    signals, not the estimates)."""
    path = tmp_path_factory.mktemp("short-log") / "flight.mat"
    write_studentdata(sim_flight("figure8", 2.0, images=False, seed=4), path)
    return path


@pytest.fixture(scope="module")
def no_figures():
    """In-process runs without the report's figures (~2 s a run; they go through the same staging
    as every other file): ``pytestmark = pytest.mark.usefixtures("no_figures")`` in a module whose
    tests are about files, exit codes and messages. ``tagsmooth run`` processes still draw them."""
    import graph.outputs.report
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(graph.outputs.report, "figures_later", lambda result, errs, truth=None, **kw: dict)
        yield
