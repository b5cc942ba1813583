"""The self-calibration's outputs (issue 14; DESIGN.md's additions to the output contract):
metrics.json's ``"calibration"``, ``calibration.toml`` (a ``[calibration]`` section ``--config``
reads back, so the next flight starts from the estimate), the report's table of the given and
estimated calibration and the figure of the online estimates converging with +-3 sigma.

``result.calibration`` is the runner's ``{"plan", "estimates", "histories"}``
(``graph.runner._Calibrating.results``); nothing here runs when the plan estimates nothing.
"""
from __future__ import annotations

import html
import json
import math

import numpy as np

__all__ = ["calibration_metrics", "calibration_toml", "calibration_html", "toml_dumps"]

PREFERRED = ("smoother", "smoother_online", "ekf")      # calibration.toml: the first that estimated


def _given(plan) -> dict:
    """The given calibration's reported parts with the priors' sigmas (per axis)."""
    g = plan.given
    out = {"T_body_cam": np.asarray(g["T_body_cam"], float).tolist()}
    lay, sig = plan.layout, np.asarray(plan.prior_sigma, float)
    sigma = {"rotation_deg": None, "translation_m": None, "time_offset_imu_s": None, "time_offset_twist_s": None}
    if lay.mount:
        sigma["rotation_deg"] = [float(math.degrees(s)) for s in sig[:3]]
        sigma["translation_m"] = [float(s) for s in sig[3:6]]
    if plan.kind == "imu" or not lay.offset:
        out["time_offset_imu_s"] = float(g["time_offset_imu_s"])
    if plan.kind == "twist":
        out["time_offset_twist_s"] = float(g["time_offset_twist_s"])
    if lay.offset:
        key = "time_offset_imu_s" if plan.kind == "imu" else "time_offset_twist_s"
        if plan.startup is None:
            sigma[key] = float(sig[lay.i_d])
        else:        # the offset's prior is the start-up's (mean and sigma there), not the given value's
            su = out["startup"] = {k: (float(v) if isinstance(v, (int, float)) else v) for k, v in plan.startup.items()}
            su["prior_sigma_s"] = float(sig[lay.i_d])
            if plan.kind == "imu":
                su["prior_mean_s"] = float(plan.applied_imu_offset_s + plan.prior_mean[lay.i_d])
            else:
                su["prior_mean_s"] = float(plan.prior_mean[lay.i_d])
    out["sigma"] = sigma
    return out


def calibration_metrics(result) -> dict | None:
    """metrics.json's ``"calibration"``: ``{"given": {...}, "estimated": {name: {...}}}`` (the
    online estimators' values at the last frame), or None when nothing was estimated."""
    cal = getattr(result, "calibration", None) or {}
    plan = cal.get("plan")
    if plan is None or not plan.active:
        return None
    est = {n: e.to_dict() for n, e in cal.get("estimates", {}).items()}
    return {"given": _given(plan), "estimated": {n: est[n] for n in sorted(est, key=_order)}}


def _order(name: str) -> int:
    return PREFERRED.index(name) if name in PREFERRED else len(PREFERRED)


def calibration_toml(result) -> str | None:
    """calibration.toml: the run's calibration with the estimate of the first of ``PREFERRED``
    that estimated it, as a ``[calibration]`` section; None when nothing was estimated."""
    cal = getattr(result, "calibration", None) or {}
    ests = cal.get("estimates", {})
    names = [n for n in sorted(ests, key=_order)]
    if not names or cal.get("plan") is None or not cal["plan"].active:
        return None
    name = names[0]
    e = ests[name]
    table = e.calibration_table(result.flight.calib)
    sig = e.sigma()
    head = [f"# tagsmooth: the calibration estimated by '{name}' on flight {result.flight.name!r}",
            "# (read it back with --config; sigmas: " + json.dumps({k: v for k, v in sig.items() if v is not None}) + ")"]
    return "\n".join(head) + "\n" + toml_dumps({"calibration": table})


# --- a small TOML writer (tables of scalars, arrays, nested tables) -------------------------------

def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf") if math.isinf(f) else repr(f)
    if isinstance(v, str):
        return json.dumps(v)           # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, np.ndarray):
        return _value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise TypeError(f"toml_dumps: cannot write {type(v).__name__}")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def toml_dumps(d: dict, prefix: str = "") -> str:
    """TOML of a dict of tables (values None are left out; a dict value becomes a sub-table)."""
    lines, subs = [], []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    out = ""
    if prefix and (lines or not subs):
        out += f"[{prefix}]\n"
    if lines:
        out += "\n".join(lines) + "\n"
    for k, v in subs:
        out += ("\n" if out else "") + toml_dumps(v, f"{prefix}.{_key(k)}" if prefix else _key(k))
    return out


# --- the report ---------------------------------------------------------------------------------

def _mount_delta(T, T0):
    from frontends.core.geometry import so3_log
    T, T0 = np.asarray(T, float), np.asarray(T0, float)
    return np.degrees(so3_log(T[:3, :3] @ T0[:3, :3].T)), 1e3 * (T[:3, 3] - T0[:3, 3])


def calibration_html(m: dict) -> str:
    """The given and estimated calibration side by side (metrics.json's "calibration")."""
    c = m.get("calibration")
    if not c:
        return ""
    T0 = c["given"]["T_body_cam"]

    def fmt3(v, scale=1.0, d=3):
        return "–" if v is None else "(" + ", ".join(f"{scale * x:.{d}f}" for x in v) + ")"

    def row(name, e):
        rot, pos = _mount_delta(e["T_body_cam"], T0)
        s = e.get("sigma") or {}
        off = [f"{1e3 * e[k]:.2f} ± {1e3 * s[k]:.2f}" if s.get(k) is not None else f"{1e3 * e[k]:.2f}"
               for k in ("time_offset_imu_s", "time_offset_twist_s") if e.get(k) is not None]
        return (f"<tr><td><b>{html.escape(name)}</b></td><td>{fmt3(rot)} ± {fmt3(s.get('rotation_deg'))}</td>"
                f"<td>{fmt3(pos, 1, 2)} ± {fmt3(s.get('translation_m'), 1e3, 2)}</td>"
                f"<td>{'<br>'.join(off) or '–'}</td><td>{html.escape(json.dumps(e.get('applied', {})))}</td></tr>")

    rows = [row("given (prior)", c["given"])] + [row(n, e) for n, e in c["estimated"].items()]
    su = c["given"].get("startup")
    note = "" if not su else (f"<p>Start-up ({html.escape(str(su.get('what', '')))}, first {su['window_s']:.1f} s): "
                              f"{1e3 * su['offset_s']:.2f} ± {1e3 * su['sigma_s']:.2f} ms.</p>")
    return ("<h2>Calibration</h2><p>The mount's change from the given T_body_cam in the body frame (rotation "
            "vector, translation) and the time offsets, each ± 1 sigma; <i>applied</i>: whether the trajectory "
            "uses the part (it differs significantly from the given value, [selfcal] apply_p).</p>"
            "<table><tr><th>estimate</th><th>rotation [deg]</th><th>translation [mm]</th><th>time offset [ms]</th>"
            "<th>applied</th></tr>" + "".join(rows) + "</table>" + note)
