"""The sweep's figures and summary.html.
"""
from __future__ import annotations

import html
import math

import numpy as np

from graph.evaluation.stats import anees_over_time
from graph.outputs.html import figures_html, page


def _auto_log(ax) -> None:
    """Log scale when the NEES values span a decade or more (an inconsistent estimator's do)."""
    lo, hi = ax.get_ylim()
    if lo > 0 and hi / lo > 10:
        ax.set_yscale("log")


def _figures(records: list, summary: dict) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from graph.evaluation.stats import chi2_interval
    from graph.outputs.plots import _color, png_bytes

    figs = {}
    combos = sorted({(r["scenario"], r["setting_id"], r["setting"]) for r in records}, key=lambda c: (c[0], c[2]))
    if not combos:
        return figs
    shown = combos[:6]
    est_names = sorted({row["estimator"] for r in records for row in r["rows"] if row.get("nees_pose_mean") is not None})
    if est_names:
        # ANEES vs run: each run's mean pose NEES, with that run's χ² interval as bars.
        fig, axes = plt.subplots(len(shown), 1, figsize=(10, 3.0 * len(shown) + 0.6), squeeze=False)
        for ax, (scen, sid, slabel) in zip(axes[:, 0], shown):
            recs = [r for r in records if r["scenario"] == scen and r["setting_id"] == sid]
            for j, name in enumerate(est_names):
                xs, ys, los, his = [], [], [], []
                for i, r in enumerate(recs):
                    row = next((x for x in r["rows"] if x["estimator"] == name), None)
                    if row and row.get("nees_pose_mean") is not None and row.get("nees_pose_n"):
                        lo, hi = chi2_interval(6, row["nees_pose_n"])
                        xs.append(i + (j - len(est_names) / 2) * 0.08)
                        ys.append(row["nees_pose_mean"])
                        los.append(lo)
                        his.append(hi)
                if xs:
                    ax.plot(xs, ys, "o", ms=4, color=_color(name), label=name)
                    ax.vlines(xs, los, his, color=_color(name), alpha=0.25, lw=3)
            g = next((s for s in summary["groups"] if s["scenario"] == scen and s["setting_id"] == sid
                      and s["nees_pose"].get("anees") is not None), None)
            ax.axhline(6, color="k", lw=1, ls="--", label="dof = 6")
            if g:
                lo, hi = g["nees_pose"]["interval"]
                ax.axhspan(lo, hi, color="k", alpha=0.1, label="χ² 95 % (all runs pooled)")
            _auto_log(ax)
            ax.set_xlabel("run")
            ax.set_ylabel("mean pose NEES")
            ax.set_title(f"{scen} — {slabel}", fontsize=10)
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7, ncol=3, loc="best")
        fig.suptitle("NEES per run, with each run's χ² 95 % interval (bars)")
        fig.tight_layout()
        figs["anees_runs.png"] = png_bytes(fig)
        plt.close(fig)
        # Monte Carlo ANEES over time for the first (scenario, setting).
        scen, sid, slabel = shown[0]
        recs = [r for r in records if r["scenario"] == scen and r["setting_id"] == sid]
        fig, ax = plt.subplots(figsize=(10, 3.6))
        drew = False
        for name in est_names:
            a = anees_over_time(recs, name)
            if a:
                ax.plot(a["t"], a["anees"], lw=1, color=_color(name), label=f"{name} ({100 * a['fraction_inside']:.0f} % inside)")
                drew = True
                lo, hi = a["lo"], a["hi"]
                tt = a["t"]
        if drew:
            ax.fill_between(tt, lo, hi, color="k", alpha=0.12, step="mid", label=f"χ² 95 % interval, {len(recs)} runs")
            ax.axhline(6, color="k", lw=1, ls="--")
            _auto_log(ax)
            ax.set_xlabel("t [s]")
            ax.set_ylabel("ANEES (pose, 6 dof)")
            ax.set_title(f"Monte Carlo ANEES over time — {scen}, {slabel}", fontsize=10)
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7, loc="best")
            fig.tight_layout()
            figs["anees_time.png"] = png_bytes(fig)
        plt.close(fig)
    settings = sorted({(s["setting_id"], s["setting"]) for s in summary["groups"]}, key=lambda x: x[1])
    if len(settings) > 1:
        # Tuning: mean position RMSE and ANEES per setting, one line per (scenario, estimator).
        fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
        xi = {sid: i for i, (sid, _) in enumerate(settings)}
        scens = sorted({s["scenario"] for s in summary["groups"]})
        for (scen, name) in sorted({(s["scenario"], s["estimator"]) for s in summary["groups"]}):
            ls = ("-", "--", ":", "-.")[scens.index(scen) % 4]   # colour: estimator; line: scenario
            gs = sorted((s for s in summary["groups"] if s["scenario"] == scen and s["estimator"] == name),
                        key=lambda s: xi[s["setting_id"]])
            x = [xi[s["setting_id"]] for s in gs]
            rm = [np.nan if s["position_rmse_m"]["mean"] is None else 1e3 * s["position_rmse_m"]["mean"] for s in gs]
            an = [np.nan if s["nees_pose"].get("anees") is None else s["nees_pose"]["anees"] for s in gs]
            lab = name if len({s["scenario"] for s in summary["groups"]}) == 1 else f"{name} ({scen})"
            axes[0].plot(x, rm, marker="o", ls=ls, color=_color(name), label=lab)
            if np.any(np.isfinite(an)):
                axes[1].plot(x, an, marker="o", ls=ls, color=_color(name))
        axes[1].axhline(6, color="k", lw=1, ls="--")
        axes[0].set_ylabel("mean position RMSE [mm]")
        axes[1].set_ylabel("ANEES (pose, 6 dof)")
        _auto_log(axes[1])
        axes[1].set_xticks(range(len(settings)))
        axes[1].set_xticklabels([lab for _, lab in settings], rotation=30, ha="right", fontsize=7)
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=2)
        fig.suptitle("settings compared")
        fig.tight_layout()
        figs["settings.png"] = png_bytes(fig)
        plt.close(fig)
    return figs


def _fmt(v, scale=1.0, d=2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{d}f}"


def render_summary_html(summary: dict, figs: dict, meta: dict) -> str:
    rows = []
    for s in summary["groups"]:
        np_, nf = s["nees_pose"], s["nees"]

        def nees_cell(c):
            if c.get("anees") is None:
                return "<td>–</td><td>–</td>"
            lo, hi = c["interval"]
            cls = {"consistent": "ok", "overconfident": "bad", "conservative": "cons"}[c["verdict"]]
            return f"<td class='{cls}'>{c['anees']:.2f}</td><td>[{lo:.2f}, {hi:.2f}] {c['verdict']}</td>"

        rows.append(
            f"<tr><td>{html.escape(s['scenario'])}</td><td>{html.escape(s['setting'])}</td>"
            f"<td><b>{html.escape(s['estimator'])}</b></td><td>{s['runs']}</td>"
            + "".join(f"<td>{_fmt(s['position_rmse_m'][k], 1e3)}</td>" for k in ("mean", "median", "worst"))
            + f"<td>{_fmt(s['rotation_rmse_deg']['mean'], 1, 3)}</td><td>{_fmt(s['velocity_rmse_mps']['mean'], 1e3, 1)}</td>"
            + nees_cell(np_) + nees_cell(nf)
            + f"<td>{_fmt(s['estimator_runtime_s']['mean'], 1, 3)}</td></tr>")
    best = "".join(f"<tr><td>{html.escape(b['scenario'])}</td><td>{html.escape(b['estimator'])}</td>"
                   f"<td>{html.escape(b['setting'])}</td><td>{_fmt(b['position_rmse_m'], 1e3)}</td>"
                   f"<td>{_fmt(b['anees_pose'])}</td></tr>" for b in summary["best"])
    imgs = figures_html(figs)
    failed = ""
    if meta.get("failed"):
        failed = "<h2>Failed runs</h2><ul>" + "".join(
            f"<li>{html.escape(k)}: {html.escape(f)}, {html.escape(s)}: {html.escape(e)}</li>" for k, f, s, e in meta["failed"]) + "</ul>"
    body = f"""<p>{meta['runs']} runs ({meta['computed']} computed now, {meta['skipped']} found finished) on {html.escape(meta['where'] or '–')};
wall time {meta['wall_s']:.1f} s. RMSE against truth, no alignment. ANEES: NEES averaged over every frame of every
run; χ² 95 % interval for that many independent values (green inside, red above = overconfident, yellow below = conservative).</p>
<h2>Per scenario, setting and estimator</h2>
<table><tr><th>scenario</th><th>setting</th><th>estimator</th><th>runs</th><th>pos RMSE mean [mm]</th><th>median</th>
<th>worst</th><th>rot RMSE mean [deg]</th><th>vel RMSE mean [mm/s]</th><th>ANEES pose (6)</th><th>interval</th>
<th>ANEES full (9)</th><th>interval</th><th>estimator time / run [s]</th></tr>
{''.join(rows)}</table>
<h2>Best setting per estimator (lowest mean position RMSE)</h2>
<table><tr><th>scenario</th><th>estimator</th><th>setting</th><th>pos RMSE [mm]</th><th>ANEES pose</th></tr>{best}</table>
{failed}
<h2>Figures</h2>
{imgs}
<p class="foot">tagsmooth {html.escape(meta['version'])}</p>"""
    return page(f"tagsmooth sweep — {meta['name']}", body, "td:nth-child(-n+3) { text-align: left; }")

