"""Running a sweep's tasks: in this process or on dask.distributed, resumable.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

from frontends.core.errors import FlightError, OutputError
from graph.sweep.collect import SweepResult, collect
from graph.sweep.spec import THREAD_ENV, FlightSpec, Scenario, SweepSpec
from graph.sweep.task import _record_path, read_record, run_task, write_record

log = logging.getLogger(__name__)


def _failure(task: dict, err: str, out_dir) -> tuple:
    from frontends.core.files import atomic_write_bytes
    from graph.outputs.contract import to_json
    rec = {"key": task["key"], "flight": task["flight_label"], "setting": task["setting"], "error": err,
           "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    try:
        atomic_write_bytes(Path(out_dir) / "runs" / "failed" / f"{task['key']}.json", (to_json(rec) + "\n").encode())
    except OSError:
        pass
    log.error("run %s (%s, %s) failed: %s", task["key"], task["flight_label"], task["setting"], err)
    return (task["key"], task["flight_label"], task["setting"], err)


def _cluster(n_workers: int):
    """A LocalCluster of single-threaded worker processes with BLAS pinned to one thread."""
    import dask
    from dask.distributed import LocalCluster

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    env.update(THREAD_ENV)
    env.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")   # workers: no start-up chatter on stderr
    # pre-spawn-environ is applied before the worker process starts, so numpy's OpenBLAS sees it.
    with dask.config.set({"distributed.nanny.pre-spawn-environ": env}):
        return LocalCluster(n_workers=int(n_workers), threads_per_worker=1, processes=True,
                            dashboard_address=None, silence_logs=logging.ERROR)


def run_sweep(spec: SweepSpec, out_dir, scheduler: str | None = None, n_workers: int = 2, progress=None,
              serial: bool = False, retries: int = 1, client=None) -> SweepResult:
    """Run every run of ``spec`` not finished yet, then collect all of them into the outputs.

    scheduler: None -> a LocalCluster of ``n_workers`` processes; "tcp://HOST:PORT" -> that
    cluster (its workers must be able to import tagsmooth and read file flights at the same
    paths). serial: run in this process instead. client: an existing ``dask.distributed.Client``.
    progress: ``progress(stage, done, total)``. retries: extra attempts for a run that raised
    (a dead worker is handled by the scheduler, which reschedules its run elsewhere).
    Interrupting (KeyboardInterrupt) keeps every finished run; calling again resumes.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / "sweep.json").is_file())):
        what = "is not a folder" if not out_dir.is_dir() else \
            f"holds files that are not a sweep's ({', '.join(sorted(p.name for p in out_dir.iterdir())[:3])})"
        raise OutputError(f"{out_dir}: sweep output folder {what}: choose an empty or new folder, or an earlier sweep's")
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    from frontends.core.files import atomic_write_bytes
    from graph.outputs.contract import to_json
    atomic_write_bytes(out_dir / "sweep.json", (to_json(spec.to_dict()) + "\n").encode())
    tasks = spec.tasks(out_dir)
    todo = [t for t in tasks if read_record(_record_path(out_dir, t["key"]), t["key"]) is None]
    res = SweepResult([], {}, out_dir, skipped=len(tasks) - len(todo))
    log.info("sweep %s: %d runs (%d flights x %d settings), %d finished already, %d to run",
             spec.name, len(tasks), len(spec.flights), len(spec.settings), res.skipped, len(todo))
    done = res.skipped
    if progress is not None:
        progress("sweep", done, len(tasks))

    def finished(task, rec):
        nonlocal done
        if not rec.get("written") or read_record(_record_path(out_dir, task["key"]), task["key"]) is None:
            # The worker could not write it (or wrote it on a disk this machine does not see).
            write_record(out_dir, {k: v for k, v in rec.items() if k not in ("written", "reused")})
        stale = out_dir / "runs" / "failed" / f"{task['key']}.json"
        if stale.exists():     # it failed once, and has now succeeded
            stale.unlink(missing_ok=True)
        if rec.get("reused"):
            res.skipped += 1
        else:
            res.computed += 1
        done += 1
        if progress is not None:
            progress("sweep", done, len(tasks))

    t0 = time.perf_counter()
    if todo and serial:
        res.where = "serial (this process)"
        for task in todo:
            try:
                rec = run_task(task)
            except KeyboardInterrupt:
                raise
            except Exception as e:   # one bad run does not end the sweep; it is listed and retried on resume
                res.failed.append(_failure(task, f"{type(e).__name__}: {e}", out_dir))
                continue
            finished(task, rec)
    elif todo:
        res.where, res.startup_s = _run_dask(todo, scheduler, n_workers, retries, client, finished, res, out_dir)
    res.wall_s = time.perf_counter() - t0
    collect(spec, out_dir, res, tasks)
    return res


