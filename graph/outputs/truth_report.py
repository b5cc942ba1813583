"""The run's comparison with the truth beyond the unaligned RMSE (``graph.evaluation.against_truth``)
in words: console lines and the report's section -- SE(3)-aligned RMSE, the alignment transform
(for a real log, the mat-to-Vicon offset), the NEES with the truth's own noise and its chi2
verdict, and the truth's time offset.
"""
from __future__ import annotations

import html

import numpy as np

__all__ = ["truth_text", "truth_html"]


def _num(v, scale=1.0, d=2) -> str:
    return f"{v * scale:.{d}f}" if isinstance(v, (int, float)) and v is not None and np.isfinite(v) else "-"


def _nees(e: dict | None) -> str:
    if not e or e.get("frames", 0) == 0:
        return "-"
    lo, hi = e["interval"]
    return f"{e['mean']:.2f} [{lo:.2f}, {hi:.2f}] {e['verdict']}"


def _offset(t: dict) -> str:
    off = t.get("time_offset")
    if off is None:
        return ""
    if "error" in off:
        return f"truth time offset: not estimated ({off['error']})"
    edge = " (at the edge of the search: [truth] max_time_offset_s)" if off.get("at_search_edge") else \
        "" if off.get("reliable", True) else " (unreliable: the signal has too little motion to time)"
    applied = t.get("time_offset_applied_s") or 0.0
    return (f"truth time offset: {1e3 * off['offset_s']:+.1f} ms ({off['signal']}, peak correlation "
            f"{off['peak_correlation']:.3f}){edge}; applied {1e3 * applied:+.1f} ms ([truth] time_offset_s)")


def truth_text(m: dict) -> str:
    """Console lines (empty without truth)."""
    t = m.get("truth")
    if not m.get("has_truth") or not t:
        return ""
    nz = t["noise"]
    lines = [f"aligned (SE(3), Umeyama as evo -a) and NEES with the truth's noise "
             f"({1e3 * nz['position_sigma_m']:.2f} mm, {np.degrees(nz['rotation_sigma_rad']):.3f} deg from "
             f"{nz.get('source', '[truth]')}; 6 dof, 95 % chi2 interval of the frames):"]
    for name, e in m["estimates"].items():
        a = e.get("aligned", {})
        lines.append(f"  {name:<18} aligned {_num(a.get('position_rmse_m'), 1e3)} mm "
                     f"{_num(a.get('rotation_rmse_deg'), 1, 3)} deg {_num(a.get('velocity_rmse_mps'), 1e3, 1)} mm/s; NEES "
                     f"{_nees(e.get('nees_truth_noise', {}).get('pose'))}, aligned "
                     f"{_nees(a.get('nees_truth_noise', {}).get('pose'))}")
    al = t.get("alignment")
    if al:
        x, y, z = (1e3 * v for v in al["translation_m"])
        lines.append(f"alignment truth <- estimate ({al['estimate']}): translation ({x:+.1f}, {y:+.1f}, {z:+.1f}) mm, "
                     f"rotation {al['rotation_deg']:.3f} deg")
    off = _offset(t)
    if off:
        lines.append(off)
    return "\n".join(lines)


def truth_html(m: dict) -> str:
    """The report's section (empty without truth)."""
    t = m.get("truth")
    if not m.get("has_truth") or not t:
        return ""
    rows = []
    for name, e in m["estimates"].items():
        a = e.get("aligned", {})
        cells = [html.escape(name), _num(a.get("position_rmse_m"), 1e3), _num(a.get("rotation_rmse_deg"), 1, 3),
                 _num(a.get("velocity_rmse_mps"), 1e3, 1), _nees(e.get("nees_truth_noise", {}).get("pose")),
                 _nees(a.get("nees_truth_noise", {}).get("pose"))]
        rows.append("<tr>" + "".join(f"<td>{html.escape(c) if i else '<b>' + c + '</b>'}</td>"
                                     for i, c in enumerate(cells)) + "</tr>")
    nz = t["noise"]
    al = t.get("alignment")
    al_txt = ""
    if al:
        x, y, z = (1e3 * v for v in al["translation_m"])
        al_txt = (f"<p>Alignment truth ← estimate ({html.escape(al['estimate'])}, {al['frames']} frames): "
                  f"translation ({x:+.1f}, {y:+.1f}, {z:+.1f}) mm, rotation {al['rotation_deg']:.3f}°. On a real log this "
                  "is the offset between the mat's frame and the truth's.</p>")
    off = _offset(t)
    return (f"<h2>Aligned, and NEES with the truth's noise</h2><p>SE(3) alignment by Umeyama (positions, as "
            f"<code>evo_ape -a</code>); NEES on P + R<sub>truth</sub> with the truth's own noise "
            f"({1e3 * nz['position_sigma_m']:.2f} mm, {np.degrees(nz['rotation_sigma_rad']):.3f}°, from "
            f"{html.escape(nz.get('source', '[truth]'))}), "
            "mean over the frames with its 95 % χ² interval (independent frames assumed: correlated errors widen "
            "the true spread).</p><table><tr><th>estimate</th><th>aligned position RMSE [mm]</th>"
            "<th>aligned rotation RMSE [deg]</th><th>aligned velocity RMSE [mm/s]</th><th>pose NEES, truth noise</th>"
            f"<th>pose NEES, truth noise, aligned</th></tr>{''.join(rows)}</table>{al_txt}"
            f"{'<p>' + html.escape(off) + '</p>' if off else ''}")
