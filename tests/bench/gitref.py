"""A module of the package as it was at a git revision, for the old-against-new benchmarks
(bench_detect.py, bench_tagpose.py, ...), and the machine-speed gauge they print. Not a benchmark
itself.

Since the restructure of issue 13 (8382516) a module lives in a subpackage (``frontends/tags/
pose.py``) and imports the others absolutely; before it, the modules lay flat in ``frontends/``
and imported each other relatively (``from .flight import Tags``). The reference is imported as
``frontends._<name>_ref``, so a relative import looks for ``frontends.<old name>``: each old
name it can ask for is pointed at its new home first (the compiled kernels of the old single
``frontends/kernels.py`` at the modules that hold them now).
"""
from __future__ import annotations

import importlib
import importlib.util
import subprocess
import sys
import tempfile
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

GAUGE = "s = 0\nfor i in range(5_000_000):\n    s += i\n"


def gauge() -> float:
    """Seconds of the README's gauge: a pure-Python loop at module level (globals, as a script
    runs it; the same loop in a function takes ~0.45x as long): the machine's speed now."""
    import time
    t = time.perf_counter()
    exec(GAUGE, {})
    return time.perf_counter() - t

# old flat module -> where its contents live now
OLD_NAMES = {
    "frontends.flight": ("frontends.core.flight",),
    "frontends.calib": ("frontends.core.calib",),
    "frontends.geometry": ("frontends.core.geometry",),
    "frontends.measurements": ("frontends.core.measurements",),
    "frontends.kernels": ("frontends.core.kernels", "frontends.tags.kernels", "frontends.flow.kernels"),
}


def source_at(rev: str, paths) -> tuple[str, str]:
    """(path, text) of the first of ``paths`` that exists at ``rev``."""
    for path in paths:
        r = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True, text=True)
        if r.returncode == 0:
            return path, r.stdout
    raise SystemExit(f"none of {', '.join(paths)} exists at git revision {rev}")


def _point_old_names_at_new_homes():
    for old, homes in OLD_NAMES.items():
        if old in sys.modules:
            continue
        mods = [importlib.import_module(h) for h in homes]
        if len(mods) == 1:
            sys.modules[old] = mods[0]
        else:
            merged = types.ModuleType(old)
            for m in mods:
                merged.__dict__.update({k: v for k, v in vars(m).items() if not k.startswith("__")})
            sys.modules[old] = merged


def load_module(name: str, text: str):
    """Import ``text`` (a module's source) as ``frontends._<name>_ref``."""
    if "from ." in text:
        _point_old_names_at_new_homes()
    path = Path(tempfile.gettempdir()) / f"tagsmooth_{name}_ref.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"frontends._{name}_ref", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod
