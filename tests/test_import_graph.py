"""The parts' import graph: dependencies point one way and no module imports itself round.

Read statically from the sources (every import statement, function-local ones included), so
a lazy import that breaks the rules is caught as surely as a top-level one.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PARTS = ("shaders", "bridge", "device", "trainer", "firmware")

# part -> the project parts it may import (itself included).
ALLOWED_PARTS: dict[str, set[str]] = {
    "shaders": {"shaders"},
    "bridge": {"bridge"},
    "device": {"device", "shaders", "bridge"},
    "trainer": {"trainer", "device", "shaders", "bridge"},
    "firmware": {"firmware", "device", "shaders", "bridge"},
}
DESKTOP_ONLY = {"torch", "gymnasium", "stable_baselines3", "sb3_contrib", "minigrid"}
# part -> third-party top-level packages it must never import.
FORBIDDEN_LIBRARIES: dict[str, set[str]] = {
    "shaders": DESKTOP_ONLY | {"OpenGL"},
    "bridge": DESKTOP_ONLY | {"OpenGL"},
    "device": DESKTOP_ONLY,
    "firmware": DESKTOP_ONLY,
    "trainer": set(),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for part in PARTS for p in sorted((ROOT / part).rglob("*.py"))}


def _imports(module: str, path: Path, *, top_level_only: bool) -> Iterator[str]:
    """Absolute names each import statement of ``module`` refers to."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                yield f"{base}.{alias.name}" if alias.name != "*" else base


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module a name refers to (``pkg.func`` -> ``pkg``), or None."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def test_parts_import_only_what_the_design_allows() -> None:
    modules = _sources()
    violations = []
    for module, path in modules.items():
        part = module.split(".")[0]
        for name in _imports(module, path, top_level_only=False):
            top = name.split(".")[0]
            if top in PARTS and top not in ALLOWED_PARTS[part]:
                violations.append(f"{module} imports {name} ({part} may not import {top})")
            if top in FORBIDDEN_LIBRARIES[part]:
                violations.append(f"{module} imports {name} ({part} never imports {top})")
    assert not violations, "\n".join(violations)


def test_no_import_cycles_between_modules() -> None:
    modules = _sources()
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        targets = {_resolve(n, modules) for n in _imports(module, path, top_level_only=True)}
        graph[module] = {t for t in targets if t is not None and t != module}
    cycles = _strongly_connected(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(sorted(c)) for c in cycles)


def _strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's algorithm; returns every component with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_checker_sees_a_forbidden_import(tmp_path: Path) -> None:
    """The walk finds function-local and relative imports, so the rules above can fail."""
    src = tmp_path / "mod.py"
    src.write_text("def f():\n    import torch\n    from .codecs import Vector\n")
    names = set(_imports("bridge.mod", src, top_level_only=False))
    assert names == {"torch", "bridge.codecs.Vector"}
    assert set(_imports("bridge.mod", src, top_level_only=True)) == set()
