"""The metrics as plain text (the console's table, the report's NEES cells): no matplotlib, so a
run's main process never imports it (its figures are drawn by ``graph.outputs.figworkers``)."""
from __future__ import annotations

import numpy as np

__all__ = ["metrics_table", "nees_text"]

_METRIC_COLUMNS = (("position_rmse_m", "pos RMSE [mm]", 1e3, 2), ("rotation_rmse_deg", "rot RMSE [deg]", 1.0, 3),
                   ("velocity_rmse_mps", "vel RMSE [mm/s]", 1e3, 1))


def nees_text(e: dict, key: str = "nees_pose") -> str:
    """Mean NEES, its 95 % chi-square interval and the verdict (``graph.evaluation.metrics``),
    e.g. '5.86 [5.81, 6.20] consistent'; '-' without one."""
    v = e.get(f"{key}_mean")
    if not isinstance(v, float) or not np.isfinite(v):
        return "-"
    lo, hi = e.get(f"{key}_interval") or (np.nan, np.nan)
    return f"{v:.2f} [{lo:.2f}, {hi:.2f}] {e.get(f'{key}_verdict', '')}".rstrip()


def metrics_table(m: dict) -> str:
    """The metrics of ``graph.outputs.report.compute_metrics`` (or metrics.json) as a plain-text table:
    one row per estimate, RMSE in mm / deg / mm/s (the README's units; metrics.json holds SI),
    the mean pose NEES with the 95 % chi-square interval of the mean of that many frames and its
    verdict (6 dof: about 6 for a consistent estimator), frames with truth out of all frames."""
    nees_title = "pose NEES, 95 % interval"
    head = (f"{'estimate':<20}" + "".join(f"{title:>17}" for _, title, _, _ in _METRIC_COLUMNS)
            + f"  {nees_title:<36}{'frames':>11}")
    rows = [head, "-" * len(head)]
    for name, e in m["estimates"].items():
        cells = "".join(f"{e[key] * scale:>17.{d}f}" if isinstance(e.get(key), float) and np.isfinite(e[key])
                        else f"{'-':>17}" for key, _, scale, d in _METRIC_COLUMNS)
        frames = f"{e.get('frames', 0)}/{e.get('frames_total', 0)}"
        rows.append(f"{name:<20}{cells}  {nees_text(e):<36}{frames:>11}")
    return "\n".join(rows)
