"""The progress protocol of the library's long loops (reading a log, the frontends, the
smoothers, the report, the bench, a sweep): a callable ``progress(stage, done, total)``, or None.

- ``total > 0``: ``done`` of ``total`` steps; the stage ends when ``done >= total``;
- ``total <= 0``: the total is unknown (one gtsam call, scipy's parse of a file);
  ``progress(stage, 1, 1)`` ends it;
- a call with another stage ends the previous one.

``stage(progress, name)`` wraps a block as a stage; code inside it that knows how far it is --
without being handed the callable, as a reader several calls deep -- reports with
``tick(done, total)``, which goes to the innermost open stage (none: nothing happens).
Who listens decides what to show (``graph.app.progress.Progress`` on the command line).
"""
from __future__ import annotations

import contextvars
from contextlib import contextmanager

__all__ = ["stage", "tick"]

_CURRENT = contextvars.ContextVar("tagsmooth_progress_stage", default=None)


@contextmanager
def stage(progress, name: str):
    """A stage around a block: ``with stage(progress, "optimize"): ...`` (progress may be None:
    then nothing is reported). An exception leaves the stage open: the next stage, or the
    listener's close, ends it."""
    if progress is None:
        yield
        return
    progress(name, 0, 0)
    token = _CURRENT.set((progress, name))
    try:
        yield
    finally:
        _CURRENT.reset(token)
    progress(name, 1, 1)


def tick(done: int, total: int = 0) -> None:
    """``done`` of ``total`` (0: unknown) in the innermost open ``stage``. Never ends it: the
    stage ends when its block does."""
    cur = _CURRENT.get()
    if cur is not None:
        progress, name = cur
        progress(name, min(done, total - 1) if total > 0 else done, total)
