"""The progress protocol of the library's long loops (reading a log, the frontends, the
smoothers, the report, the bench, a sweep): a callable ``progress(stage, done, total)``, or None.

- ``total > 0``: ``done`` of ``total`` steps; the stage ends when ``done >= total``;
- ``total <= 0``: the total is unknown (one gtsam call, scipy's parse of a file);
  ``progress(stage, 1, 1)`` ends it (``stage`` below does both);
- a call with another stage ends the previous one.

Who listens decides what to show (``graph.app.progress.Progress`` on the command line).
"""
from __future__ import annotations

from contextlib import contextmanager

__all__ = ["stage"]


@contextmanager
def stage(progress, name: str):
    """A stage of unknown length around a block: ``with stage(progress, "optimize"): ...``
    (progress may be None). An exception leaves the stage open: the next stage, or the
    listener's close, ends it."""
    if progress is not None:
        progress(name, 0, 0)
    yield
    if progress is not None:
        progress(name, 1, 1)
