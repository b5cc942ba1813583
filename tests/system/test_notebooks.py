"""The notebooks execute, show what they promise, and stay thin: they define nothing of their own
(DESIGN.md: notebooks import the package) and are stored without outputs.

Each notebook runs once per session in a kernel of *this* interpreter: a temporary kernelspec
named python3 whose argv is ``sys.executable``, put first on JUPYTER_PATH (an installed python3
kernel of another environment would otherwise win); every execution also asks the kernel for its
``sys.executable`` and ``sys.prefix`` and the tests compare them with ours.

The helpers the notebooks call (``graph.evaluation.rmse_windows``, ``comparison``,
``metrics_table``) against independent computations: tests/unit/test_comparison.py.
"""
import ast
import json
import os
import re
import sys

import numpy as np
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from tests.conftest import ROOT  # noqa: E402

NB_DIR = ROOT / "notebooks"
NOTEBOOKS = ("tour.ipynb", "frontends.ipynb")
CELL_TIMEOUT_S = 300
PROBE = "import sys; print('KERNEL', sys.executable, sys.prefix, sep='|')"


@pytest.fixture(scope="session")
def kernel_env(tmp_path_factory):
    """JUPYTER_PATH with a python3 kernelspec running sys.executable; PYTHONPATH with the
    repository (as tests/conftest.py gives the test process)."""
    d = tmp_path_factory.mktemp("jupyter")
    spec = d / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (tests)", "language": "python"}))
    old = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "PYTHONPATH")}
    os.environ["JUPYTER_PATH"] = os.pathsep.join([str(d)] + ([old["JUPYTER_PATH"]] if old["JUPYTER_PATH"] else []))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([old["PYTHONPATH"]] if old["PYTHONPATH"] else []))
    yield d
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def execute(nb):
    """Run nb (with the kernel probe appended) in notebooks/ -> (nb, kernel executable, prefix)."""
    nb.cells.append(nbformat.v4.new_code_cell(PROBE))
    nbclient.NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(NB_DIR)}}).execute()
    probe = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    _, exe, prefix = probe.strip().split("|")
    return nb, exe, prefix


@pytest.fixture(scope="session")
def executed(kernel_env):
    """name -> (executed notebook, kernel executable, kernel prefix); each notebook runs once."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = execute(nbformat.read(NB_DIR / name, as_version=4))
        return cache[name]
    return get


def text_of(nb) -> str:
    """All stream and text/plain outputs of the code cells."""
    out = []
    for c in nb.cells:
        for o in c.get("outputs", ()):
            out.append(o.get("text", "") or o.get("data", {}).get("text/plain", ""))
    return "\n".join(out)


def n_images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", ()))


def errors_of(nb) -> list:
    return [f"{o.ename}: {o.evalue}" for c in nb.cells for o in c.get("outputs", ()) if o.output_type == "error"]


# ---------------------------------------------------------------------------------------------
# static checks: nothing defined, no stored outputs

def code_cells(name):
    return [c for c in nbformat.read(NB_DIR / name, as_version=4).cells if c.cell_type == "code"]


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_defines_no_function_or_class(name):
    for cell in code_cells(name):
        src = "\n".join(line for line in cell.source.splitlines() if not line.lstrip().startswith(("%", "!")))
        tree = ast.parse(src)
        defined = [type(n).__name__ for n in ast.walk(tree)
                   if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda))]
        assert not defined, f"{name}: a cell defines {defined}:\n{cell.source}"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_stored_without_outputs(name):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: stored with outputs"
    assert (NB_DIR / name).stat().st_size < 40_000


# ---------------------------------------------------------------------------------------------
# execution

@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_in_this_interpreter(executed, name):
    nb, exe, prefix = executed(name)
    assert errors_of(nb) == []
    assert os.path.abspath(exe) == os.path.abspath(sys.executable)
    assert os.path.abspath(prefix) == os.path.abspath(sys.prefix)


@pytest.mark.real
@pytest.mark.slow
def test_tour_shows_the_comparison(executed):
    nb, _, _ = executed("tour.ipynb")
    text = text_of(nb)
    # the metrics table: a row with three RMSEs and the NEES with its interval and verdict for every estimate
    for name in ("vision", "ekf", "smoother_online", "smoother"):
        rows = re.findall(rf"^{name}\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+) \[[\d.]+, [\d.]+\] "
                          rf"(?:consistent|overconfident|conservative)\s+(\d+)/(\d+)$", text, re.M)
        assert rows, f"no metrics row for {name}"
        assert all(np.isfinite(float(v)) for v in rows[0][:4])
    real = (ROOT.parent / "shared" / "data" / "rob6213" / "dataset1_vision.mat").is_file() \
        and not os.environ.get("TAGSMOOTH_ROB6213")
    # demo: states, top view, errors, NEES, windows; real flight: four more
    assert n_images(nb) >= (9 if real else 5)
    assert text.count("RMSE / offline smoother RMSE") == (2 if real else 1)
    if real:
        assert "dataset1_vision" in text
    # the reading is computed: its overall ratios equal model x hindsight as printed
    found = re.findall(r"offline smoother RMSE: position ([\d.]+)x.*\n.*position ([\d.]+)x.*\n.*position ([\d.]+)x", text)
    assert len(found) == (2 if real else 1)
    for total, model, hind in (map(float, g) for g in found):
        assert total == pytest.approx(model * hind, rel=0.02, abs=0.01)


@pytest.mark.slow
def test_tour_skips_the_real_flight_without_data(kernel_env, tmp_path, monkeypatch):
    """Only the setup cell and the real-flight cells, with the data folder pointed elsewhere."""
    monkeypatch.setenv("TAGSMOOTH_ROB6213", str(tmp_path / "absent"))
    nb = nbformat.read(NB_DIR / "tour.ipynb", as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    nb.cells = [code[0], nbformat.v4.new_code_cell("runs = {}")] + [
        c for c in code if "real-flight" in c.metadata.get("tags", ())]
    assert len(nb.cells) >= 4
    nb, _, _ = execute(nb)
    assert errors_of(nb) == []
    text = text_of(nb)
    assert "skipping the real flight" in text and str(tmp_path / "absent") in text
    assert n_images(nb) == 0


@pytest.mark.slow
def test_frontends_notebook_shows_every_stage(executed):
    nb, _, _ = executed("frontends.ipynb")
    text = text_of(nb)
    assert n_images(nb) >= 5          # reprojection, detection, flow, RANSAC, IMU
    for what in ("reprojection RMSE", "aruco found ids", "tracks survive", "injected outliers",
                 "error / sigma", "gyro residual / sigma"):
        assert what in text, what
    m = re.search(r"injected outliers (\d+): rejected (\d+); clean tracks rejected (\d+) of (\d+)", text)
    injected, caught, lost, clean = (int(x) for x in m.groups())
    assert injected > 0 and caught >= 0.8 * injected and lost <= 0.1 * clean
