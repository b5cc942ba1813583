"""What drawing the report's figures imports (issue 16): no pyplot, and in a figure worker, which
unpickles its jobs (graph.outputs.report.figure_jobs: plain data, graph.outputs.figdata) and
draws them, neither scipy nor OpenCV nor any project module but the figures' own; the plain data
draws the same pixels as the full objects."""
import pickle
import subprocess
import sys

import pytest

from graph.config import Config
from graph.outputs import figdata, plots
from graph.outputs.report import compute_metrics, figure_jobs
from graph.runner import run

WORKER = """
import pickle, sys
jobs = pickle.loads(sys.stdin.buffer.read())
from graph.outputs import plots
for name, fn, args in jobs:
    plots.png_bytes(getattr(plots, fn)(*args))
print(" ".join(sorted(m for m in sys.modules if m.split(".")[0] in ("scipy", "cv2", "frontends", "graph")
                      or m == "matplotlib.pyplot")))
"""


@pytest.fixture(scope="module")
def run_and_jobs(sim_flight):
    config = Config()
    result = run(sim_flight("figure8", 2.0, images=False, seed=4), config)
    _, errs, _ = compute_metrics(result, config)
    return result, errs, figure_jobs(result, errs)


def test_a_figure_worker_imports_neither_scipy_nor_opencv_nor_pyplot(run_and_jobs):
    _, _, jobs = run_and_jobs
    assert {name for name, _, _ in jobs} >= {"states.png", "errors_3sigma.png", "top_view.png", "nees.png"}
    out = subprocess.run([sys.executable, "-c", WORKER], input=pickle.dumps(jobs), capture_output=True,
                         check=True).stdout.decode().split()
    assert set(out) == {"graph", "graph.outputs", "graph.outputs.figdata", "graph.outputs.plots",
                        "graph.outputs.tables"}, out


def test_the_plain_data_draws_the_same_figures_as_the_full_objects(run_and_jobs):
    result, errs, _ = run_and_jobs
    full, plain = result.estimates, {n: figdata.trajectory(e) for n, e in result.estimates.items()}
    truth = result.flight.truth
    perr = {n: figdata.errors(e) for n, e in errs.items()}
    pairs = [(plots.states(full, truth, "t"), plots.states(plain, figdata.truth(truth), "t")),
             (plots.errors_3sigma(errs, full), plots.errors_3sigma(perr, plain)),
             (plots.nees(errs), plots.nees(perr))]
    for a, b in pairs:
        assert plots.png_bytes(a) == plots.png_bytes(b)
