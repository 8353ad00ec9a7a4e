"""The sub-packages of ``maqp`` import one way: no cycle in the graph of imports between them (parsed with ast).

Two graphs: the imports run when a module is imported (module level) must be acyclic; so must every import,
function-level (lazy) ones included, apart from the lazy edges listed in :data:`LAZY_EXCEPTIONS`.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "maqp"

#: lazy (function-level) imports that still point up a layer: (from, to) -> why it is not yet moved
LAZY_EXCEPTIONS: dict[tuple[str, str], str] = {
    ("patch", "safety"): "patch.paste cuts hand masks out of photos with safety.composite's helpers",
    ("models", "train"): "models.execution reads the precision probe cache of train",
}


def _unit(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "maqp" and len(parts) > 1 else None


def _module(f: Path) -> str:
    parts = list(f.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@functools.lru_cache(maxsize=2)
def _parsed_graph(module_level: bool) -> dict[str, dict[str, set[str]]]:
    g: dict[str, dict[str, set[str]]] = {}
    for f in sorted(SRC.rglob("*.py")):
        if f.name == "__main__.py":  # an entry point (python -m maqp.train) may call the CLI
            continue
        u = _unit(_module(f))
        tree = ast.parse(f.read_text(encoding="utf-8"))
        nodes = [n for n in tree.body if not isinstance(n, ast.If)] + [
            c for n in tree.body if isinstance(n, ast.If) and "TYPE_CHECKING" not in ast.dump(n.test)
            for c in n.body] if module_level else list(ast.walk(tree))
        for n in nodes:
            if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.dump(n.test):
                continue
            targets = [a.name for a in n.names] if isinstance(n, ast.Import) else (
                [n.module] if isinstance(n, ast.ImportFrom) and n.module and n.level == 0 else [])
            for t in targets:
                v = _unit(t)
                if u and v and v != u:
                    g.setdefault(u, {}).setdefault(v, set()).add(str(f.relative_to(SRC.parent)))
    return g


def _graph(module_level: bool) -> dict[str, dict[str, set[str]]]:
    """The graph (a copy: callers may drop edges), parsed once per session."""
    return {a: {b: set(f) for b, f in e.items()} for a, e in _parsed_graph(module_level).items()}


def _cycles(g: dict[str, dict[str, set[str]]]) -> list[list[str]]:
    """Strongly connected components with more than one sub-package (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, {}):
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

    for v in sorted(set(g) | {w for e in g.values() for w in e}):
        if v not in index:
            visit(v)
    return out


def _explain(g: dict[str, dict[str, set[str]]], comp: list[str]) -> str:
    return "; ".join(f"{a} -> {b} ({', '.join(sorted(g[a][b])[:3])})" for a in comp for b in g.get(a, {})
                     if b in comp)


def test_no_import_cycle_at_module_level() -> None:
    g = _graph(module_level=True)
    assert g, "no imports found: the parser is broken"
    cycles = _cycles(g)
    assert not cycles, "import cycles between sub-packages: " + " | ".join(_explain(g, c) for c in cycles)


def test_no_import_cycle_with_lazy_imports_apart_from_the_listed_ones() -> None:
    g = _graph(module_level=False)
    for a, b in LAZY_EXCEPTIONS:
        g.get(a, {}).pop(b, None)
    cycles = _cycles(g)
    assert not cycles, "import cycles between sub-packages: " + " | ".join(_explain(g, c) for c in cycles)


def test_the_two_broken_cycles_stay_broken() -> None:
    g = _graph(module_level=False)
    assert "patch" not in g.get("adapt", {}), g.get("adapt", {}).get("patch")  # adapt builds on maqp.core
    assert "zoo" not in g.get("weights", {}), g.get("weights", {}).get("zoo")  # the resolver hook
    assert "core" in g["adapt"] and "core" in g["patch"]  # both build on the shared primitives
