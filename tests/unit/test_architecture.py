"""The house rules that the code's shape must keep (issue 13), read from the sources with ``ast``:

- no import circles among the project's modules (frontends/, graph/), and graph may import
  frontends but never the reverse;
- no source file in frontends/ or graph/ over 500 lines;
- gtsam imported only under graph/estimators/smoother/, numba only in */kernels*.py files.

What counts as an import of module A by module B: every ``import`` and ``from ... import``
statement anywhere in B's file -- at the top, inside functions and methods, under ``if
TYPE_CHECKING:`` or in ``try``/``except ImportError`` -- and ``importlib.import_module("A")`` /
``__import__("A")`` with a literal name. Relative imports are resolved against B's package.
``from P import n`` is an import of ``P.n`` when that is a module of the project, else of ``P``
(package ``__init__`` included). The parent packages that Python runs before a submodule are not
counted: their ``__init__`` runs first, whoever imports the submodule, so they close no circle.
"""
from __future__ import annotations

import ast
import functools
from pathlib import Path


from tests.conftest import ROOT

PACKAGES = ("frontends", "graph")
MAX_LINES = 500
GTSAM_HOME = "graph/estimators/smoother/"


def source_files(root: Path = ROOT) -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (root / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@functools.lru_cache(maxsize=None)      # each file parsed once per session
def imported_names(path: Path, module: str) -> list[tuple[str, tuple[str, ...], int]]:
    """(module imported, names taken from it, line) for every import in the file, anywhere in it;
    relative imports resolved against ``module``'s package."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, (), node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            out.append((base, tuple(a.name for a in node.names), node.lineno))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id == "__import__"))):
            out.append((node.args[0].value, (), node.lineno))
    return out


def import_graph(root: Path = ROOT) -> dict[str, dict[str, int]]:
    """module -> {project module it imports: first line}, over every source file."""
    files = {module_name(p, root): p for p in source_files(root)}
    graph: dict[str, dict[str, int]] = {m: {} for m in files}
    for mod, path in files.items():
        for target, names, line in imported_names(path, mod):
            hits = [f"{target}.{n}" for n in names if f"{target}.{n}" in files]
            if len(hits) < len(names) or not names:   # some names are attributes of target itself
                parts = target.split(".")
                while parts and ".".join(parts) not in files:   # import a.b.c: the module a.b.c
                    parts.pop()
                if parts:
                    hits.append(".".join(parts))
            for h in hits:
                if h != mod:
                    graph[mod].setdefault(h, line)
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _describe(comp, graph):
    return "; ".join(f"{a} -> {b} (line {graph[a][b]})" for a in comp for b in graph[a] if b in comp)


# ---- the checker itself, on a small tree of its own ------------------------------------------

def test_the_checker_sees_imports_inside_functions_relative_and_dynamic(tmp_path):
    (tmp_path / "frontends" / "core").mkdir(parents=True)
    (tmp_path / "graph").mkdir()
    for p in ("frontends/__init__.py", "frontends/core/__init__.py", "graph/__init__.py"):
        (tmp_path / p).write_text("")
    (tmp_path / "frontends/core/a.py").write_text("def f():\n    from . import b\n")
    (tmp_path / "frontends/core/b.py").write_text("from frontends.core.a import f\nimport numpy\n")
    (tmp_path / "graph/c.py").write_text("import importlib\nm = importlib.import_module('frontends.core.b')\n")
    g = import_graph(tmp_path)
    assert g["frontends.core.a"] == {"frontends.core.b": 2}
    assert g["frontends.core.b"] == {"frontends.core.a": 1}
    assert g["graph.c"] == {"frontends.core.b": 2}
    assert cycles(g) == [["frontends.core.a", "frontends.core.b"]]


# ---- the project -----------------------------------------------------------------------------

def test_no_import_circles():
    graph = import_graph()
    assert len(graph) > 50                       # the whole project was read
    found = cycles(graph)
    assert not found, "import circles: " + " | ".join(_describe(c, graph) for c in found)


def test_graph_imports_frontends_never_the_reverse():
    graph = import_graph()
    assert any(b.startswith("frontends") for a in graph if a.startswith("graph") for b in graph[a])
    back = [f"{a} -> {b} (line {line})" for a, deps in graph.items() if a.startswith("frontends")
            for b, line in deps.items() if b.split(".")[0] == "graph"]
    assert not back, "frontends imports graph: " + "; ".join(back)


@functools.lru_cache(maxsize=1)
def _lengths():
    return {p.relative_to(ROOT).as_posix(): len(p.read_text(encoding="utf-8").splitlines()) for p in source_files()}


def test_no_source_file_over_500_lines():
    long = {p: n for p, n in _lengths().items() if n > MAX_LINES}
    assert not long, f"over {MAX_LINES} lines: " + ", ".join(f"{p} ({n})" for p, n in sorted(long.items()))


def _importers(top: str) -> dict[str, list[int]]:
    out = {}
    for p in source_files():
        for target, _, line in imported_names(p, module_name(p)):
            if target.split(".")[0] == top:
                out.setdefault(p.relative_to(ROOT).as_posix(), []).append(line)
    return out


def test_gtsam_only_under_the_smoother():
    users = _importers("gtsam")
    assert users, "nothing imports gtsam: the check reads nothing"
    stray = {p: lines for p, lines in users.items() if not p.startswith(GTSAM_HOME)}
    assert not stray, f"gtsam imported outside {GTSAM_HOME}: {stray}"


def test_numba_only_in_kernels_files():
    users = _importers("numba")
    assert users, "nothing imports numba: the check reads nothing"
    stray = {p: lines for p, lines in users.items() if not Path(p).name.startswith("kernels")}
    assert not stray, f"numba imported outside */kernels*.py: {stray}"
