"""Sweeps on Dask (issue 8): a real LocalCluster (no mocks), a worker killed mid-sweep, resume.

Flights are 3 s measurement-level simulations (frontends.sim.frames) so a run costs well under a
second; the cluster is started once for the module.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from frontends.core.errors import ConfigError  # noqa: E402
from graph.app import sweep_cli as sweep  # noqa: E402
from graph.evaluation.stats import chi2_interval  # noqa: E402
from graph.sweep import execute as sweep_execute  # noqa: E402
from graph.sweep.execute import monte_carlo, run_sweep  # noqa: E402
from graph.sweep.spec import FlightSpec, Scenario, SweepSpec  # noqa: E402

pytestmark = pytest.mark.slow      # sweeps of simulated flights, most on a Dask LocalCluster (0.5-10 s each here)

BOTH = ("vision", "ekf", "smoother_online", "smoother")
SCEN = Scenario("figure8", duration=3.0)
SHORT = Scenario("figure8", duration=2.0)


def spec_of(n_flights, settings=None, estimators=BOTH, scenario=SCEN, seed0=0):
    return SweepSpec([FlightSpec.simulated(scenario, s) for s in range(seed0, seed0 + n_flights)],
                     settings or [{}], estimators=estimators)


def records_on_disk(out) -> dict:
    return {p.stem: p for p in (Path(out) / "runs").glob("*.json")}


def read_csv(path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def client():
    from dask.distributed import Client
    cluster = sweep_execute._cluster(2)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()




# --- a real sweep on a LocalCluster ------------------------------------------------------------

@pytest.mark.system
def test_monte_carlo_on_local_cluster(client, tmp_path):
    """N simulated flights through both estimators on 2 worker processes: every run once, the
    table and summary consistent with the records, the same numbers as in this process."""
    out = tmp_path / "mc"
    n = 4
    res = monte_carlo(SHORT, n, out, client=client)
    assert res.ok and res.computed == n and res.skipped == 0
    recs = {k: json.loads(p.read_text()) for k, p in records_on_disk(out).items()}
    assert len(recs) == n
    assert len({r["worker"] for r in recs.values()}) >= 1
    assert all(r["worker"].split(":")[1] != str(os.getpid()) for r in recs.values())   # ran on workers
    assert all(r["blas_threads"] == "1" for r in recs.values())
    rows = read_csv(out / "results.csv")
    assert len(rows) == n * len(BOTH)
    assert len({(r["key"], r["estimator"]) for r in rows}) == len(rows)
    assert {r["estimator"] for r in rows} == set(BOTH)
    for r in rows:
        assert np.isfinite(float(r["position_rmse_m"])) and float(r["position_rmse_m"]) < 0.1
    # The summary's ANEES is the mean of every NEES value of every run, its interval chi2's.
    summ = json.loads((out / "summary.json").read_text())
    for g in summ["groups"]:
        vals = np.concatenate([[v for v in r["nees_series"][g["estimator"]]["nees_pose"] if v is not None]
                               for r in recs.values()])
        c = g["nees_pose"]
        assert c["n"] == vals.size
        assert c["anees"] == pytest.approx(vals.mean(), rel=1e-3)
        assert c["interval"] == pytest.approx(list(chi2_interval(6, vals.size)))
        assert (c["verdict"] == "consistent") == (c["interval"][0] <= c["anees"] <= c["interval"][1])
        rm = [float(r["position_rmse_m"]) for r in rows if r["estimator"] == g["estimator"]]
        assert g["position_rmse_m"]["worst"] == pytest.approx(max(rm))
        assert g["position_rmse_m"]["median"] == pytest.approx(float(np.median(rm)))
    # Vision poses are drawn from the covariance they carry: their NEES must be consistent.
    vis = next(g for g in summ["groups"] if g["estimator"] == "vision")
    assert vis["nees_pose"]["verdict"] == "consistent"
    for f in ("anees_runs.png", "anees_time.png"):
        assert (out / "figures" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "ANEES" in (out / "summary.html").read_text()
    # Done once, skipped after: the same sweep again computes nothing.
    again = monte_carlo(SHORT, n, out, client=client)
    assert again.computed == 0 and again.skipped == n
    assert read_csv(out / "results.csv") == rows


@pytest.mark.system
def test_same_work_on_an_existing_scheduler(client, tmp_path):
    """--scheduler tcp://HOST:PORT: the same tasks, the same records, on a cluster we did not start."""
    spec = spec_of(2, [{"smoother.huber_k": 3.0}], estimators=("vision", "ekf", "smoother"), scenario=SHORT, seed0=20)
    res = run_sweep(spec, tmp_path / "tcp", scheduler=client.scheduler.address)
    assert res.ok and res.computed == 2 and res.where == f"scheduler {client.scheduler.address}"
    workers = {a: pid for a, pid in client.run(os.getpid).items()}
    recs = [json.loads(p.read_text()) for p in records_on_disk(tmp_path / "tcp").values()]
    assert {int(r["worker"].split(":")[1]) for r in recs} <= set(workers.values())
    serial = run_sweep(spec, tmp_path / "serial", serial=True)
    a, b = read_csv(tmp_path / "tcp" / "results.csv"), read_csv(serial.paths["results_csv"])
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("runtime_s", "worker", "estimator_runtime_s",
                                                                   "step_median_ms")} for r in rows]
    assert strip(a) == strip(b)      # identical numbers from workers and from this process


