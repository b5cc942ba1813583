"""The figures users expect (course reports' plots, plus what a smoother/filter comparison needs).

Every function takes plain arrays/containers, draws one figure and returns it; ``save_all``
writes them as PNG. No plotting happens inside estimation loops.
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from frontends.geometry import R_to_euler  # noqa: E402

COLORS = {"truth": "k", "vision": "#999999", "ekf": "#d62728", "ekf_twist": "#ff9896",
          "smoother_online": "#1f77b4", "smoother_fixed_lag": "#17becf", "smoother": "#2ca02c"}
STYLE = {"vision": dict(marker=".", ms=2, lw=0, alpha=0.6)}


def _color(name):
    return COLORS.get(name, None)


def _euler(R):
    out = np.full((len(R), 3), np.nan)
    ok = np.all(np.isfinite(R), axis=(1, 2))
    if ok.any():
        out[ok] = np.unwrap(R_to_euler(R[ok]), axis=0)
    return out


def states(estimates: dict, truth, title: str = ""):
    """x, y, z / roll, pitch, yaw / vx, vy, vz against time, truth and every estimate overlaid."""
    fig, axes = plt.subplots(3, 3, figsize=(14, 9), sharex=True)
    labels = [["x [m]", "y [m]", "z [m]"], ["roll [deg]", "pitch [deg]", "yaw [deg]"], ["vx [m/s]", "vy [m/s]", "vz [m/s]"]]
    series = []
    if truth is not None:
        series.append(("truth", truth.t, truth.p_world_body, _euler(truth.R_world_body), truth.v_world))
    for name, e in estimates.items():
        series.append((name, e.t, e.p_world_body, _euler(e.R_world_body), e.v_world))
    for name, t, p, eul, v in series:
        kw = dict(color=_color(name), label=name, lw=1.0 if name != "truth" else 1.6)
        kw.update(STYLE.get(name, {}))
        for i in range(3):
            axes[0, i].plot(t, p[:, i], **kw)
            axes[1, i].plot(t, np.degrees(eul[:, i]), **kw)
            if v is not None:
                axes[2, i].plot(t, v[:, i], **kw)
    for r in range(3):
        for c in range(3):
            axes[r, c].set_ylabel(labels[r][c])
            axes[r, c].grid(alpha=0.3)
    for c in range(3):
        axes[2, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(title or "states against truth")
    fig.tight_layout()
    return fig


def angular_rates(t, omega_meas, truth, title: str = "angular rates"):
    """Body angular rates of the vision twist against the truth's (when it has them)."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.2), sharex=True)
    for i, ax in enumerate(axes):
        if truth is not None and truth.omega is not None:
            ax.plot(truth.t, truth.omega[:, i], "k", lw=1.4, label="truth")
        ax.plot(t, omega_meas[:, i], ".", ms=2, color=COLORS["vision"], label="flow twist")
        ax.set_ylabel(f"w{'xyz'[i]} [rad/s]")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def top_view(estimates: dict, truth, tagmap):
    """The trajectory from above, over the mat (x down the mat, y to the right, as in the course)."""
    fig, ax = plt.subplots(figsize=(7, 8))
    corners = tagmap.corners_world(np.arange(tagmap.first_id, tagmap.first_id + tagmap.n_tags))
    for c in corners:
        x0, y0 = c[4, 0], c[4, 1]
        ax.add_patch(Rectangle((y0, x0), tagmap.tag_size, tagmap.tag_size, color="0.85", lw=0))
    if truth is not None:
        ax.plot(truth.p_world_body[:, 1], truth.p_world_body[:, 0], "k", lw=1.6, label="truth")
    for name, e in estimates.items():
        kw = dict(color=_color(name), label=name, lw=1.0)
        kw.update(STYLE.get(name, {}))
        ax.plot(e.p_world_body[:, 1], e.p_world_body[:, 0], **kw)
    ax.set_xlabel("y [m]")
    ax.set_ylabel("x [m] (down the mat)")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title("trajectory over the mat")
    fig.tight_layout()
    return fig


def errors_3sigma(errs: dict, estimates: dict):
    """Per-axis position and rotation errors (body-frame right error) with +-3 sigma bands."""
    names = [n for n in errs if estimates[n].cov is not None]
    if not names:
        names = list(errs)
    fig, axes = plt.subplots(len(names), 2, figsize=(14, 2.6 * len(names)), squeeze=False, sharex=True)
    for r, n in enumerate(names):
        e, est = errs[n], estimates[n]
        for c, (sl, unit, scale) in enumerate([(slice(3, 6), "m", 1.0), (slice(0, 3), "deg", np.degrees(1.0))]):
            ax = axes[r, c]
            for i, comp in enumerate("xyz"):
                ax.plot(e.t, scale * e.xi[:, sl][:, i], lw=0.9, label=f"{comp}")
                if est.cov is not None:
                    sig = np.sqrt(np.abs(np.diagonal(est.cov[:, sl, sl], axis1=1, axis2=2)[:, i]))
                    ax.fill_between(e.t, -3 * scale * sig, 3 * scale * sig, alpha=0.12, color=f"C{i}")
            ax.set_ylabel(f"{n}\n{'position' if c == 0 else 'rotation'} err [{unit}]", fontsize=8)
            ax.grid(alpha=0.3)
        axes[r, 0].legend(fontsize=7, ncol=3, loc="upper right")
    for c in range(2):
        axes[-1, c].set_xlabel("t [s]")
    fig.suptitle("errors (body frame) with ±3σ from the estimators' covariances")
    fig.tight_layout()
    return fig


def nees(errs: dict, dof: int = 6, p: float = 0.95):
    """Pose NEES against time with the per-frame chi-square bounds."""
    fig, ax = plt.subplots(figsize=(14, 3.5))
    lo, hi = chi2.ppf([(1 - p) / 2, (1 + p) / 2], dof)
    any_line = False
    for n, e in errs.items():
        if np.any(np.isfinite(e.nees_pose)):
            ax.semilogy(e.t, e.nees_pose, lw=0.8, color=_color(n), label=f"{n} (mean {np.nanmean(e.nees_pose):.1f})")
            any_line = True
    ax.axhline(lo, color="k", ls="--", lw=0.8)
    ax.axhline(hi, color="k", ls="--", lw=0.8, label=f"{int(p * 100)}% χ²({dof}) bounds")
    ax.axhline(dof, color="k", lw=0.6, alpha=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"pose NEES ({dof} dof)")
    if any_line:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def latency_hist(latencies: dict, period_s: float | None = None):
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for n, v in latencies.items():
        v = 1e3 * np.asarray(v)
        if v.size:
            ax.hist(v, bins=np.logspace(np.log10(max(v.min(), 1e-3)), np.log10(v.max() + 1e-3), 50), alpha=0.6,
                    color=_color(n), label=f"{n}: median {np.median(v):.2f} ms, p99 {np.percentile(v, 99):.2f} ms")
    if period_s:
        ax.axvline(1e3 * period_s, color="k", ls="--", lw=0.8, label=f"frame period {1e3 * period_s:.0f} ms")
    ax.set_xscale("log")
    ax.set_xlabel("per-frame update [ms]")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    ax.set_title("online latency per frame")
    fig.tight_layout()
    return fig


def png_bytes(fig, dpi: int = 90) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()
