"""The helpers the notebooks call (graph.evaluation.metrics.rmse_windows, comparison,
comparison_text; graph.outputs.plots.metrics_table) against independent computations."""
import re

import numpy as np
import pytest

from frontends.core.flight import Truth
from frontends.core.geometry import so3_exp
from graph.estimators.base import TrajectoryEstimate
from graph.evaluation import metrics as evaluate
from graph.evaluation.errors import errors
from graph.evaluation.metrics import metrics
from graph.outputs import plots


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
