"""The layers import one way, computed from the source (ast), so a new import that closes a circle fails here.

* no circle among the modules of ``sdo/`` and ``analysis/`` (module-level and function-level imports alike:
  a function-local import hides a circle from Python, not from this test);
* ``analysis/`` never imports the engine (``sdo.orchestrate``, ``sdo.stages``) or JAX and the layers built on
  it, directly or through another module of this repository.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_ANALYSIS = ("sdo.orchestrate", "sdo.stages", "sdo.control", "sdo.model", "sdo.prior", "jax", "jaxlib",
                         "flax", "optax", "mujoco")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in ("sdo", "analysis"):
        for p in (ROOT / pkg).rglob("*.py"):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = p
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Every module named by an import anywhere in the file (repository modules resolved to the nearest
    module that exists; outside names kept as written)."""
    out: set[str] = set()
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(pkg[:len(pkg) - node.level + 1] + ([node.module] if node.module else [])) if node.level \
                else node.module
            targets = [base] + [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
        else:
            continue
        for t in targets:
            while t not in mods and "." in t and t.split(".")[0] in ("sdo", "analysis"):
                t = t.rsplit(".", 1)[0]
            if t != name:
                out.add(t)
    return out


def _graph():
    mods = _modules()
    return mods, {m: _imports(m, p, mods) for m, p in mods.items()}


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    _, graph = _graph()
    assert _circles(graph) == []


def test_the_check_sees_a_circle():
    # the check itself: a made-up graph with one circle and a chain
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _circles(g) == [["a", "b", "c"]]


def test_analysis_never_imports_the_engine_or_jax():
    mods, graph = _graph()
    bad = []
    for m in (m for m in mods if m.split(".")[0] == "analysis"):
        seen, todo = set(), [m]
        while todo:  # everything it imports, through the repository's modules
            for t in graph.get(todo.pop(), ()):
                if t not in seen:
                    seen.add(t)
                    todo.append(t)
        bad += [(m, t) for t in sorted(seen) if t.split(".")[0] != "analysis" and
                any(t == f or t.startswith(f + ".") for f in FORBIDDEN_IN_ANALYSIS)]
    assert bad == []
