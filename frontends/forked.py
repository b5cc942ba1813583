"""The frontends in a process of their own, beside the estimators (a visual-inertial system's
frontend and backend threads, as VINS-Fusion and OpenVINS run them).

``forked_frames(pipe)`` yields what ``pipe.frames()`` yields, computed in a forked child
process and sent over a pipe in small batches, while the caller feeds the estimators: on a
machine with two cores the frontends (~1.4 ms a frame on numpy kernels) and the estimators
(~1.1 ms) overlap instead of adding up. The frames are the very same values (one code, one
library, its results pickled): a test holds them equal to the in-process ones, bit for bit.

- fork, not spawn: the child has the flight already (its images shared copy-on-write), nothing
  is read twice; it runs only the frontends (numpy, OpenCV), never gtsam.
- ``pipe.timings``, ``pipe.stats`` and ``pipe.reasons`` are set from the child's at the end, so the
  caller reads them as after ``pipe.frames()``.
- An exception of the frontends (a broken packet's ``FlightError``, anything else) is raised in
  the caller, with its type and message; a child that dies without a word raises RuntimeError.
- The child ignores SIGINT (the caller reports Ctrl-C, once) and takes SIGTERM's default; the
  caller terminates it when it stops reading early (an error, a signal, a closed generator) and
  at exit (a daemonic process); a child whose caller is gone ends at its next send.

``wanted(flight, cpus)`` decides: TAGSMOOTH_FRONTEND_PROCESS=0/1 forces it; otherwise a flight
with images and at least ``MIN_PACKETS`` packets on a machine with two cores or more, where
``fork`` exists.
"""
from __future__ import annotations

import copy
import multiprocessing as mp
import os
import signal
import time

__all__ = ["forked_frames", "wanted", "MIN_PACKETS", "BATCH"]

MIN_PACKETS = 300        # below this (~6 s at 50 Hz) the fork and the pickling are not worth it
BATCH = 8                # frames a message: ~10 ms of frontends; the estimators wait at most that


def wanted(flight, cpus: int | None = None) -> bool:
    raw = os.environ.get("TAGSMOOTH_FRONTEND_PROCESS", "").strip()
    if raw in ("0", "1"):
        return raw == "1" and "fork" in mp.get_all_start_methods()
    if raw:
        from frontends.core.errors import UsageError
        raise UsageError(f"TAGSMOOTH_FRONTEND_PROCESS={raw!r}: must be 0 or 1 (unset: automatic)")
    cpus = os.cpu_count() if cpus is None else cpus
    return (bool(getattr(flight, "has_images", False)) and len(flight) >= MIN_PACKETS
            and (cpus or 1) >= 2 and "fork" in mp.get_all_start_methods())


def _child(pipe, conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    batch = []
    try:
        t0 = time.perf_counter()
        for frame in pipe.frames():
            t1 = time.perf_counter()
            batch.append((frame, t1 - t0))
            t0 = t1
            if len(batch) >= BATCH:
                conn.send(("frames", batch))
                batch = []
                t0 = time.perf_counter()
        if batch:
            conn.send(("frames", batch))
        conn.send(("end", (pipe.timings, pipe.stats, pipe.reasons)))
    except BrokenPipeError:
        return                                       # the caller is gone
    except BaseException as e:  # noqa: BLE001  (raised again in the caller)
        try:
            if batch:                        # the frames before the error, as in one process
                conn.send(("frames", batch))
        except OSError:
            return
        _send_error(conn, e)
    finally:
        conn.close()


def _send_error(conn, e) -> None:
    try:
        # rebuilt as the pipe will rebuild it (its reduce): an exception whose args do not
        # rebuild it fails here, not in the caller
        copy.deepcopy(e)
        conn.send(("error", e))
    except Exception:  # noqa: BLE001  (an exception that does not pickle: its type and message)
        try:
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))
        except OSError:
            pass


PIPE_BYTES = 1 << 20       # ~600 frames (1.7 kB pickled each): the child runs ahead while the caller is busy


def _widen(conn) -> None:
    """The pipe's buffer from 64 kB (~38 frames) to PIPE_BYTES (Linux): with the default the child
    stalls whenever the caller is busy for more than ~40 ms (the start-up window's estimate, the
    held frames going through the estimators at once)."""
    try:
        import fcntl
        fcntl.fcntl(conn.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (ImportError, AttributeError, OSError):
        pass                                   # another platform, or a lower pipe-max-size: the default


def forked_frames(pipe):
    """Generator of ``(frame, frontend seconds)``, the frames of ``pipe.frames()`` computed in a
    forked child (see the module docstring)."""
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    _widen(recv)
    proc = ctx.Process(target=_child, args=(pipe, send), daemon=True, name="tagsmooth-frontends")
    proc.start()
    send.close()
    done = False
    try:
        while True:
            try:
                kind, value = recv.recv()
            except EOFError:
                proc.join(timeout=5.0)
                raise RuntimeError(f"frontends process ended without an answer (exit code {proc.exitcode})") from None
            if kind == "frames":
                yield from value
            elif kind == "end":
                pipe.timings, pipe.stats, pipe.reasons = value
                done = True
                return
            else:
                raise value
    finally:
        recv.close()
        if not done and proc.is_alive():
            proc.terminate()
        proc.join(timeout=5.0)
