"""The outputs of ``tagsmooth run``: trajectories/*.csv, metrics.json, figures and report.html.

``write_run`` computes everything, stages it in the run folder and switches to it at once
(``graph.outputs.rundir``), so an output folder always shows one complete run.
"""
from __future__ import annotations

import html
from collections import Counter

import numpy as np

from frontends.core.progress import stage, tick
from frontends.core import backend
from frontends.core.version import versions
from graph.evaluation.against_truth import evaluate_against_truth, shifted_truth
from graph.evaluation.errors import errors
from graph.evaluation.metrics import metrics
from graph.outputs.calibration import calibration_html, calibration_metrics, calibration_toml
from graph.outputs.contract import to_json, trajectory_csv
from graph.outputs.exports import export_files
from graph.outputs.html import figures_html, page
from graph.outputs.rundir import RunDir
from graph.outputs.tables import nees_text
from graph.outputs.truth_report import truth_html


def compute_metrics(result, config=None) -> tuple[dict, dict, object]:
    """metrics.json content, per-estimate Errors, and the truth at the frame times (or None).
    ``config``: its ``[truth]`` section (the truth's noise and time offset; the defaults without)."""
    flight = result.flight
    truth_settings = getattr(config, "truth", None)
    truth = None
    if flight.truth is not None and result.estimates:
        t = next(iter(result.estimates.values())).t
        truth = shifted_truth(flight.truth, getattr(truth_settings, "time_offset_s", 0.0)).at(t)
    errs, per = {}, {}
    for name, est in result.estimates.items():
        if truth is not None:
            errs[name] = errors(est, truth)
            per[name] = metrics(est, truth, errs[name])
        else:
            per[name] = {"position_rmse_m": float("nan"), "rotation_rmse_deg": float("nan"),
                         "velocity_rmse_mps": float("nan"), "frames": 0,
                         "frames_estimated": int(np.sum(est.valid)), "frames_total": len(est)}
        if name in result.stats:
            per[name]["stats"] = {k: v for k, v in result.stats[name].items() if np.isscalar(v)}
            if "lag_s" in result.stats[name]:       # a lagged estimate states its delay
                per[name]["lag_s"] = result.stats[name]["lag_s"]
    summary = flight.summary()
    summary["measurements_skipped"] = measurement_skips(result.frames)
    m = {"flight": flight.name, "has_truth": truth is not None, "estimates": per,
         "timing": result.timing, "summary": summary,
         "versions": {**versions(), "kernels": backend.active()}}
    calib = calibration_metrics(result)
    if calib is not None:       # self-calibration: the given and the estimated (issue 14)
        m["calibration"] = calib
    if truth is not None:       # aligned figures, NEES with the truth's noise, the truth's time offset
        extra, m["truth"] = evaluate_against_truth(result.estimates, truth, flight, truth_settings)
        for name, e in extra.items():
            per[name].update(e)
    return m, errs, truth


def measurement_skips(frames) -> dict:
    """Why frames lack (or flag) a measurement, counted by kind (``Skip.kind``: "stage: reason")."""
    c = Counter(s.kind for f in frames for s in f.skipped)
    return dict(sorted(c.items()))


def _truth_plot(result):
    truth_full = result.flight.truth
    if truth_full is None:
        return None
    from graph.outputs import figdata
    t0, t1 = result.flight.t[0], result.flight.t[-1]
    keep = (truth_full.t >= t0) & (truth_full.t <= t1)
    return figdata.truth(truth_full.at(truth_full.t[keep]))


def online_figure_jobs(result, truth_plot=False) -> list:
    """The figures that need no estimate: the frames' angular rates, the online estimators'
    latencies and their calibration converging. ``tagsmooth run`` hands them to the figure
    workers as soon as the online stage ends (``graph.runner.run``'s ``on_online``), to be
    drawn while the offline smoother runs. truth_plot: ``figdata.truth`` of the flight's truth
    (False: made here)."""
    truth_plot = _truth_plot(result) if truth_plot is False else truth_plot
    jobs = []
    tw = [f.twist for f in result.frames]
    if any(x is not None for x in tw):
        om = np.array([x.omega_body if x is not None else [np.nan] * 3 for x in tw])
        tt = np.array([f.t for f in result.frames])
        jobs.append(("angular_rates.png", "angular_rates", (tt, om, truth_plot)))
    if result.latencies:
        period = float(np.median(np.diff(result.flight.t))) if len(result.flight) > 1 else None
        jobs.append(("latency.png", "latency_hist", (result.latencies, period)))
    hist = {n: h.arrays() for n, h in ((getattr(result, "calibration", None) or {}).get("histories", {})).items()
            if h is not None and len(h.t)}
    if hist:                    # the online calibration estimates converging (issue 14)
        jobs.append(("calibration.png", "calibration_convergence", (hist,)))
    return sorted(jobs, key=lambda j: _WEIGHT.get(j[0], 0), reverse=True)


def figure_jobs(result, errs: dict, online=True) -> list:
    """The report's figures as ``[(png name, graph.outputs.plots function name, args)]``, the
    heaviest first (what ``graph.outputs.figworkers`` draws); the args as plain data
    (``graph.outputs.figdata``: numpy arrays, the Euler angles and chi-square bounds computed
    here), which a figure worker unpickles without importing the project, scipy or OpenCV.
    online=False: without ``online_figure_jobs`` (handed out already)."""
    from graph.evaluation.stats import chi2_ppf
    from graph.outputs import figdata

    est = {n: figdata.trajectory(e) for n, e in result.estimates.items()}
    perr = {n: figdata.errors(e) for n, e in errs.items()}
    truth_plot = _truth_plot(result)
    jobs = [("states.png", "states", (est, truth_plot, f"{result.flight.name}: estimates against truth"))]
    if errs:
        jobs.append(("errors_3sigma.png", "errors_3sigma", (perr, est)))
    jobs.append(("top_view.png", "top_view", (est, truth_plot, figdata.tagmap(result.flight.calib.tagmap))))
    if errs:
        dof, p = 6, 0.95
        bounds = tuple(float(b) for b in chi2_ppf(np.array([(1 - p) / 2, (1 + p) / 2]), dof))
        jobs.append(("nees.png", "nees", (perr, dof, p, bounds)))
    if online:
        jobs += online_figure_jobs(result, truth_plot)
    return sorted(jobs, key=lambda j: _WEIGHT.get(j[0], 0), reverse=True)


# a figure's drawing cost, relative (``tests/bench/bench_figures.py`` on a 26 s flight): the
# heaviest are dealt out first, so that they land on different workers
_WEIGHT = {"errors_3sigma.png": 425, "states.png": 340, "calibration.png": 170, "angular_rates.png": 115,
           "nees.png": 90, "latency.png": 85, "top_view.png": 80}


_ORDER = ("states.png", "angular_rates.png", "top_view.png", "errors_3sigma.png", "nees.png", "latency.png",
          "lag_sweep.png")


def figures(result, errs: dict, truth=None, workers=None, extra=()) -> dict:
    """name -> PNG bytes, in the report's order: drawn by ``workers`` (a ``FigureWorkers``) or
    here, a step of the open stage a figure when here."""
    return figures_later(result, errs, truth, workers, extra)()


def figures_later(result, errs: dict, truth=None, workers=None, extra=()):
    """``figures`` in two halves: with workers the jobs go out now and they draw while the caller
    writes its other files; the callable returned waits for them (without workers: draws them
    here, a step of the open stage a figure) -> name -> PNG bytes, in the report's order.
    Figures the workers have already (``submit_online_figures``) are not sent again: their PNGs
    are collected with the rest."""
    from graph.outputs.figworkers import draw_here
    sent = workers.pending() if workers is not None else set()
    jobs = [j for j in figure_jobs(result, errs, online=not sent) + list(extra) if j[0] not in sent]
    if workers is not None:
        workers.submit(jobs)

    def finish() -> dict:
        if workers is not None:
            figs = workers.collect()
        else:
            figs = {}
            for i, job in enumerate(jobs):
                tick(i, len(jobs))
                figs.update(draw_here([job]))
        return dict(sorted(figs.items(), key=lambda kv: _ORDER.index(kv[0]) if kv[0] in _ORDER else len(_ORDER)))
    return finish


def submit_online_figures(result, workers) -> None:
    """Hand ``online_figure_jobs`` of a run whose online stage just ended to ``workers`` (a
    ``FigureWorkers``), to be drawn while the offline smoother runs."""
    workers.submit(online_figure_jobs(result))


def _fmt(v, digits=3):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


def render_html(m: dict, figs: dict, config_resolved: dict) -> str:
    rows = []
    best = {}
    for key in ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps"):
        vals = {n: e[key] for n, e in m["estimates"].items() if isinstance(e.get(key), float) and np.isfinite(e[key])}
        if vals:
            best[key] = min(vals, key=vals.get)
    for n, e in m["estimates"].items():
        nees_txt = html.escape(nees_text(e)).replace("-", "–") if "nees_pose_mean" in e else "–"
        cells = [f"<td><b>{html.escape(n)}</b></td>"]
        for key, scale, d in (("position_rmse_m", 1e3, 2), ("rotation_rmse_deg", 1, 3), ("velocity_rmse_mps", 1e3, 1)):
            v = e.get(key)
            txt = _fmt(v * scale if isinstance(v, float) else v, d)
            cells.append(f"<td class='{'best' if best.get(key) == n else ''}'>{txt}</td>")
        cells.append(f"<td>{nees_txt}</td><td>{e.get('frames', 0)} / {e.get('frames_total', 0)}</td>")
        step = m["timing"].get(f"{n}_step_median_ms")
        cells.append(f"<td>{_fmt(step, 3)}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    s = m["summary"]
    summary_rows = "".join(f"<tr><th>{html.escape(k.replace('_', ' '))}</th><td>{_fmt(v)}</td></tr>" for k, v in s.items()
                           if not isinstance(v, dict))
    for key, title in (("skipped_reasons", "skipped, why"), ("tags_dropped", "tag detections dropped, why"),
                       ("measurements_skipped", "frames without a measurement, why")):
        reasons = s.get(key) or {}
        if reasons:
            summary_rows += f"<tr><th>{title}</th><td>" + "<br>".join(
                f"{html.escape(str(k))}: {v}" for k, v in sorted(reasons.items())) + "</td></tr>"
    timing_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in m["timing"].items())
    imgs = figures_html(figs)
    truth_note = "" if m["has_truth"] else "<p class='warn'>This flight has no ground truth: no errors can be computed.</p>"
    import json
    cfg = html.escape(json.dumps(config_resolved, indent=1, default=str))
    body = f"""<p>Every estimate against ground truth, no alignment (the mat fixes the world frame). RMSE over the frames
where both estimate and truth exist; best value per column in green. NEES: mean pose NEES (6 dof; a consistent
estimator gives about 6), the 95 % chi-square interval of the mean of that many frames and the verdict (frames of
one flight are correlated in time, which makes the interval too narrow: read "overconfident" near its edge
with that in mind).</p>
{truth_note}
<h2>Accuracy</h2>
<table><tr><th>estimate</th><th>position RMSE [mm]</th><th>rotation RMSE [deg]</th><th>velocity RMSE [mm/s]</th>
<th>pose NEES [95 % interval]</th><th>frames (with truth / all)</th><th>step median [ms]</th></tr>
{''.join(rows)}</table>
{truth_html(m)}
{calibration_html(m)}
<div class="grid">
<div><h2>Flight</h2><table>{summary_rows}</table></div>
<div><h2>Runtime</h2><table>{timing_rows}</table></div>
</div>
{lag_sweep_html(m["lag_sweep"]) if "lag_sweep" in m else ""}
<h2>Figures</h2>
{imgs}
<details><summary>Resolved configuration</summary><pre>{cfg}</pre></details>
<p class="foot">{html.escape(', '.join(f'{k} {v}' for k, v in m['versions'].items()))}</p>"""
    return page(f"tagsmooth — {m['flight']}", body)


def lag_sweep_html(sweep: dict) -> str:
    """The accuracy-against-delay table of ``graph.lagsweep`` (metrics.json's "lag_sweep")."""
    def row(label, e):
        return (f"<tr><td><b>{html.escape(label)}</b></td><td>{_fmt(1e3 * e.get('position_rmse_m', np.nan), 3)}</td>"
                f"<td>{_fmt(e.get('rotation_rmse_deg', np.nan), 4)}</td>"
                f"<td>{_fmt(1e3 * e.get('velocity_rmse_mps', np.nan), 2)}</td><td>{_fmt(e.get('nees_pose_mean'), 2)}</td></tr>")
    rows = [row("smoother_online (delay 0)", sweep["online"])]
    rows += [row(f"smoother_lagged, lag {r['lag_s']:g} s", r) for r in sweep["rows"]]
    rows.append(row("smoother, offline (delay ∞)", sweep["offline"]))
    return ("<h2>Accuracy against delay</h2><p>The fixed-lag smoother run once per lag on the same frames; its "
            "estimate of a frame is the state as smoothed when it left the window, lag after the frame.</p>"
            "<table><tr><th>estimate</th><th>position RMSE [mm]</th><th>rotation RMSE [deg]</th>"
            "<th>velocity RMSE [mm/s]</th><th>pose NEES</th></tr>" + "".join(rows) + "</table>")


def write_run(result, out, config, progress=None, lag_sweep=None, workers=None) -> dict:
    """Write the output contract into ``out`` (a folder path, or a ``RunDir`` the caller opened
    and locked before the run: it stays open); return the metrics dict. progress: its stages
    "metrics", "figures" (a step per figure) and "report" (the files written). lag_sweep: a
    ``graph.lagsweep.LagSweep`` to add (metrics.json "lag_sweep", its figure and table).
    workers: ``graph.outputs.figworkers.FigureWorkers`` to draw the figures (else drawn here;
    those handed to them already, ``submit_online_figures``, are collected with the rest)."""
    with stage(progress, "metrics"):
        m, errs, truth = compute_metrics(result, config)
    extra = []
    if lag_sweep is not None:
        m["lag_sweep"] = lag_sweep.to_dict()
        extra.append(("lag_sweep.png", "lag_sweep", (m["lag_sweep"],)))
    # the workers draw while this process writes the rest into the staged folder (nothing is
    # switched in before the figures are there: a failing figure still fails the run whole)
    finish_figures = figures_later(result, errs, truth, workers=workers, extra=extra)
    own = not isinstance(out, RunDir)
    rd = RunDir(out, inputs=[result.flight.meta.get("path")]) if own else out
    try:
        for name, est in result.estimates.items():
            rd.write_text(f"trajectories/{name}.csv", trajectory_csv(est))
        for rel, data in export_files(result.estimates, truth).items():     # TUM, truth, covariances
            rd.write_bytes(rel, data if isinstance(data, bytes) else data.encode())
        rd.write_text("metrics.json", to_json(m) + "\n")
        toml = calibration_toml(result)
        if toml is not None:       # the estimated calibration, for --config on the next flight
            rd.write_text("calibration.toml", toml)
        rd.write_text("config.json", to_json(config.resolved()) + "\n")
        with stage(progress, "figures"):
            figs = finish_figures()
        if progress is not None:
            progress("report", 0, 0)
        for name, data in figs.items():
            rd.write_bytes(f"figures/{name}", data)
        rd.write_text("report.html", render_html(m, figs, config.resolved()))
        rd.commit()
    finally:
        if own:
            rd.__exit__(None, None, None)
    if progress is not None:
        progress("report", 1, 1)
    return m
