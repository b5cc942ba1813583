"""The figures users expect (course reports' plots, plus what a smoother/filter comparison needs).

Every function takes plain arrays/containers, draws one figure and returns it; ``png_bytes``
renders one as PNG (``graph.outputs.report`` stages them with the run). No plotting happens inside
estimation loops.

Cost (issue 16): the figures are ``matplotlib.figure.Figure`` objects on an Agg canvas, without
pyplot (its import and figure manager are not needed to render a PNG). The report's figures are
laid out with fixed margins (``_margins``) instead of ``tight_layout``, which draws every figure
once more to measure its texts, and their legends sit in a fixed corner (``loc="best"`` tests
every data point against every candidate place). Most of what is left of a figure's time is its
ticks (every tick is two lines, a grid line and two texts, made, laid out and drawn): ``_margins``
also sets a few nice ticks per axis, by its length (``_few_ticks``: at most 2 intervals per inch,
4 to 6, and only those inside the view), decades (with 2 and 5 when there is room
for them) and no minor ticks on log axes, labelled as plain numbers (no mathtext).
Long flights are thinned to at most ``MAX_POINTS`` samples per line (``_thin``): a 20-minute
flight has 60,000 frames, far more than a figure has pixels. The PNGs are RGB (the figures are
opaque: matplotlib writes RGBA) with zlib level ``PNG_COMPRESS_LEVEL``: about 2.5x faster to
encode than matplotlib's RGBA at PIL's default level 6, for files about as large.
"""
from __future__ import annotations

import io
import math

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import AutoLocator, FixedLocator, FuncFormatter, LogLocator, MaxNLocator, NullLocator
from PIL import Image
from PIL.PngImagePlugin import PngInfo

from graph.outputs.figdata import euler_of
from graph.outputs.tables import metrics_table, nees_text  # noqa: F401  (the notebooks' helpers)

COLORS = {"truth": "k", "vision": "#999999", "ekf": "#d62728", "ekf_twist": "#ff9896",
          "smoother_online": "#1f77b4", "smoother_fixed_lag": "#17becf", "smoother_lagged": "#9467bd",
          "smoother": "#2ca02c"}
STYLE = {"vision": dict(marker=".", ms=2, lw=0, alpha=0.6)}
MAX_POINTS = 4000        # samples per line at most in the report's time-series figures
TICKS_PER_INCH = 2.0     # the report's linear axes: at most this many tick intervals per inch (4 to 6)
PNG_COMPRESS_LEVEL = 2


def new_figure(**kw) -> Figure:
    """A figure on an Agg canvas (no pyplot): ``Figure`` keywords (figsize, dpi, ...)."""
    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def _subplots(nrows=1, ncols=1, figsize=None, **kw):
    """``pyplot.subplots`` without pyplot: (figure, axes)."""
    fig = new_figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kw)


def _margins(fig, left=0.06, right=0.99, bottom=0.08, top=0.92, wspace=0.25, hspace=0.15):
    """Fixed margins (fractions of the figure) instead of ``tight_layout``'s measured ones; then
    the few ticks of ``_few_ticks`` (the report's figures call this last)."""
    fig.subplots_adjust(left=left, right=right, bottom=bottom, top=top, wspace=wspace, hspace=hspace)
    _few_ticks(fig)


def _plain(v, _pos=None) -> str:
    return f"{v:g}"


class _InView(MaxNLocator):
    """``MaxNLocator``'s ticks inside the view limits only: matplotlib makes a tick (two lines, a
    grid line, two texts) for every location a locator returns, in the view or not, and
    ``MaxNLocator`` returns one beyond each end."""

    def __call__(self):
        locs = super().__call__()
        lo, hi = sorted(self.axis.get_view_interval())
        tol = 1e-9 * (hi - lo)
        inside = locs[(locs >= lo - tol) & (locs <= hi + tol)]
        return inside if len(inside) >= 2 else locs


