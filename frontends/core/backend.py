"""Which implementation of the frontends' kernels runs: numpy (the default) or numba.

Each of ``frontends.{core,flow,tags}`` has its inner loops in two modules with the same
functions and the same results (to rounding): ``kernels`` (numpy, OpenCV, LAPACK: nothing to
compile, the default) and ``kernels_numba`` (compiled: ~1.7x faster frontends, but numba and
llvmlite add ~200 MB to an install and the first use on a machine compiles for 20-45 s). The
callers reach the active one through the namespaces here, ``backend.core``, ``backend.flow`` and
``backend.tags`` (``backend.flow.ransac_batch(...)``): ``select`` fills them with the functions of
one implementation, so a call costs one attribute lookup more than a module's and the two can be
switched in one process (the tests compare them frame by frame; the bench measures either).

Why a switch and not an import-time choice: the command decides, after the modules are
imported -- ``tagsmooth run`` wants no compile in a user's path, ``tagsmooth bench`` the
compiled speed when numba is installed -- and both implementations stay importable on their
own. The environment variable ``TAGSMOOTH_KERNELS`` (``numpy``, ``numba`` or ``auto``: numba
when it is installed) sets the implementation at start-up for every command (and for the
worker processes of a sweep, which inherit it); unset, it is numpy.
"""
from __future__ import annotations

import importlib
import importlib.util
import os

__all__ = ["IMPLEMENTATIONS", "core", "flow", "tags", "select", "active", "numba_available"]

IMPLEMENTATIONS = ("numpy", "numba")
_MODULES = {"numpy": "kernels", "numba": "kernels_numba"}


class KernelSet:
    """The functions of one package's kernels, from the implementation ``select`` chose."""

    def __init__(self, package: str):
        self._package = package

    def _load(self, impl: str) -> None:
        mod = importlib.import_module(f"{self._package}.{_MODULES[impl]}")
        for name in mod.__all__:
            setattr(self, name, getattr(mod, name))

    def __repr__(self) -> str:
        return f"<kernels of {self._package}: {_active}>"


core = KernelSet("frontends.core")
flow = KernelSet("frontends.flow")
tags = KernelSet("frontends.tags")
_active = ""


def numba_available() -> bool:
    """numba is installed (``pip install -e '.[fast]'``); not imported by asking."""
    return importlib.util.find_spec("numba") is not None


def select(impl: str = "numpy") -> str:
    """Make ``impl`` ("numpy", "numba", or "auto": numba when installed) the implementation of
    every kernel; returns the one chosen. "numba" without numba installed raises ImportError
    with what to install. Compiling happens on each kernel's first call (``pipeline.warm_up``
    triggers them all; numba caches the machine code next to the sources)."""
    global _active
    if impl == "auto":
        impl = "numba" if numba_available() else "numpy"
    if impl not in IMPLEMENTATIONS:
        raise ValueError(f"kernels: {impl!r} is not one of numpy, numba, auto")
    if impl == "numba" and not numba_available():
        raise ImportError("the compiled kernels need numba: pip install -e '.[fast]'")
    if impl != _active:
        for ks in (core, flow, tags):
            ks._load(impl)
        _active = impl
    return impl


def active() -> str:
    """The implementation in use: "numpy" or "numba"."""
    return _active


def _from_environment() -> tuple[str, str]:
    """The implementation TAGSMOOTH_KERNELS asks for, and what to tell the user when it cannot
    be had (the command line logs it; importing a module must not fail on a variable)."""
    raw = os.environ.get("TAGSMOOTH_KERNELS", "")
    impl = raw.strip().lower() or "numpy"
    if impl not in (*IMPLEMENTATIONS, "auto"):
        return "numpy", f"TAGSMOOTH_KERNELS={raw!r} is not one of numpy, numba, auto: the numpy kernels run"
    if impl == "numba" and not numba_available():
        return "numpy", "TAGSMOOTH_KERNELS=numba but numba is not installed (pip install -e '.[fast]'): the numpy kernels run"
    return impl, ""


_impl, environment_note = _from_environment()
select(_impl)
