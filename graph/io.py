"""Writing the run's outputs (DESIGN.md's output contract) so that nothing is ever half-written.

All files of a run go to a staging folder inside the output directory; ``commit()`` then moves
them into place with ``os.replace`` while SIGINT is held back, and removes contract files of an
earlier run that this run did not produce, so a directory holds one complete run, never a mix.
An interrupted run leaves the previous outputs untouched and removes its staging folder.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import tempfile
import threading
from pathlib import Path

import numpy as np

from .estimate import TrajectoryEstimate

CSV_HEADER = "t,x,y,z,qw,qx,qy,qz,vx,vy,vz"
# What a run owns in its output directory (anything else there is left alone).
OWNED = ("trajectories", "figures", "metrics.json", "report.html", "config.json", "summary.json")


class InterruptedAfterCommit(KeyboardInterrupt):
    """Ctrl-C arrived while a commit was moving files into place: the commit finished first,
    so the outputs in ``root`` are this run's, complete (the CLI says so)."""

    def __init__(self, root):
        super().__init__(str(root))
        self.root = root


def atomic_write_bytes(path, data: bytes) -> None:
    """Write a file through a temporary sibling and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def trajectory_csv(est: TrajectoryEstimate) -> str:
    q = est.quat_wxyz()
    rows = np.column_stack([est.t, est.p_world_body, q, est.v_world])
    lines = [CSV_HEADER]
    for r in rows:
        lines.append(",".join("nan" if not np.isfinite(v) else repr(float(v)) for v in r))
    return "\n".join(lines) + "\n"


def read_trajectory_csv(path) -> dict:
    """Read a contract CSV back: {'t', 'p', 'q_wxyz', 'v'} arrays (NaN where absent)."""
    path = Path(path)
    with open(path) as f:
        header = f.readline().strip()
    if header != CSV_HEADER:
        raise ValueError(f"{path}: header {header!r} is not {CSV_HEADER!r}")
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {"t": a[:, 0], "p": a[:, 1:4], "q_wxyz": a[:, 4:8], "v": a[:, 8:11]}


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def to_json(obj) -> str:
    def clean(o):
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.generic):
            return clean(o.item())
        return o
    return json.dumps(clean(obj), indent=2, default=_json_default, allow_nan=False)


class OutputDir:
    """Stage a run's outputs, then commit them all at once.

    >>> with OutputDir(out) as od:          # doctest: +SKIP
    ...     od.write_text("metrics.json", ...)
    ...     od.commit()
    """

    def __init__(self, root):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.stage, self.committed = None, False
        # a Ctrl-C between mkdtemp and the end of __init__ would leave the folder behind (no
        # __exit__ runs for an object never built): held, and the folder removed if it came
        try:
            with _sigint_held():
                self.stage = Path(tempfile.mkdtemp(prefix=".tagsmooth-staging-", dir=self.root))
        except KeyboardInterrupt:
            if self.stage is not None:
                shutil.rmtree(self.stage, ignore_errors=True)
            raise

    def path(self, rel: str) -> Path:
        p = self.stage / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_text(self, rel: str, text: str) -> Path:
        p = self.path(rel)
        p.write_text(text)
        return p

    def write_bytes(self, rel: str, data: bytes) -> Path:
        p = self.path(rel)
        p.write_bytes(data)
        return p

    def commit(self) -> None:
        """Move every staged file into place; drop owned files of an earlier run not produced now."""
        with _sigint_held(self.root):
            new = {p.relative_to(self.stage) for p in self.stage.rglob("*") if p.is_file()}
            for name in OWNED:
                old = self.root / name
                if old.is_dir():
                    for f in old.rglob("*"):
                        if f.is_file() and f.relative_to(self.root) not in new:
                            f.unlink()
                elif old.is_file() and Path(name) not in new:
                    old.unlink()
            for rel in sorted(new):
                dst = self.root / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(self.stage / rel, dst)
            self.committed = True
            shutil.rmtree(self.stage, ignore_errors=True)

    def discard(self) -> None:
        with _sigint_held():             # a second Ctrl-C must not leave half a staging folder
            shutil.rmtree(self.stage, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if not self.committed:
            self.discard()
        return False


@contextlib.contextmanager
def _sigint_held(root=None):
    """Defer SIGINT while files are being moved into place (main thread only); a deferred
    SIGINT is raised afterwards as ``InterruptedAfterCommit`` when the block completed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    old = signal.signal(signal.SIGINT, lambda s, f: pending.append(s))
    done = False
    try:
        yield
        done = True
    finally:
        signal.signal(signal.SIGINT, old)
        if pending:
            raise InterruptedAfterCommit(root) if done and root is not None else KeyboardInterrupt