def _few_ticks(fig) -> None:
    """Every axis of ``fig`` left on matplotlib's automatic ticks gets fewer of them: linear axes
    at most ``TICKS_PER_INCH`` nice intervals per inch of their length (4 to 6), those inside the
    view only; log axes their decades, with 2 and 5 within each when the axis has room for them at
    that density (nice linear steps when fewer than two of those fall inside), labelled as plain
    numbers, without minor ticks. Axes given their own ticks (``set_xticks``) keep them. Call it
    when the data and limits are in: a log axis's ticks are chosen from its view limits."""
    w, h = fig.get_size_inches()
    for ax in fig.axes:
        pos = ax.get_position()
        for axis, length in ((ax.xaxis, pos.width * w), (ax.yaxis, pos.height * h)):
            loc = axis.get_major_locator()
            if axis.get_scale() == "linear" and type(loc) is AutoLocator:
                nbins = int(min(6, max(4, round(TICKS_PER_INCH * length))))
                axis.set_major_locator(_InView(nbins=nbins, steps=[1, 2, 2.5, 5, 10]))
            elif axis.get_scale() == "log" and type(loc) is LogLocator:
                lo, hi = sorted(axis.get_view_interval())
                if not (lo > 0 and math.isfinite(hi) and hi > lo):
                    continue
                e0, e1 = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
                step = max(1, math.ceil((e1 - e0) / max(2, round(TICKS_PER_INCH * length))))
                subs = (1, 2, 5) if 3 * (e1 - e0) <= TICKS_PER_INCH * length else (1,)
                locs = [v for v in (s * 10.0 ** e for e in range(e0, e1 + 1, step) for s in subs) if lo <= v <= hi]
                # a narrow span (fewer than two of those inside): nice linear steps, as on a linear axis
                axis.set_major_locator(FixedLocator(locs) if len(locs) >= 2 else _InView(nbins=4))
                axis.set_major_formatter(FuncFormatter(_plain))
                axis.set_minor_locator(NullLocator())


