"""A run's output folder that owns only what it wrote, switched to a new run by one rename.

Layout of ``OUT`` (what ``tagsmooth run --out OUT`` makes)::

    OUT/.tagsmooth/lock                    held (flock) by the run writing here
    OUT/.tagsmooth/runs/<id>/              one complete run each: its files and manifest.json
    OUT/.tagsmooth/current -> runs/<id>    the pointer: the run OUT shows
    OUT/<entry> -> .tagsmooth/current/<entry>   one link per top-level entry of the run
                                           (trajectories/, figures/, metrics.json, ...)

Readers open ``OUT/metrics.json`` or ``OUT/trajectories/smoother.csv`` as plain paths. A new run
writes everything into ``runs/<new id>/``, creates the links its entries need, and then swaps
``current`` by one ``rename``: at every moment the folder shows either the old run or the new
one, whole, whatever crashes, SIGTERM or second runs happen. Afterwards links of entries the new
run does not have are removed and the old run's folder deleted (a crash there leaves garbage
that the next run removes, never a mix).

Rules (issue 17):
- ``OUT`` must be absent, an empty folder, or a folder that holds an earlier run
  (``.tagsmooth/``); anything else (a file, a folder of the user's files, the input's folder)
  is refused before any work is done;
- a top-level entry whose name the run needs must be our own link: a real folder or a link
  elsewhere (``OUT/trajectories -> ~/data``) is refused, never followed, never emptied;
- files of the user's beside an earlier run are left alone; nothing outside ``.tagsmooth/`` is
  ever deleted except our own links;
- an input (flight, truth) inside ``OUT`` is refused;
- one run at a time: a second run into the same ``OUT`` fails at once with a clear message.

Errors are ``OutputError`` (a one-line ``FlightError``: exit code 1 on the command line).
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import secrets
import shutil
import signal
import threading
import time
from pathlib import Path

from frontends.core.errors import OutputError

HOME = ".tagsmooth"
MANIFEST = "manifest.json"
FORMAT = "tagsmooth-run"
VERSION = 1


class InterruptedAfterCommit(KeyboardInterrupt):
    """A signal arrived while a commit was switching to the new run: the commit finished first,
    so ``root`` shows this run, complete (the CLI says so)."""

    def __init__(self, root, signum: int = signal.SIGINT):
        super().__init__(str(root))
        self.root, self.signum = root, signum


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs (exit code 143)."""

    signum = signal.SIGTERM


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _is_within(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except (ValueError, OSError):
        return False


def _our_link(entry: Path, name: str) -> bool:
    return entry.is_symlink() and os.readlink(entry) == f"{HOME}/current/{name}"


class RunDir:
    """Open ``root`` for one run: check it, lock it, stage files, then ``commit()``.

    >>> with RunDir(out, inputs=[flight_path]) as rd:        # doctest: +SKIP
    ...     rd.write_text("metrics.json", "...")
    ...     rd.commit()

    Leaving the block without a commit (an error, Ctrl-C, SIGTERM) discards the staged files and
    leaves the earlier run untouched; a folder this run created is removed again.
    """

    def __init__(self, root, inputs=(), info: dict | None = None):
        self.root = Path(root)
        self.info = dict(info or {})
        self.committed = False
        self._lock_fd = None
        self._created_root = False
        self.stage: Path | None = None
        self._files: dict[str, dict] = {}
        self._check(inputs)
        try:
            with signals_held():       # a signal between mkdir and the lock leaves nothing behind
                self._open()
        except BaseException:          # including a signal held back during _open
            self.__exit__(None, None, None)
            raise

    # --- checks, before any work ---------------------------------------------------------------
    def _check(self, inputs) -> None:
        root = self.root
        if root.is_symlink() and not root.exists():
            raise OutputError(f"{root}: output folder is a broken link")
        if root.exists() and not root.is_dir():
            raise OutputError(f"{root}: output folder exists and is not a folder")
        for p in inputs:
            if p is not None and root.exists() and _is_within(Path(p), root):
                raise OutputError(f"{root}: output folder holds the input {p}: choose another --out")
        if not root.exists():
            return
        home = root / HOME
        if home.is_symlink() or (home.exists() and not home.is_dir()):
            raise OutputError(f"{home}: not a tagsmooth run folder (a link or a file): choose another --out")
        try:
            entries = sorted(os.listdir(root))
        except OSError as e:
            raise OutputError(f"{root}: output folder cannot be read: {e.strerror or e}") from None
        if not home.exists():
            if entries:
                shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
                raise OutputError(f"{root}: output folder holds files that are not a tagsmooth run's ({shown}): "
                                  "choose an empty or new folder, or the folder of an earlier run")
            return
        # an earlier run: the entries it linked must still be our links
        for name in self._linked_names():
            entry = root / name
            if entry.is_symlink() or entry.exists():
                if not _our_link(entry, name):
                    what = f"a link to {os.readlink(entry)}" if entry.is_symlink() else \
                        "a folder" if entry.is_dir() else "a file"
                    raise OutputError(f"{entry}: not written by tagsmooth ({what}): move it away or choose another --out")

    def _linked_names(self) -> list:
        """Top-level names the current run shows (from its manifest), plus the contract's."""
        names = {"trajectories", "figures", "metrics.json", "report.html", "config.json"}
        man = read_manifest(self.root)
        if man is not None:
            names |= {f["path"].split("/", 1)[0] for f in man.get("files", [])}
        return sorted(names)

    # --- lock and staging ------------------------------------------------------------------
    def _open(self) -> None:
        root, home = self.root, self.root / HOME
        try:
            if not root.exists():
                root.mkdir(parents=True)
                self._created_root = True
            (home / "runs").mkdir(parents=True, exist_ok=True)
            fd = os.open(home / "lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            self._undo_root()
            raise OutputError(f"{e.filename or root}: cannot create the output folder: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                who = _read_small(home / "lock")
                raise OutputError(f"{root}: another tagsmooth run is writing here ({who or 'pid unknown'}): "
                                  "wait for it to finish or choose another --out") from None
            raise OutputError(f"{root}: cannot lock the output folder: {e.strerror or e}") from None
        self._lock_fd = fd
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}".encode())
        self._collect_garbage()
        run_id = time.strftime("%Y%m%dT%H%M%S") + f"-{os.getpid()}-{secrets.token_hex(3)}"
        self.run_id = run_id
        self.stage = home / "runs" / run_id
        self.stage.mkdir()

    def _collect_garbage(self) -> None:
        """Runs that are not current (left by a crash or a kill) and stray pointer links."""
        home = self.root / HOME
        cur = _current_id(self.root)
        for p in (home / "runs").iterdir():
            if p.name != cur:
                _remove(p)
        for p in home.iterdir():
            if p.name.startswith(".current-"):
                _remove(p)

    def path(self, rel: str) -> Path:
        rel = _clean_rel(rel)
        p = self.stage / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        self._files[rel] = {}
        return p

    def write_bytes(self, rel: str, data: bytes) -> Path:
        p = self.path(rel)
        try:
            with open(p, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:              # a full disk, a quota: name the run's file, keep the earlier run
            raise OutputError(f"{self.root}: cannot write {rel}: {e.strerror or e}") from None
        self._files[_clean_rel(rel)] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        return p

    def write_text(self, rel: str, text: str) -> Path:
        return self.write_bytes(rel, text.encode())

    # --- the switch ----------------------------------------------------------------------------
    def commit(self) -> None:
        """Write the manifest, link the run's entries, switch ``current`` by one rename, then
        remove what the earlier run had and this one has not."""
        root, home = self.root, self.root / HOME
        files = []
        for rel in sorted(self._files):
            rec = self._files[rel]
            if not rec:     # written through path(): hash it now
                data = (self.stage / rel).read_bytes()
                rec = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            files.append({"path": rel, **rec})
        manifest = {"format": FORMAT, "version": VERSION, "id": self.run_id,
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **self.info, "files": files}
        with open(self.stage / MANIFEST, "w") as f:
            f.write(json.dumps(manifest, indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        for d in sorted({self.stage / Path(r).parent for r in self._files} | {self.stage}):
            _fsync_dir(d)
        names = sorted({r.split("/", 1)[0] for r in self._files})
        with signals_held(root):
            old = read_manifest(root)
            for name in names:                         # links first: they may dangle a moment
                entry = root / name
                if not _our_link(entry, name):
                    if entry.is_symlink() or entry.exists():
                        raise OutputError(f"{entry}: appeared during the run and is not tagsmooth's: nothing replaced")
                    os.symlink(f"{HOME}/current/{name}", entry)
            tmp = home / f".current-{self.run_id}"
            os.symlink(f"runs/{self.run_id}", tmp)
            os.replace(tmp, home / "current")          # the switch: one rename
            _fsync_dir(home)
            self.committed = True
            stale = {f["path"].split("/", 1)[0] for f in (old or {}).get("files", [])} - set(names)
            for name in stale:
                if _our_link(root / name, name):
                    (root / name).unlink()
            for p in (home / "runs").iterdir():
                if p.name != self.run_id:
                    _remove(p)
            _fsync_dir(root)

    def discard(self) -> None:
        with signals_held():
            if self.stage is not None and not self.committed:
                _remove(self.stage)
            self._undo_root()

    def _undo_root(self) -> None:
        """Remove the folder this run created, when it holds nothing but our bookkeeping."""
        if not self._created_root or self.committed:
            return
        with contextlib.suppress(OSError):
            home = self.root / HOME
            if home.is_dir():
                if any(p.name != self.run_id for p in (home / "runs").iterdir()):
                    return
                shutil.rmtree(home)
            self.root.rmdir()

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)     # releases the flock
            self._lock_fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            if not self.committed:
                self.discard()
        finally:
            self.close()
        return False


# --- reading a run folder ------------------------------------------------------------------------
def _current_id(root: Path) -> str | None:
    link = Path(root) / HOME / "current"
    if not link.is_symlink():
        return None
    target = os.readlink(link)
    return target.split("/", 1)[1] if target.startswith("runs/") else None


def read_manifest(root) -> dict | None:
    """The manifest of the run ``root`` shows, or None."""
    rid = _current_id(Path(root))
    if rid is None:
        return None
    try:
        return json.loads((Path(root) / HOME / "runs" / rid / MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def check_run_dir(root) -> dict:
    """The invariant of a run folder, for tests and tools: ``root`` shows exactly one complete
    run -- every file of the current manifest, with its size and hash, reachable through the
    top-level links -- and returns that manifest. Raises AssertionError otherwise."""
    root = Path(root)
    man = read_manifest(root)
    assert man is not None, f"{root}: no current run"
    for f in man["files"]:
        data = (root / f["path"]).read_bytes()
        assert len(data) == f["bytes"] and hashlib.sha256(data).hexdigest() == f["sha256"], f["path"]
    names = {f["path"].split("/", 1)[0] for f in man["files"]}
    for name in names:
        assert _our_link(root / name, name), name
    run = (root / HOME / "runs" / man["id"]).resolve()
    for sub in names:
        p = root / sub
        if p.is_dir():
            res = p.resolve()
            assert res == run / sub, (sub, "shows another run's folder", res)
            listed = {f["path"] for f in man["files"] if f["path"].startswith(sub + "/")}
            found = {str(q.relative_to(run)) for q in res.rglob("*") if q.is_file()}
            assert found == listed, (sub, found ^ listed)
    return man


# --- helpers ------------------------------------------------------------------------------------
def _clean_rel(rel: str) -> str:
    parts = Path(rel).parts
    if not parts or Path(rel).is_absolute() or any(p in ("..", "", ".") for p in parts) or parts[0] == HOME:
        raise ValueError(f"output path {rel!r} must be relative, inside the run")
    return "/".join(parts)


def _remove(p: Path) -> None:
    with contextlib.suppress(OSError):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _read_small(p: Path) -> str:
    try:
        with open(p, "rb") as f:
            return f.read(64).decode("ascii", "replace").strip()
    except OSError:
        return ""


@contextlib.contextmanager
def signals_held(root=None):
    """Defer SIGINT and SIGTERM while files are switched into place (main thread only). A
    deferred signal is raised afterwards: as ``InterruptedAfterCommit`` when the block completed
    and ``root`` is given, else as KeyboardInterrupt / Terminated."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    handler = lambda s, f: pending.append(s)
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    done = False
    try:
        yield
        done = True
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if pending:
            s = pending[0]
            if done and root is not None:
                raise InterruptedAfterCommit(root, s)
            raise Terminated() if s == signal.SIGTERM else KeyboardInterrupt()
