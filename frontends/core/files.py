"""Files in and out, safely: only regular files are read, and only as much as a flight can need;
every file is written through a temporary sibling, synced, and renamed into place.

Reading a FIFO would hang, ``/dev/zero`` would fill the memory, a folder is not a file: such paths
are refused by ``check_regular`` before anything opens them (the caller's ``error`` class carries
its exit code: a flight log gives FlightError, a settings file ConfigError).
"""
from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path

from frontends.core.errors import InputError

MiB = 2**20


def check_regular(path, what: str, error=InputError, max_bytes: int | None = None) -> os.stat_result:
    """stat of ``path``, which must be an existing regular file of at most ``max_bytes``."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: {what}: no such file") from None
    except OSError as e:
        raise error(f"{path}: {what}: cannot read: {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{path}: {what}: is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or \
            stat.S_ISBLK(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file"
        raise error(f"{path}: {what}: is {kind}, not a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise error(f"{path}: {what}: {st.st_size / MiB:.1f} MiB, more than such a file can need "
                    f"({max_bytes / MiB:.0f} MiB)")
    return st


def read_text(path, what: str, error=InputError, max_bytes: int = 4 * MiB) -> str:
    """A small text file (settings, calibration): regular, bounded, UTF-8."""
    check_regular(path, what, error, max_bytes)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise error(f"{path}: {what}: cannot read: {e.strerror or e}") from None
    if len(data) > max_bytes:       # grew since the stat
        raise error(f"{path}: {what}: more than {max_bytes / MiB:.0f} MiB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: {what}: not UTF-8 text (byte {e.start})") from None


def atomic_write(path, write) -> None:
    """Write ``path`` through ``write(fileobj)`` into a temporary file beside it, synced to disk,
    then renamed over it: readers see the old file or the new one, never half of one. The file
    gets the usual mode (mkstemp makes it 0600)."""
    path = Path(path)
    d = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """``atomic_write`` of bytes, into a folder made if needed (the project's own output folders;
    a user's path to a file gets no folders made: ``atomic_write``)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(data))