def _thin(n: int) -> slice:
    """Every k-th of n samples, k chosen so that at most MAX_POINTS remain."""
    return slice(None, None, max(1, -(-n // MAX_POINTS)))


def _color(name):
    return COLORS.get(name, None)


def states(estimates: dict, truth, title: str = ""):
    """x, y, z / roll, pitch, yaw / vx, vy, vz against time, truth and every estimate overlaid."""
    fig, axes = _subplots(3, 3, figsize=(14, 9), sharex=True)
    labels = [["x [m]", "y [m]", "z [m]"], ["roll [deg]", "pitch [deg]", "yaw [deg]"], ["vx [m/s]", "vy [m/s]", "vz [m/s]"]]
    series = []
    if truth is not None:
        series.append(("truth", truth.t, truth.p_world_body, euler_of(truth), truth.v_world))
    for name, e in estimates.items():
        series.append((name, e.t, e.p_world_body, euler_of(e), e.v_world))
    for name, t, p, eul, v in series:
        kw = dict(color=_color(name), label=name, lw=1.0 if name != "truth" else 1.6)
        kw.update(STYLE.get(name, {}))
        k = _thin(len(t))
        for i in range(3):
            axes[0, i].plot(t[k], p[k, i], **kw)
            axes[1, i].plot(t[k], np.degrees(eul[k, i]), **kw)
            if v is not None:
                axes[2, i].plot(t[k], v[k, i], **kw)
    for r in range(3):
        for c in range(3):
            axes[r, c].set_ylabel(labels[r][c])
            axes[r, c].grid(alpha=0.3)
    for c in range(3):
        axes[2, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle(title or "states against truth")
    _margins(fig, left=0.06, bottom=0.06, top=0.94, wspace=0.22, hspace=0.08)
    return fig


def angular_rates(t, omega_meas, truth, title: str = "angular rates"):
    """Body angular rates of the vision twist against the truth's (when it has them)."""
    fig, axes = _subplots(1, 3, figsize=(14, 3.2), sharex=True)
    k = _thin(len(t))
    kt = None if truth is None else _thin(len(truth.t))
    for i, ax in enumerate(axes):
        if truth is not None and truth.omega is not None:
            ax.plot(truth.t[kt], truth.omega[kt, i], "k", lw=1.4, label="truth")
        ax.plot(t[k], omega_meas[k, i], ".", ms=2, color=COLORS["vision"], label="flow twist")
        ax.set_ylabel(f"w{'xyz'[i]} [rad/s]")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(title)
    _margins(fig, bottom=0.16, top=0.86, wspace=0.25)
    return fig


def top_view(estimates: dict, truth, tagmap):
    """The trajectory from above, over the mat (x down the mat, y to the right, as in the course)."""
    fig, ax = _subplots(figsize=(7, 8))
    # every tag of the board (the course mat or any other: frontends.core.board), as (y, x) quads
    ax.add_collection(PolyCollection(tagmap.corners[:, 1:, 1::-1], facecolors="0.85", edgecolors="none"))
    ax.autoscale_view()
    if truth is not None:
        kt = _thin(len(truth.t))
        ax.plot(truth.p_world_body[kt, 1], truth.p_world_body[kt, 0], "k", lw=1.6, label="truth")
    for name, e in estimates.items():
        kw = dict(color=_color(name), label=name, lw=1.0)
        kw.update(STYLE.get(name, {}))
        k = _thin(len(e.t))
        ax.plot(e.p_world_body[k, 1], e.p_world_body[k, 0], **kw)
    ax.set_xlabel("y [m]")
    ax.set_ylabel("x [m] (down the mat)")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("trajectory over the mat")
    _margins(fig, left=0.12, right=0.97, bottom=0.07, top=0.95)
    return fig


def errors_3sigma(errs: dict, estimates: dict):
    """Per-axis position and rotation errors (body-frame right error) with +-3 sigma bands."""
    names = [n for n in errs if estimates[n].cov is not None]
    if not names:
        names = list(errs)
    fig, axes = _subplots(len(names), 2, figsize=(14, 2.6 * len(names)), squeeze=False, sharex=True)
    for r, n in enumerate(names):
        e, est = errs[n], estimates[n]
        k = _thin(len(e.t))
        t = e.t[k]
        for c, (sl, unit, scale) in enumerate([(slice(3, 6), "m", 1.0), (slice(0, 3), "deg", np.degrees(1.0))]):
            ax = axes[r, c]
            for i, comp in enumerate("xyz"):
                ax.plot(t, scale * e.xi[k, sl][:, i], lw=0.9, label=f"{comp}")
                if est.cov is not None:
                    sig = np.sqrt(np.abs(np.diagonal(est.cov[k, sl, sl], axis1=1, axis2=2)[:, i]))
                    ax.fill_between(t, -3 * scale * sig, 3 * scale * sig, alpha=0.12, color=f"C{i}")
            ax.set_ylabel(f"{n}\n{'position' if c == 0 else 'rotation'} err [{unit}]", fontsize=8)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")     # the same x, y, z colours in every row
    for c in range(2):
        axes[-1, c].set_xlabel("t [s]")
    fig.suptitle("errors (body frame) with ±3σ from the estimators' covariances")
    h = 2.6 * len(names)        # inches: the margins below are fixed in inches
    _margins(fig, left=0.07, bottom=0.5 / h, top=1 - 0.45 / h, wspace=0.18, hspace=0.08)
    return fig


def nees(errs: dict, dof: int = 6, p: float = 0.95, bounds=None):
    """Pose NEES against time with the per-frame chi-square bounds (``bounds``: the p interval of
    chi2(dof) when the caller has it, as ``graph.outputs.report`` does)."""
    fig, ax = _subplots(figsize=(14, 3.5))
    if bounds is None:
        from graph.evaluation.stats import chi2_ppf
        bounds = chi2_ppf(np.array([(1 - p) / 2, (1 + p) / 2]), dof)
    lo, hi = bounds
    any_line = False
    for n, e in errs.items():
        if np.any(np.isfinite(e.nees_pose)):
            k = _thin(len(e.t))
            ax.semilogy(e.t[k], e.nees_pose[k], lw=0.8, color=_color(n), label=f"{n} (mean {np.nanmean(e.nees_pose):.1f})")
            any_line = True
    ax.axhline(lo, color="k", ls="--", lw=0.8)
    ax.axhline(hi, color="k", ls="--", lw=0.8, label=f"{int(p * 100)}% χ²({dof}) bounds")
    ax.axhline(dof, color="k", lw=0.6, alpha=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"pose NEES ({dof} dof)")
    if any_line:
        ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    _margins(fig, bottom=0.14, top=0.96)
    return fig


def calibration_convergence(histories: dict):
    """The online estimates over the flight with +-3 sigma: mount rotation (deg), translation
    (mm), offset (ms) against time; None when there is no history. histories: name ->
    ``CalibHistory`` or its ``arrays()``."""
    hs = {n: (h if isinstance(h, tuple) else h.arrays()) for n, h in histories.items() if h is not None}
    hs = {n: a for n, a in hs.items() if len(a[0])}
    if not hs:
        return None
    fig, axes = _subplots(3, 1, figsize=(9, 7), sharex=True)
    for name, (t, v, s) in hs.items():
        for ax, sl, scale, unit in ((axes[0], slice(0, 3), 180 / np.pi, "rotation [deg]"),
                                    (axes[1], slice(3, 6), 1e3, "translation [mm]"),
                                    (axes[2], slice(6, 7), 1e3, "time offset [ms]")):
            for j in range(sl.start, sl.stop):
                if not np.any(np.isfinite(v[:, j])):
                    continue
                ax.plot(t, scale * v[:, j], color=_color(name), lw=1, alpha=1.0 - 0.25 * (j - sl.start),
                        label=f"{name} {'xyz'[j - sl.start] if sl.stop - sl.start > 1 else ''}")
                ax.fill_between(t, scale * (v[:, j] - 3 * s[:, j]), scale * (v[:, j] + 3 * s[:, j]),
                                color=_color(name), alpha=0.08)
            ax.set_ylabel(unit)
    legend = False
    for ax in axes:
        if not ax.get_legend_handles_labels()[0]:      # no estimator estimates it (the mount: an IMU
            ax.text(0.5, 0.5, "not estimated", transform=ax.transAxes, ha="center", va="center",
                    color="0.5")                       # of one sample a packet)
        elif not legend:
            ax.legend(fontsize=7, ncol=3)
            legend = True
    axes[0].set_title("online calibration estimates (change from the given mount; offset) with ±3σ")
    axes[-1].set_xlabel("t [s]")
    _margins(fig, left=0.1, top=0.94, hspace=0.12)
    return fig


def latency_hist(latencies: dict, period_s: float | None = None):
    fig, ax = _subplots(figsize=(7, 3.5))
    for n, v in latencies.items():
        v = 1e3 * np.asarray(v)
        if v.size:
            ax.hist(v, bins=np.logspace(np.log10(max(v.min(), 1e-3)), np.log10(v.max() + 1e-3), 50), alpha=0.6,
                    histtype="stepfilled", color=_color(n),        # one polygon, not 50 bars
                    label=f"{n}: median {np.median(v):.2f} ms, p99 {np.percentile(v, 99):.2f} ms")
    if period_s:
        ax.axvline(1e3 * period_s, color="k", ls="--", lw=0.8, label=f"frame period {1e3 * period_s:.0f} ms")
    ax.set_xscale("log")
    ax.set_xlabel("per-frame update [ms]")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("online latency per frame")
    _margins(fig, left=0.1, right=0.97, bottom=0.14, top=0.91)
    return fig


def lag_sweep(sweep: dict):
    """Accuracy against delay (``graph.lagsweep.LagSweep.to_dict()``): position and rotation RMSE
    of the lagged fixed-lag estimate against its lag, the online smoother at delay 0 and the
    offline smoother (delay infinity) as the two ends. Symmetric-log delay axis (0 included)."""
    lags = np.asarray(sweep["lags_s"], float)
    rows = sweep["rows"]
    fig, axes = _subplots(1, 2, figsize=(12, 4))
    for ax, (key, label, scale) in zip(axes, (("position_rmse_m", "position RMSE [mm]", 1e3),
                                              ("rotation_rmse_deg", "rotation RMSE [deg]", 1.0))):
        y = scale * np.array([r.get(key, np.nan) for r in rows], float)
        ax.plot(lags, y, "o-", color=COLORS["smoother_lagged"], label="smoother_lagged (fixed-lag, delay = lag)")
        on, off = scale * sweep["online"].get(key, np.nan), scale * sweep["offline"].get(key, np.nan)
        ax.plot([0.0], [on], "s", ms=9, mfc="none", mew=1.6, color=COLORS["smoother_online"],
                label=f"smoother_online (delay 0): {on:.3g}")
        ax.axhline(off, color=COLORS["smoother"], ls="--", lw=1.2, label=f"smoother, offline (delay ∞): {off:.3g}")
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlim(-0.02, max(1.0, float(lags.max()) * 1.5) if lags.size else 1.0)
        ax.set_xticks(lags, [f"{x:g}" for x in lags])
        ax.minorticks_off()
        ax.set_xlabel("delay = lag [s]")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(f"{sweep.get('flight', '')}: accuracy against delay")
    _margins(fig, left=0.07, right=0.99, bottom=0.13, top=0.88, wspace=0.22)
    return fig


def png_bytes(fig, dpi: int = 90) -> bytes:
    """The figure rendered by Agg at ``dpi`` as PNG bytes: RGB when every pixel is opaque (the
    report's figures: a quarter less to filter and compress than matplotlib's RGBA), zlib level
    ``PNG_COMPRESS_LEVEL``, matplotlib's Software tag. A pyplot figure (e.g.
    ``graph.outputs.sweep_report``'s) is closed after."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    old = fig.dpi
    fig.dpi = dpi
    try:
        canvas.draw()
        rgba = np.asarray(canvas.buffer_rgba())
    finally:
        fig.dpi = old
    img = Image.fromarray(rgba, "RGBA")
    if rgba[..., 3].min() == 255:
        img = img.convert("RGB")
    info = PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    buf = io.BytesIO()
    img.save(buf, format="png", compress_level=PNG_COMPRESS_LEVEL, pnginfo=info, dpi=(dpi, dpi))
    if getattr(canvas, "manager", None) is not None:
        import matplotlib.pyplot as plt
        plt.close(fig)
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# Helpers of the notebooks (notebooks/tour.ipynb, notebooks/frontends.ipynb): they define nothing
# of their own, so what they need beyond the report's figures lives here.

def window_rmse_figure(errs: dict, width_s: float = 1.0):
    """Per-window RMSE (``rmse_windows``) of every estimate against time: position, rotation,
    velocity side by side (log scale)."""
    from graph.evaluation.metrics import rmse_windows
    t0, per = rmse_windows(errs, width_s)
    fig, axes = _subplots(1, 3, figsize=(14, 3.4), sharex=True)
    for c, (label, scale) in enumerate((("position RMSE [mm]", 1e3), ("rotation RMSE [deg]", 1.0),
                                        ("velocity RMSE [mm/s]", 1e3))):
        for name, v in per.items():
            kw = dict(color=_color(name), label=name, where="post", lw=1.2)
            if np.any(np.isfinite(v[:, c])):
                axes[c].step(np.append(t0, t0[-1] + width_s), scale * np.append(v[:, c], v[-1, c]), **kw)
        axes[c].set_yscale("log")
        axes[c].set_ylabel(label)
        axes[c].set_xlabel("t [s]")
        axes[c].grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"RMSE per {width_s:g} s window")
    fig.tight_layout()
    return fig


_POINT_STYLES = (dict(marker="o", mfc="none", ms=7, mew=1.2, color="#1f77b4"),
                 dict(marker="+", ms=9, mew=1.4, color="#d62728"),
                 dict(marker="x", ms=6, mew=1.2, color="#2ca02c"),
                 dict(marker=".", ms=5, color="#ff7f0e"))


def image_points(image, points: dict, texts=None, zoom_px=None, title: str = ""):
    """A camera image with point sets drawn over it.

    image: (H, W) uint8. points: label -> pixel array (..., 2), zero-indexed (pixel centres at
    integers, as ``imshow`` draws them); drawn in order with distinct markers. texts: optional
    (positions (n, 2) px, labels (n,)), e.g. tag ids at the tag centres. zoom_px: optional
    (x, y, half_width) adds a second panel magnified around (x, y), where sub-pixel offsets show.
    """
    panels = 1 if zoom_px is None else 2
    fig, axes = _subplots(1, panels, figsize=(6.5 * panels, 4.4), squeeze=False)
    for j, ax in enumerate(axes[0]):
        ax.imshow(image, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        for (label, px), st in zip(points.items(), _POINT_STYLES * 4):
            px = np.asarray(px, float).reshape(-1, 2)
            ax.plot(px[:, 0], px[:, 1], lw=0, label=label, **st)
        if texts is not None and j == 0:
            for (x, y), s in zip(np.asarray(texts[0], float).reshape(-1, 2), texts[1]):
                # above the point, so that a marker drawn there stays visible
                ax.annotate(str(s), (x, y), xytext=(0, 9), textcoords="offset points", color="yellow",
                            fontsize=8, ha="center", va="center", bbox=dict(fc="black", alpha=0.5, lw=0, pad=1))
        ax.set_xlim(-0.5, image.shape[1] - 0.5)
        ax.set_ylim(image.shape[0] - 0.5, -0.5)
    if zoom_px is not None:
        x, y, h = zoom_px
        axes[0, 1].set_xlim(x - h, x + h)
        axes[0, 1].set_ylim(y + h, y - h)
        axes[0, 1].set_title(f"around ({x:.0f}, {y:.0f}) px", fontsize=9)
        axes[0, 0].add_patch(Rectangle((x - h, y - h), 2 * h, 2 * h, fill=False, ec="yellow", lw=1))
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    axes[0, 0].set_xlabel("u [px]")
    axes[0, 0].set_ylabel("v [px]")
    fig.suptitle(title or "image points")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


def flow_tracks(image, p0_px, p1_px, inliers=None, scale: float = 1.0, title: str = ""):
    """KLT tracks p0 -> p1 (pixels (N, 2)) as arrows over the image of p1; arrows ``scale``
    times their length. inliers: optional (N,) bool, inliers green, outliers red."""
    p0 = np.asarray(p0_px, float).reshape(-1, 2)
    d = np.asarray(p1_px, float).reshape(-1, 2) - p0
    fig, ax = _subplots(figsize=(7.5, 5))
    ax.imshow(image, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
    groups = [(np.ones(len(p0), bool), "#ffdd00", f"tracks ({len(p0)})")] if inliers is None else [
        (np.asarray(inliers, bool), "#2ca02c", f"inliers ({int(np.sum(inliers))})"),
        (~np.asarray(inliers, bool), "#d62728", f"outliers ({int(np.sum(~np.asarray(inliers, bool)))})")]
    for sel, color, label in groups:
        if sel.any():
            ax.quiver(p0[sel, 0], p0[sel, 1], d[sel, 0], d[sel, 1], color=color, angles="xy",
                      scale_units="xy", scale=1.0 / scale, width=0.004, label=label)
            ax.plot(p0[sel, 0], p0[sel, 1], ".", ms=3, color=color)
    ax.set_xlim(-0.5, image.shape[1] - 0.5)
    ax.set_ylim(image.shape[0] - 0.5, -0.5)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title or f"flow tracks (arrows x{scale:g})")
    fig.tight_layout()
    return fig


def imu_samples(samples, frame_times=(), reference=None, reference_label: str = "reference", title: str = ""):
    """IMU samples (``frontends.core.measurements.ImuSamples``) as the zero-order hold the
    estimators integrate: gyro and accelerometer, each sample held to the next (the last to t1).
    frame_times: camera frame times drawn as vertical lines. reference: optional (t (M,),
    gyro (M, 3), accel (M, 3)) drawn as dots, e.g. the true rate and specific force plus bias."""
    fig, axes = _subplots(2, 3, figsize=(14, 5.5), sharex=True)
    t = np.append(samples.t, samples.t1)
    for r, (vals, unit, name) in enumerate(((samples.gyro, "rad/s", "gyro"), (samples.accel, "m/s²", "accel"))):
        for i in range(3):
            ax = axes[r, i]
            ax.step(t, np.append(vals[:, i], vals[-1, i]), where="post", color="C0", label="samples (held)")
            if reference is not None:
                ax.plot(reference[0], np.asarray(reference[1 + r])[:, i], "k.", ms=6, label=reference_label)
            for tf in frame_times:
                ax.axvline(tf, color="0.6", lw=0.6, ls=":")
            ax.set_ylabel(f"{name} {'xyz'[i]} [{unit}]")
            ax.grid(alpha=0.3)
    for i in range(3):
        axes[1, i].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title or f"IMU samples over [{samples.t0:.3f}, {samples.t1:.3f}) s")
    fig.tight_layout()
    return fig
