"""Collecting a sweep's records: the results table, per-setting statistics and ANEES.
"""
from __future__ import annotations

import csv
import io
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frontends.core.version import tagsmooth_version
from graph.evaluation.stats import anees_over_time, consistency
from graph.outputs.sweep_report import _figures, render_summary_html
from graph.sweep.spec import (
    ID_COLUMNS,
    METRIC_COLUMNS,
    RMSE_KEYS,
    SweepSpec,
)
from graph.sweep.task import _record_path, read_record

log = logging.getLogger(__name__)


def _table(records: list, setting_keys: list) -> list:
    rows = []
    for rec in records:
        for r in rec["rows"]:
            row = {"key": rec["key"], "scenario": rec["scenario"], "flight": rec["flight_label"], "seed": rec["seed"],
                   "setting_id": rec["setting_id"], "setting": rec["setting"], "estimator": r["estimator"]}
            for k in setting_keys:
                row[k] = rec["settings"].get(k)
            for k in METRIC_COLUMNS:
                row[k] = r.get(k)
            row["runtime_s"] = rec["runtime_s"]
            row["worker"] = rec["worker"]
            rows.append(row)
    return rows


def _csv_text(rows: list, columns: list) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def _write_parquet(rows: list, columns: list, path: Path) -> bool:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    try:
        table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:   # e.g. a setting column mixing strings and numbers
        log.warning("%s: not written (%s); results.csv has every row", path, e)
        return False
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return True


def _stats(v) -> dict:
    v = np.asarray([x for x in v if x is not None and np.isfinite(x)], float)
    if not v.size:
        return {"mean": None, "median": None, "worst": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "worst": float(v.max())}


def summarize(records: list) -> dict:
    """Per scenario, setting and estimator: RMSE statistics, ANEES with χ² interval, runtime."""
    groups: dict = {}
    for rec in records:
        for r in rec["rows"]:
            g = groups.setdefault((rec["scenario"], rec["setting_id"], r["estimator"]),
                                  {"scenario": rec["scenario"], "setting_id": rec["setting_id"],
                                   "setting": rec["setting"], "settings": rec["settings"],
                                   "estimator": r["estimator"], "rows": [], "runtime": []})
            g["rows"].append(r)
            g["runtime"].append(rec["runtime_s"])
    out = []
    for g in groups.values():
        rows, runtime = g.pop("rows"), g.pop("runtime")
        s = dict(g, runs=len(rows))
        for k in RMSE_KEYS:
            s[k] = _stats([r.get(k) for r in rows])
        s["nees_pose"] = consistency([r.get("nees_pose_mean") for r in rows], [r.get("nees_pose_n") for r in rows], 6)
        s["nees"] = consistency([r.get("nees_mean") for r in rows], [r.get("nees_n") for r in rows], 9)
        s["runtime_s"] = _stats(runtime)
        s["estimator_runtime_s"] = _stats([r.get("estimator_runtime_s") for r in rows])
        out.append(s)
    out.sort(key=lambda s: (s["scenario"], s["setting"], s["estimator"]))
    best = {}
    for s in out:   # the tuning answer: per scenario and estimator, the setting with the lowest mean position RMSE
        m = s["position_rmse_m"]["mean"]
        k = (s["scenario"], s["estimator"])
        if m is not None and (k not in best or m < best[k]["position_rmse_m"]):
            best[k] = {"scenario": s["scenario"], "estimator": s["estimator"], "setting": s["setting"],
                       "settings": s["settings"], "position_rmse_m": m, "anees_pose": s["nees_pose"].get("anees")}
    return {"groups": out, "best": list(best.values()), "runs": len(records)}


def collect(spec: SweepSpec, out_dir, res: SweepResult | None = None, tasks=None) -> SweepResult:
    """Read the records of ``spec``'s runs from ``out_dir`` and write results.csv (+ parquet),
    summary.json, figures/*.png and summary.html. Runs without a record are left out (and listed)."""
    from frontends.core.files import atomic_write_bytes
    from graph.outputs.contract import to_json

    out_dir = Path(out_dir)
    res = res or SweepResult([], {}, out_dir)
    tasks = tasks if tasks is not None else spec.tasks(out_dir)
    records = [r for r in (read_record(_record_path(out_dir, t["key"]), t["key"]) for t in tasks) if r is not None]
    setting_keys = sorted({k for s in spec.settings for k in s})
    res.table = _table(records, setting_keys)
    columns = list(ID_COLUMNS) + setting_keys + [c for c in METRIC_COLUMNS]
    atomic_write_bytes(out_dir / "results.csv", _csv_text(res.table, columns).encode())
    res.paths = {"results_csv": out_dir / "results.csv", "runs": out_dir / "runs"}
    if _write_parquet(res.table, columns, out_dir / "results.parquet"):
        res.paths["results_parquet"] = out_dir / "results.parquet"
    summary = summarize(records)
    mc = {}
    for scen, sid in sorted({(r["scenario"], r["setting_id"]) for r in records}):
        recs = [r for r in records if r["scenario"] == scen and r["setting_id"] == sid]
        for name in sorted({k for r in recs for k in r.get("nees_series", {})}):
            a = anees_over_time(recs, name)
            if a:
                mc.setdefault(f"{scen} | {recs[0]['setting']}", {})[name] = {
                    "runs": a["runs"], "steps": int(len(a["t"])), "fraction_inside": a["fraction_inside"]}
    summary.update({"name": spec.name, "monte_carlo_steps": mc, "missing": len(tasks) - len(records),
                    "computed": res.computed, "skipped": res.skipped, "failed": [list(f) for f in res.failed],
                    "wall_s": res.wall_s, "startup_s": res.startup_s, "where": res.where,
                    "version": tagsmooth_version()})
    res.summary = summary
    figs = _figures(records, summary)
    for name, data in figs.items():
        atomic_write_bytes(out_dir / "figures" / name, data)
    atomic_write_bytes(out_dir / "summary.json", (to_json(summary) + "\n").encode())
    meta = {"name": spec.name, "runs": len(records), "computed": res.computed, "skipped": res.skipped,
            "where": res.where, "wall_s": res.wall_s, "version": tagsmooth_version(), "failed": res.failed}
    atomic_write_bytes(out_dir / "summary.html", render_summary_html(summary, figs, meta).encode())
    res.paths.update({"summary_json": out_dir / "summary.json", "summary_html": out_dir / "summary.html"})
    return res


@dataclass
class SweepResult:
    """What ``run_sweep`` gives back. table: one row per run and estimator (results.csv)."""

    table: list
    summary: dict
    out_dir: Path
    computed: int = 0           # runs executed now
    skipped: int = 0            # runs whose record existed already
    failed: list = field(default_factory=list)   # (key, flight label, setting, error)
    wall_s: float = 0.0
    startup_s: float = 0.0      # cluster start (0 for serial or an external scheduler)
    where: str = ""
    paths: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed
