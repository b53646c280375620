"""The layout is the data flow: no import cycle anywhere in the package, and the two backends
never import each other (what both need lives in the shared layer)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import vanav
import vanav.filters
import vanav.graph

ROOTS = {"vanav": Path(vanav.__file__).parent, "vanav.filters": Path(vanav.filters.__file__).parent,
         "vanav.graph": Path(vanav.graph.__file__).parent}


def _modules() -> dict[str, Path]:
    """Every module of the installed package by dotted name (``filters/`` and ``graph/`` under
    their installed names)."""
    out = {}
    for pkg, root in ROOTS.items():
        for f in root.rglob("*.py"):
            rel = f.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if pkg == "vanav" and parts and parts[0] in ("filters", "graph"):
                continue  # a source checkout keeps them beside vanav/, not inside
            out[name] = f
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The package's modules that ``name`` imports, at module level or inside functions alike."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from P import m`` of a module m depends on m; of a name, on P itself
            subs = [f"{mod}.{a.name}" for a in node.names]
            targets = [t for t in subs if t in MODULES] or [mod]
            if any(t not in MODULES for t in subs):
                targets.append(mod)
        for t in targets:
            if t in MODULES and t != name:
                found.add(t)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycle() -> list[str] | None:
    """One import cycle, as the list of modules along it, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(GRAPH[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(GRAPH):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_the_walk_sees_the_whole_package():
    assert {"vanav.dataset", "vanav.streams", "vanav.filters.mekf", "vanav.graph.batch", "vanav.io.bagread"} <= set(MODULES)
    assert "vanav.streams" in GRAPH["vanav.dataset"] and "vanav.measurements" in GRAPH["vanav.filters.replay"]


def test_no_import_cycle_in_the_package():
    assert _cycle() is None, " -> ".join(_cycle())


@pytest.mark.parametrize("backend,other", [("vanav.filters", "vanav.graph"), ("vanav.graph", "vanav.filters")])
def test_a_backend_never_imports_the_other(backend, other):
    bad = sorted(f"{n} imports {m}" for n, ms in GRAPH.items() if n.startswith(backend) for m in ms
                 if m == other or m.startswith(other + "."))
    assert not bad, bad


def test_the_shared_layer_imports_no_backend_except_where_it_composes_them():
    # vanav.run composes the backends (MEKF first, then the batch from it), vanav.live runs them on
    # the vehicle, vanav.warm runs each once to compile it; nothing else of the shared layer may
    # depend on either
    bad = sorted(f"{n} imports {m}" for n, ms in GRAPH.items()
                 if not n.startswith(("vanav.filters", "vanav.graph", "vanav.live")) and n not in ("vanav.run", "vanav.warm")
                 for m in ms
                 if m.startswith(("vanav.filters", "vanav.graph")))
    assert not bad, bad


def test_the_stream_model_does_no_io():
    assert not {m for m in GRAPH["vanav.streams"] if m.startswith("vanav.io")}