@pytest.mark.system
def test_killed_worker_loses_nothing(client, tmp_path):
    """SIGKILL one worker process mid-sweep: its run in progress is redone elsewhere, finished
    runs are neither lost nor redone, and every run is in the table exactly once."""
    out = tmp_path / "kill"
    spec = spec_of(8, estimators=("vision", "ekf", "smoother"), scenario=SHORT, seed0=100)
    tasks = spec.tasks(out)
    state = {}

    def progress(stage, done, total):
        if done == 3 and not state:
            processing = client.processing()
            addr = max(processing, key=lambda a: len(processing[a]))
            pid = client.run(os.getpid, workers=[addr])[addr]
            state["running"] = {k.removeprefix("tagsmooth-run-") for k in processing[addr]}
            state["before"] = {k: (p.stat().st_mtime_ns, p.read_bytes()) for k, p in records_on_disk(out).items()}
            os.kill(pid, signal.SIGKILL)
            state["pid"] = pid

    res = run_sweep(spec, out, client=client, progress=progress)
    assert state["pid"] and state["running"], "the kill did not hit a worker with work"
    assert res.ok, res.failed
    assert res.computed + res.skipped == len(tasks)
    on_disk = records_on_disk(out)
    assert set(on_disk) == {t["key"] for t in tasks}
    for k, (mtime, data) in state["before"].items():      # finished before the kill: untouched
        assert on_disk[k].stat().st_mtime_ns == mtime and on_disk[k].read_bytes() == data
    assert state["running"] <= set(on_disk)               # the killed worker's runs finished elsewhere
    rows = read_csv(out / "results.csv")
    keys = [r["key"] for r in rows if r["estimator"] == "ekf"]
    assert sorted(keys) == sorted(t["key"] for t in tasks)   # each run exactly once
    assert len(rows) == 3 * len(tasks)
    deadline = time.monotonic() + 30                      # the nanny brought a worker back
    while len(client.scheduler_info()["workers"]) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    pids = set(client.run(os.getpid).values())
    assert state["pid"] not in pids and len(pids) == 2


# --- resume ------------------------------------------------------------------------------------

def test_interrupted_sweep_resumes_without_redoing(tmp_path):
    out = tmp_path / "resume"
    spec = spec_of(5, estimators=("vision", "smoother"), scenario=SHORT, seed0=50)

    def stop_after_two(stage, done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out, serial=True, progress=stop_after_two)
    first = {k: (p.stat().st_mtime_ns, p.read_bytes()) for k, p in records_on_disk(out).items()}
    assert len(first) == 2
    assert not list((out / "runs").glob(".*.tmp"))           # nothing half-written
    res = run_sweep(spec, out, serial=True)
    assert res.skipped == 2 and res.computed == 3 and res.ok
    now = records_on_disk(out)
    assert len(now) == 5
    for k, (mtime, data) in first.items():
        assert now[k].stat().st_mtime_ns == mtime and now[k].read_bytes() == data
    # A damaged record is not trusted: that run alone is redone.
    victim = sorted(now)[0]
    now[victim].write_text('{"format": "tagsmooth-sweep-run", "rows": [')
    res = run_sweep(spec, out, serial=True)
    assert res.computed == 1 and res.skipped == 4
    assert json.loads(now[victim].read_text())["key"] == victim
    assert len(read_csv(out / "results.csv")) == 5 * 2