def _run_dask(todo, scheduler, n_workers, retries, client, finished, res, out_dir):
    from dask.distributed import Client, as_completed

    t0 = time.perf_counter()
    cluster, own_client = None, client is None
    # Dask logs every worker start and stop at INFO through the root logger the CLI configures:
    # keep its warnings (a worker that died), not the chatter.
    dlog = logging.getLogger("distributed")
    old_level = dlog.level
    if dlog.getEffectiveLevel() < logging.WARNING:
        dlog.setLevel(logging.WARNING)
    if client is None:
        if scheduler is None:
            cluster = _cluster(n_workers)
            client = Client(cluster)
            where = f"LocalCluster, {n_workers} worker processes x 1 thread"
        else:
            try:
                client = Client(scheduler, timeout="20s")
            except OSError as e:
                raise FlightError(f"--scheduler {scheduler}: cannot connect: {e}") from None
            where = f"scheduler {scheduler}"
    else:
        where = f"client {client.scheduler.address}"
    startup = time.perf_counter() - t0 if cluster is not None else 0.0
    try:
        n = len(client.scheduler_info().get("workers", {}))
        log.info("sweep on %s (%d workers now)", where, n)
        # The dask key is the run key: the same run submitted twice (two clients, a resumed
        # sweep racing an old one) is computed once by the cluster.
        futures = {}
        for task in todo:
            fut = client.submit(run_task, task, key=f"tagsmooth-run-{task['key']}", pure=False, retries=retries)
            futures[fut] = task
        for fut in as_completed(list(futures)):
            task = futures.pop(fut)
            try:
                rec = fut.result()
            except Exception as e:   # the run raised on every attempt, or killed allowed-failures workers
                res.failed.append(_failure(task, f"{type(e).__name__}: {e}", out_dir))
                continue
            finally:
                fut.release()        # nothing of a finished run stays on the cluster to be recomputed
            finished(task, rec)
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()
        dlog.setLevel(old_level)
    return where, startup


def monte_carlo(scenario, n: int, out_dir, seed0: int = 0, settings: list | None = None, estimators=None,
                base_config: dict | None = None, scheduler=None, n_workers: int = 2, serial: bool = False,
                progress=None, client=None) -> SweepResult:
    """N simulated flights of ``scenario`` (a Scenario or a trajectory preset name), seeds
    seed0 .. seed0+n-1, through both estimators; ANEES with χ² bounds in summary.json and plotted
    (figures/anees_runs.png, figures/anees_time.png)."""
    if isinstance(scenario, str):
        scenario = Scenario(scenario)
    scenarios = scenario if isinstance(scenario, (list, tuple)) else [scenario]
    flights = [FlightSpec.simulated(s, seed) for s in scenarios for seed in range(seed0, seed0 + int(n))]
    spec = SweepSpec(flights, settings or [{}], estimators=estimators, base_config=base_config or {},
                     name=f"monte-carlo {', '.join(s.label for s in scenarios)} x{n}")
    return run_sweep(spec, out_dir, scheduler=scheduler, n_workers=n_workers, progress=progress, serial=serial,
                     client=client)
