"""The report's figures drawn cheaply (issue 16; graph.outputs.plots): a few ticks inside the
view on every axis, plain-number labels on log axes, opaque PNGs as RGB of the figure's size at
the given dpi (tests/system/test_figure_imports.py: what drawing them imports)."""
import io
from types import SimpleNamespace

import numpy as np
from PIL import Image

from graph.outputs import plots


def _errs(n=300, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 12.0, n)
    return {name: SimpleNamespace(t=t, nees_pose=rng.chisquare(6, n) * s)
            for name, s in (("ekf", 1.0), ("smoother", 3.0))}


def _png(data: bytes) -> Image.Image:
    img = Image.open(io.BytesIO(data))
    img.load()
    return img


def test_png_is_rgb_of_the_figure_size_at_the_dpi_and_keeps_the_pixels():
    fig = plots.nees(_errs())
    w, h = fig.get_size_inches()
    dpi = fig.dpi
    img = _png(plots.png_bytes(fig, dpi=50))
    assert img.mode == "RGB" and img.size == (round(w * 50), round(h * 50))
    assert fig.dpi == dpi != 50         # the figure's own dpi is restored
    ref = io.BytesIO()
    fig.savefig(ref, format="png", dpi=50)     # matplotlib's own (RGBA) rendering of the same figure
    assert np.array_equal(np.asarray(_png(ref.getvalue()).convert("RGB")), np.asarray(img))


def test_a_transparent_figure_keeps_its_alpha():
    fig = plots.nees(_errs())
    fig.patch.set_alpha(0.0)
    assert _png(plots.png_bytes(fig, dpi=30)).mode == "RGBA"


def test_every_axis_has_a_few_ticks_all_inside_its_view():
    figs = [plots.nees(_errs()), plots.latency_hist({"ekf": np.geomspace(2e-4, 3e-3, 500)}, 0.02)]
    for fig in figs:
        plots.png_bytes(fig)
        for ax in fig.axes:
            for axis in (ax.xaxis, ax.yaxis):
                lo, hi = sorted(axis.get_view_interval())
                locs = axis.get_majorticklocs()
                assert 2 <= len(locs) <= 9, (axis, locs)
                assert np.all((locs >= lo - 1e-9 * (hi - lo)) & (locs <= hi + 1e-9 * (hi - lo))), (locs, lo, hi)


def test_log_axes_are_labelled_with_plain_numbers_and_no_minor_ticks():
    fig = plots.latency_hist({"ekf": np.geomspace(2e-4, 3e-3, 500)}, 0.02)      # 0.2 .. 20 ms
    plots.png_bytes(fig)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels and all("$" not in s for s in labels)
    assert {"1", "10"} <= set(labels) and "2" in labels         # room for 1-2-5 on this axis
    assert len(ax.xaxis.get_minorticklocs()) == 0


def test_linear_ticks_keep_their_nice_steps():
    fig = plots.nees(_errs())
    plots.png_bytes(fig)
    locs = fig.axes[0].xaxis.get_majorticklocs()              # 0 .. 12 s
    steps = np.diff(locs)
    assert np.allclose(steps, steps[0]) and steps[0] in (1.0, 2.0, 2.5, 5.0)


def test_a_log_axis_within_one_decade_still_has_ticks_inside_its_view():
    fig = plots.latency_hist({"ekf": np.linspace(3.0e-3, 4.0e-3, 200)})      # 3 .. 4 ms
    plots.png_bytes(fig)
    axis = fig.axes[0].xaxis
    lo, hi = sorted(axis.get_view_interval())
    locs = axis.get_majorticklocs()
    assert len(locs) >= 2 and np.all((locs >= lo) & (locs <= hi)), (locs, lo, hi)
    assert all("$" not in t.get_text() for t in fig.axes[0].get_xticklabels())