def test_failed_run_is_listed_and_retried_on_resume(tmp_path):
    """A run that raises does not end the sweep; it is listed, has no record, and runs again."""
    out = tmp_path / "fail"
    junk = tmp_path / "junk.mat"
    junk.write_bytes(b"this is not a MAT file")
    spec = SweepSpec([FlightSpec.simulated(SHORT, 0), FlightSpec.file(junk)], estimators=("vision",))
    res = run_sweep(spec, out, serial=True)
    assert res.computed == 1 and len(res.failed) == 1
    assert "junk.mat" in res.failed[0][3]
    assert len(records_on_disk(out)) == 1 and len(list((out / "runs" / "failed").glob("*.json"))) == 1
    assert json.loads((out / "summary.json").read_text())["missing"] == 1
    res = run_sweep(spec, out, serial=True)
    assert res.skipped == 1 and len(res.failed) == 1


# --- the command line --------------------------------------------------------------------------

def _parser():
    p = argparse.ArgumentParser(prog="tagsmooth")
    sweep.add_sweep_parser(p.add_subparsers(dest="command"))
    return p


@pytest.mark.system
def test_cli_sweep_grid_serial(tmp_path, capsys):
    out = tmp_path / "cli"
    args = _parser().parse_args(["sweep", "--scenario", "hover", "--seeds", "7", "--duration", "2",
                                 "--grid", "imu.gyro_sigma=1e-3,4e-3", "--estimators", "vision", "ekf",
                                 "--serial", "--out", str(out)])
    args.quiet = False
    assert sweep.cmd_sweep(args) == 0
    rows = read_csv(out / "results.csv")
    assert len(rows) == 1 * 2 * 2
    assert {float(r["imu.gyro_sigma"]) for r in rows} == {1e-3, 4e-3}
    # The EKF's assumed gyro noise changes its answer; the flights (seeds) are the same.
    ekf = {(r["seed"], r["imu.gyro_sigma"]): float(r["position_rmse_m"]) for r in rows if r["estimator"] == "ekf"}
    assert ekf[("7", "0.001")] != ekf[("7", "0.004")]
    summ = json.loads((out / "summary.json").read_text())
    assert {b["estimator"] for b in summ["best"]} == {"vision", "ekf"}
    assert (out / "figures" / "settings.png").exists()
    text = capsys.readouterr().out
    assert "2 runs computed" in text
    args.quiet = True
    assert sweep.cmd_sweep(args) == 0                      # all finished: nothing to do


@pytest.mark.system
def test_cli_rejects_unknown_key_by_name(tmp_path):
    args = _parser().parse_args(["sweep", "--scenario", "hover", "--grid", "smoother.huberk=1,2", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="'smoother.huberk'"):
        sweep.cmd_sweep(args)
    args = _parser().parse_args(["sweep", "--scenario", "hover", "--set", "ekf.bogus=1", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="'ekf.bogus'"):
        sweep.cmd_sweep(args)


def test_image_level_scenario_runs_the_frontends(tmp_path):
    spec = SweepSpec([FlightSpec.simulated(Scenario("hover", duration=2.0, level="images"), 0)],
                     estimators=("vision", "ekf"))
    res = run_sweep(spec, tmp_path / "img", serial=True)
    assert res.ok
    rec = json.loads(next(iter(records_on_disk(tmp_path / "img").values())).read_text())
    assert rec["timing"]["frontends_s"] > 0.05             # detection and flow on 100 rendered images
    vis = next(r for r in res.table if r["estimator"] == "vision")
    assert vis["frames"] > 0.8 * vis["frames_total"] and vis["position_rmse_m"] < 0.05


def test_parquet_when_pyarrow_is_installed(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    res = run_sweep(spec_of(1, estimators=("vision",), scenario=SHORT), tmp_path / "pq", serial=True)
    t = pq.read_table(res.paths["results_parquet"]).to_pylist()
    assert [r["key"] for r in t] == [r["key"] for r in res.table]
    assert t[0]["position_rmse_m"] == pytest.approx(res.table[0]["position_rmse_m"])


def test_client_keeps_the_record_when_the_worker_cannot_write(tmp_path, monkeypatch):
    """A worker without the output folder (a cluster without a shared disk): the client writes
    the record it receives, so the run is still kept exactly once."""
    blocked = tmp_path / "not-a-dir"
    blocked.write_text("a file where the worker's output folder would be")
    spec = spec_of(2, estimators=("vision",), scenario=SHORT)
    tasks = spec.tasks
    monkeypatch.setattr(spec, "tasks", lambda out_dir=None: [dict(t, out_dir=str(blocked)) for t in tasks(out_dir)])
    res = run_sweep(spec, tmp_path / "out", serial=True)
    assert res.ok and res.computed == 2
    recs = records_on_disk(tmp_path / "out")
    assert set(recs) == {t["key"] for t in tasks()}
    assert all("written" not in json.loads(p.read_text()) for p in recs.values())
