"""Smoke test of ``tagsmooth bench --quick`` (issue 6): it runs end to end through the CLI and
writes valid JSON with every figure the issue asks for. No timing asserts: speed lives in the
benchmark itself, on a shared machine the numbers are whatever the load makes them."""
import json
import math

import pytest

from graph.app.cli import main

pytestmark = pytest.mark.slow      # tagsmooth bench --quick and --lagged-only (6-33 s here)


def _finite_pos(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_bench_quick_writes_all_figures(tmp_path, capsys):
    assert main(["bench", "--quick", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    r = json.loads((tmp_path / "bench.json").read_text())
    # stdout: the short summary table, not the JSON (that goes to --out)
    assert "real-time factor" in printed and str(tmp_path / "bench.json") in printed
    assert len(printed.splitlines()) < 60 and not printed.lstrip().startswith("{")
    assert r["quick"] is True
    assert len(r["machine"]["load_before"]) == 3 and len(r["machine"]["load_after"]) == 3

    for key in ("given_corners", "detection"):
        b = r[key]
        assert b["frames"] > 10
        assert len(b["runs_total_s"]) == r["repeat"] == 1 and all(_finite_pos(x) for x in b["runs_total_s"])
        assert b["use_detection"] is (key == "detection")
        for what in ("frontends", "frontends_ekf", "frontends_isam2", "frontends_ekf_isam2"):
            assert _finite_pos(b["real_time_factor"][what])
        # adding work can only lower the real-time factor
        rt = b["real_time_factor"]
        assert rt["frontends"] >= rt["frontends_ekf"] >= rt["frontends_ekf_isam2"]
        assert rt["frontends"] >= rt["frontends_isam2"] >= rt["frontends_ekf_isam2"]
        stages = b["stages"]
        for s in ("tagpose", "flow_corners", "flow_klt", "flow_ransac", "imu", "ekf_step",
                  "smoother_update", "smoother_cov", "frontends_per_frame"):
            st = stages[s]
            assert st["n"] > 0, s
            assert 0 < st["median_ms"] <= st["p90_ms"] <= st["p99_ms"], s
        assert ("detection" in stages) is (key == "detection")
        # KLT runs on every frame after the first (the pipeline also logs the first, as 0)
        assert stages["flow_klt"]["n"] >= b["frames"] - 1

    assert r["opencv_floor"]["n"] == r["given_corners"]["frames"] - 1
    for what in ("frontends", "frontends_ekf_isam2", "frontends_mean"):
        assert _finite_pos(r["pipeline_over_floor"][what])

    ivb = r["incremental_vs_batch"]
    assert set(ivb) == {"200", "500"}
    for row in ivb.values():
        assert _finite_pos(row["isam2_per_frame_ms"]) and _finite_pos(row["batch_resolve_ms"])
        assert math.isclose(row["ratio"], row["batch_resolve_ms"] / row["isam2_per_frame_ms"], rel_tol=1e-9)
        assert row["max_position_diff_m"] <= 1e-3      # the same estimate (an accuracy, not a time)

    sc = r["scaling"]
    for m in ("0.1min", "0.2min"):
        for mode in ("fixed_lag", "online_isam2"):
            row = sc[m][mode]
            assert _finite_pos(row["total_s"]) and _finite_pos(row["last_over_first_median"])
            assert row["first_frames"]["n"] == row["last_frames"]["n"] > 0
    assert _finite_pos(sc["fixed_lag_longest_over_shortest"]["last_frames_median"])
    assert _finite_pos(sc["fixed_lag_longest_over_shortest"]["mean_per_frame"])
    off = sc["offline"]["0.1min"]
    assert off["frames"] == sc["0.1min"]["frames"]
    assert _finite_pos(off["offline_s"]) and off["peak_rss_mb"] >= off["peak_rss_mb_frames_only"] > 0
    assert _finite_pos(r["peak_rss_mb"])


def test_bench_lagged_only_quick(tmp_path, capsys):
    """``tagsmooth bench --lagged-only --quick``: the lagged output's figures (issue 18) on a 12 s
    flight, shapes and consistency only; the timing and memory claims are the benchmark's
    (README), not a test's."""
    assert main(["bench", "--lagged-only", "--quick", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out          # the summary lines; the JSON only in --out
    assert "lagged output, 0.2 min" in printed and not printed.lstrip().startswith("{")
    r = json.loads((tmp_path / "bench.json").read_text())
    assert set(r) >= {"machine", "quick", "lagged"} and "scaling" not in r
    t, m = r["lagged"]["timing"], r["lagged"]["memory"]
    assert t["frames"] > 500 and t["lag_s"] == 2.0 and t["lagged_full_lag"] > 0.7 * t["frames"]
    for k in ("plain_median_ms", "lagged_median_ms", "lagged_output_median_ms", "cov_plain_median_ms"):
        assert _finite_pos(t[k]), k
    assert math.isclose(t["ratio_median"], t["lagged_median_ms"] / t["plain_median_ms"], rel_tol=1e-9)
    assert t["lagged_output_median_ms"] < t["lagged_median_ms"]
    assert len(t["stretches"]) >= 9 and all(_finite_pos(s["ratio_median"]) for s in t["stretches"])
    for v in ("plain", "lagged"):
        rss = m[v]["rss_mb"]
        assert [k for k, _ in rss][-1] == m[v]["frames"] == t["frames"] and all(_finite_pos(x) for _, x in rss)
    assert m["lagged"]["lagged_rows_valid"] == t["frames"]
    assert 100 <= m["lagged"]["window_states"] <= 2.0 * 60 + 5 and m["lagged"]["chain_capacity_states"] >= 100
