"""The run report's figures drawn in worker processes started at the beginning of a run.

``tagsmooth run`` spends its first seconds reading the log and running the estimators on one
core. Workers started then import matplotlib and warm its font and text caches on the other
core, so the main process never imports matplotlib; when the estimates are done they draw the
figures side by side (a figure is single-threaded: matplotlib's Agg renderer), while the main
process writes the CSVs. Measured on a 26 s flight with images on this 2-core machine: see the
README's "The whole run".

``FigureWorkers(n)`` starts them (spawned: a fresh interpreter, no inherited threads or locks of
gtsam, OpenCV or BLAS); ``draw(jobs)`` takes ``[(png name, plots function name, args)]`` (the
heaviest first; ``graph.outputs.report.figure_jobs`` gives the args as plain data, so a worker
imports numpy and matplotlib only: no scipy, OpenCV or estimator modules), deals them out in
turn, and returns ``{png name: bytes}`` in the order given;
``close()`` ends them. A worker that fails makes ``draw`` raise RuntimeError with its message (the
run then fails as it would in one process: exit 3); an interrupted main process takes its
daemonic workers with it, and a worker ignores SIGINT, so Ctrl-C prints one message, the main
process's. ``draw_here(jobs)`` is the same in this process (no workers: library callers, tests).
"""
from __future__ import annotations

import multiprocessing as mp

__all__ = ["FigureWorkers", "draw_here"]

NICE = 10          # the workers' niceness, added to the main process's


def draw_here(jobs) -> dict:
    from graph.outputs import plots
    return {name: plots.png_bytes(getattr(plots, fn)(*args)) for name, fn, args in jobs}


def _serve(conn) -> None:
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # the main process reports Ctrl-C
    import os
    # below the main process and the frontends' process: a worker's start-up (matplotlib's
    # import, its caches warmed: ~1 s of CPU) takes the cores they leave idle, not theirs
    # (the 26 s log: 5.2 -> 5.0 s a run, interleaved)
    os.nice(NICE)
    from graph.outputs import plots
    fig = plots.new_figure(figsize=(2, 2))                # fonts, text and Agg caches warm
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], label="warm")
    ax.legend(loc="upper right")
    plots.png_bytes(fig)
    while True:
        try:
            jobs = conn.recv()
        except (EOFError, OSError):
            return
        if jobs is None:
            return
        try:
            conn.send(("ok", list(draw_here(jobs).items())))
        except Exception as e:  # noqa: BLE001  (the main process re-raises it)
            conn.send(("error", f"{type(e).__name__}: {e}"))


class FigureWorkers:
    def __init__(self, n: int = 2):
        ctx = mp.get_context("spawn")
        self._conns, self._procs, self._pending = [], [], []
        for _ in range(max(1, int(n))):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child,), daemon=True, name="tagsmooth-figures")
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)

    def draw(self, jobs) -> dict:
        """jobs: [(name, plots function, args)], heaviest first: dealt out in turn (worker 0
        gets the 1st, 3rd, ...), so the heavy ones land on different workers."""
        self.submit(jobs)
        return self.collect()

    def submit(self, jobs) -> None:
        """``draw``'s first half: the jobs sent, the workers drawing from now on while the
        caller does other work (the run writes its CSVs and exports meanwhile); ``collect``
        waits for the PNGs. Several submits may come before one ``collect`` (the online
        figures go out while the offline smoother runs, the rest after it)."""
        jobs = list(jobs)
        share = [jobs[i::len(self._conns)] for i in range(len(self._conns))]
        for conn, part in zip(self._conns, share):
            conn.send(part)
        self._pending = self._pending + [[name for name, _, _ in jobs]]

    def pending(self) -> set:
        """The png names submitted and not yet collected."""
        return {name for names in self._pending for name in names}

    def collect(self) -> dict:
        """{png name: bytes} of the jobs of the submits since the last collect, in their order.
        Every answer is taken before a worker's error is raised, so the workers stay in step
        for the next jobs."""
        pending, self._pending = self._pending, []
        if not pending:
            raise RuntimeError("figure workers: collect() without submit()")
        got, errors = {}, []
        for _ in pending:
            for conn in self._conns:
                try:
                    status, out = conn.recv()
                except EOFError:
                    raise RuntimeError("figure worker: ended without an answer") from None
                if status == "ok":
                    got.update(out)
                else:
                    errors.append(out)
        if errors:
            raise RuntimeError(f"figure worker: {errors[0]}")
        return {name: got[name] for names in pending for name in names}

    def close(self) -> None:
        """End the workers: terminated (SIGTERM), not asked to exit, as they hold nothing to keep:
        an interpreter with matplotlib takes ~0.2 s to tear itself down, the end of every run."""
        for conn in self._conns:
            conn.close()
        for p in self._procs:
            p.terminate()
        for p in self._procs:
            p.join(timeout=2.0)
            if p.is_alive():
                p.kill()
                p.join()
        self._conns, self._procs = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
