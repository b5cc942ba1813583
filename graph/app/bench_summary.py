"""``tagsmooth bench``'s summary table (stdout; the whole result goes to ``--out`` as JSON):

    flight; which kernels; frames; the load; best of N runs
    stage [ms, median / p90]          given corners   detection  [numpy columns with --kernels both]
    ...
    real-time factor                  given corners   detection
    frontends + iSAM2 (online)        11.8 (ok >= 10)  7.7 (ok >= 5)
    ...
    the floor, incremental vs batch, the scaling runs, offline, peak memory, wall time
"""
from __future__ import annotations

__all__ = ["summary_table", "TARGETS"]

STAGES = (("detection", "detection"), ("tagpose", "tag pose"), ("flow_corners", "flow: corners"),
          ("flow_klt", "flow: KLT"), ("flow_ransac", "flow: RANSAC + refit"), ("imu", "IMU between frames"),
          ("frontends_per_frame", "frontends, whole frame"), ("ekf_step", "EKF step"),
          ("smoother_update", "iSAM2 update"), ("smoother_cov", "iSAM2 marginal"))
RTF = (("frontends", "frontends"), ("frontends_isam2", "frontends + iSAM2 (online)"),
       ("frontends_ekf", "frontends + EKF"), ("frontends_ekf_isam2", "frontends + EKF + iSAM2"))
TARGETS = {"given_corners": 10.0, "detection": 5.0}      # real-time factor of the online pipeline (issue 6)
W, C = 32, 20                                            # label and column widths


def _cases(r: dict) -> list:
    """(key, title) of the pipeline runs in the result: given corners and detection, each with the
    kernels it ran on."""
    out = []
    for base, title in (("given_corners", "given corners"), ("detection", "detection")):
        for k in sorted((k for k in r if k == base or k.startswith(base + "_")), key=len):
            if isinstance(r[k], dict) and "stages" in r[k]:
                out.append((k, f"{title}, {r[k].get('kernels', r.get('kernels', '?'))}"))
    return out


def _ms(s: dict | None) -> str:
    if not s or s.get("median_ms") is None:
        return "-"
    return f"{s['median_ms']:.2f} / {s['p90_ms']:.2f}"


def summary_table(r: dict) -> str:
    """The headline figures of a bench result (``graph.app.bench.main``'s dict)."""
    cases = _cases(r)
    m = r.get("machine", {})
    lb, la = (m.get("load_before") or [None])[0], (m.get("load_after") or [None])[0]
    kern = r.get("kernels", "?")
    how = ("compiled, numba " + str(r.get("versions", {}).get("numba") or "")).strip() if kern == "numba" else \
        "numpy (pip install -e '.[fast]' for the compiled ones)"
    out = [f"{r.get('flight', '')}{' (quick: the numbers mean little)' if r.get('quick') else ''}",
           f"kernels: {how}; load average {lb} -> {la}; best of {r.get('repeat', 1)} run(s) each", ""]
    out.append(f"{'stage [ms, median / p90]':<{W}}" + "".join(f"{t:>{C}}" for _, t in cases))
    for key, label in STAGES:
        cells = [_ms(r[k]["stages"].get(key)) for k, _ in cases]
        if any(c != "-" for c in cells):
            out.append(f"{label:<{W}}" + "".join(f"{c:>{C}}" for c in cells))
    out += ["", f"{'real-time factor':<{W}}" + "".join(f"{t:>{C}}" for _, t in cases)]
    for key, label in RTF:
        cells = []
        for k, _ in cases:
            v = r[k]["real_time_factor"].get(key)
            txt = "-" if v is None else f"{v:.1f}"
            target = TARGETS[k.split("_")[0] if k.startswith("detection") else "given_corners"]
            if key == "frontends_isam2" and v is not None:
                txt += f" ({'ok' if v >= target else 'below'} {target:g})"
            cells.append(txt)
        out.append(f"{label:<{W}}" + "".join(f"{c:>{C}}" for c in cells))
    out.append("")
    pof, floor = r.get("pipeline_over_floor"), r.get("opencv_floor")
    if pof and floor and floor.get("median_ms") is not None:
        out.append(f"{'OpenCV floor (FAST + KLT)':<{W}}{floor['median_ms']:.2f} ms a frame; pipeline / floor: "
                   f"frontends {pof['frontends']:.2f}, + iSAM2 {pof['frontends_isam2']:.2f}, "
                   f"+ EKF {pof['frontends_ekf_isam2']:.2f}")
    if "read" in r:
        out.append(f"{'reading the log':<{W}}{r['read']['seconds']:.2f} s ({r['read']['per_frame_ms']:.2f} ms a frame)")
    for n, v in (r.get("incremental_vs_batch") or {}).items():
        out.append(f"{'iSAM2 vs batch at ' + n:<{W}}{v['isam2_per_frame_ms']:.2f} ms a frame against a "
                   f"{v['batch_resolve_ms'] / 1e3:.2f} s re-solve ({v['ratio']:,.0f}x), max diff "
                   f"{1e3 * v['max_position_diff_m']:.2f} mm")
    sc = r.get("scaling") or {}
    for n, v in sc.items():
        if not isinstance(v, dict) or "frames" not in v:
            continue
        parts = [f"{label} {v[est]['last_frames']['median_ms']:.2f} ms a frame at the end "
                 f"(x{v[est]['last_over_first_median']:.2f} the start)"
                 for est, label in (("fixed_lag", "fixed-lag"), ("online_isam2", "iSAM2")) if isinstance(v.get(est), dict)]
        out.append(f"{n + ' (' + str(v['frames']) + ' frames)':<{W}}" + "; ".join(parts))
    fl = sc.get("fixed_lag_longest_over_shortest")
    if fl:
        out.append(f"{'fixed-lag, longest / shortest':<{W}}last frames x{fl['last_frames_median']:.2f}, "
                   f"mean per frame x{fl['mean_per_frame']:.2f}")
    off = sc.get("offline") or {}
    if off:
        out.append(f"{'offline batch LM + covariances':<{W}}" + ", ".join(
            f"{n} {v['offline_s']:.1f} s ({v['peak_rss_mb']:.0f} MB)" for n, v in off.items()))
    if "lagged" in r:
        from graph.app.bench_lagged import summary_lines
        out += summary_lines(r["lagged"])
    if "selfcal" in r:
        from graph.app.bench_selfcal import summary_lines as selfcal_lines
        out += selfcal_lines(r["selfcal"], W)
    if "peak_rss_mb" in r:
        out.append(f"{'peak memory, wall time':<{W}}{r['peak_rss_mb']:.0f} MB, {r.get('wall_s', float('nan')):.0f} s")
    return "\n".join(out)
