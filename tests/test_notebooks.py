"""The notebooks execute, show what they promise, and stay thin: they define nothing of their own
(DESIGN.md: notebooks import the package) and are stored without outputs.

Each notebook runs once per session in a kernel of *this* interpreter: a temporary kernelspec
named python3 whose argv is ``sys.executable``, put first on JUPYTER_PATH (an installed python3
kernel of another environment would otherwise win); every execution also asks the kernel for its
``sys.executable`` and ``sys.prefix`` and the tests compare them with ours.

Also here: the helpers the notebooks call (``graph.evaluation.rmse_windows``,
``comparison``, ``metrics_table``) against independent computations.
"""
import ast
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from frontends.core.flight import Truth  # noqa: E402
from frontends.core.geometry import so3_exp  # noqa: E402
from graph.estimators.base import TrajectoryEstimate  # noqa: E402
from graph.evaluation import metrics as evaluate  # noqa: E402
from graph.evaluation.errors import errors  # noqa: E402
from graph.evaluation.metrics import metrics  # noqa: E402
from graph.outputs import plots  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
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

@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_in_this_interpreter(executed, name):
    nb, exe, prefix = executed(name)
    assert errors_of(nb) == []
    assert os.path.abspath(exe) == os.path.abspath(sys.executable)
    assert os.path.abspath(prefix) == os.path.abspath(sys.prefix)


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


# ---------------------------------------------------------------------------------------------
# the helpers in graph/plots.py that the notebooks call

def _truth(n=300):
    t = np.linspace(0.0, 3.0, n)
    p = np.column_stack([np.sin(t), np.cos(t), 1 + 0.1 * t])
    R = so3_exp(np.column_stack([0.1 * t, 0 * t, 0.3 * t]))
    v = np.column_stack([np.cos(t), -np.sin(t), 0.1 * np.ones(n)])
    return Truth(t, p, R, v)


def _estimate(tr, name, dp, ang, dv):
    """tr offset by per-frame world position dp (N, 3), rotation angle ang (N,) about body z,
    velocity dv (N, 3)."""
    R = tr.R_world_body @ so3_exp(np.column_stack([0 * ang, 0 * ang, ang]))
    return TrajectoryEstimate(name, tr.t, tr.p_world_body + dp, R, tr.v_world + dv)


def test_rmse_windows_match_a_direct_computation():
    tr = _truth()
    rng = np.random.default_rng(1)
    dp, ang, dv = rng.normal(0, 0.01, (300, 3)), rng.normal(0, 0.01, 300), rng.normal(0, 0.05, (300, 3))
    est = _estimate(tr, "a", dp, ang, dv)
    est.p_world_body[40:50] = np.nan           # frames without an estimate are left out
    err = errors(est, tr)
    t0, per = evaluate.rmse_windows({"a": err}, width_s=0.5)
    assert len(t0) == 7 and per["a"].shape == (7, 3)       # 3 s in 0.5 s windows, the last holds t = 3
    w = np.floor((tr.t - tr.t[0]) / 0.5).astype(int)
    for i in range(7):
        sel = (w == i) & err.both
        assert per["a"][i, 0] == pytest.approx(np.sqrt(np.mean(np.sum(dp[sel] ** 2, axis=1))))
        assert per["a"][i, 1] == pytest.approx(np.degrees(np.sqrt(np.mean(ang[sel] ** 2))), rel=1e-6)
        assert per["a"][i, 2] == pytest.approx(np.sqrt(np.mean(np.sum(dv[sel] ** 2, axis=1))))


def test_comparison_reads_the_ratios_off_the_metrics():
    tr = _truth()
    n = len(tr)
    rng = np.random.default_rng(2)
    base = rng.normal(0, 0.01, (n, 3)), rng.normal(0, 0.01, n), rng.normal(0, 0.05, (n, 3))
    # the smoother: half the filter's error on the first 120 frames, 1.5 x beyond; the online
    # smoother: 0.8 x the filter everywhere
    f = np.where(np.arange(n) < 120, 0.5, 1.5)
    ests = {"ekf": _estimate(tr, "ekf", *base),
            "smoother_online": _estimate(tr, "smoother_online", *(0.8 * b for b in base)),
            "smoother": _estimate(tr, "smoother", base[0] * f[:, None], base[1] * f, base[2] * f[:, None])}
    errs = {k: errors(e, tr) for k, e in ests.items()}
    m = {"estimates": {k: metrics(e, tr, errs[k]) for k, e in ests.items()}}
    c = evaluate.comparison(m, errs, width_s=1.0)
    keys = {"position": "position_rmse_m", "rotation": "rotation_rmse_deg", "velocity": "velocity_rmse_mps"}
    for q, key in keys.items():
        e = m["estimates"]
        assert c["ratio"][q] == pytest.approx(e["ekf"][key] / e["smoother"][key])
        assert c["model"][q] == pytest.approx(1 / 0.8, rel=1e-3)
        assert c["ratio"][q] == pytest.approx(c["model"][q] * c["hindsight"][q])
        assert c["frames_better"][q] == pytest.approx(120 / n)
        assert c["best_window"][q][1] == pytest.approx(2.0, rel=1e-6)      # first window: 1 / 0.5
        assert c["worst_window"][q][1] == pytest.approx(1 / 1.5, rel=1e-6)
    text = evaluate.comparison_text(c, "x")
    assert f"{c['ratio']['velocity']:.2f}x" in text
    table = plots.metrics_table(m)
    assert all(re.search(rf"^{k}\s", table, re.M) for k in ests)
    assert f"{1e3 * m['estimates']['smoother']['position_rmse_m']:.2f}" in table       # mm, the README's unit
