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
    nodes = tree.body if top_level_only else _walk_outside_type_checking(tree)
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


def _is_type_checking(test: ast.expr) -> bool:
    """``if TYPE_CHECKING:`` or ``if typing.TYPE_CHECKING:``."""
    if isinstance(test, ast.Name):
        return test.id == "TYPE_CHECKING"
    return isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"


def _walk_outside_type_checking(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node of ``tree`` except the bodies of ``if TYPE_CHECKING:`` blocks (never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            todo.extend([node.test, *node.orelse])
            continue
        todo.extend(ast.iter_child_nodes(node))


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


# Import circles still standing, each with why it is not broken yet. A circle is matched by
# its exact set of modules, so a new circle, or a module joining one of these, fails the test;
# an entry that no longer matches a circle must be removed.
KNOWN_CYCLES: dict[frozenset[str], str] = {
    # none today: an entry is a circle that cannot be broken yet, with the reason
}


def _module_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere (outside ``if TYPE_CHECKING:``)."""
    modules = _sources()
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        targets = {_resolve(n, modules) for n in _imports(module, path, top_level_only=False)}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


def test_no_import_cycles_between_modules() -> None:
    """Every import counts, function-local ones too: a lazy import does not hide a circle."""
    cycles = [frozenset(c) for c in _strongly_connected(_module_graph())]
    new = [c for c in cycles if c not in KNOWN_CYCLES]
    assert not new, "import cycles:\n" + "\n".join(" -> ".join(sorted(c)) for c in new)
    gone = [c for c in KNOWN_CYCLES if c not in cycles]
    assert not gone, "KNOWN_CYCLES lists circles that are gone; remove:\n" + "\n".join(
        " -> ".join(sorted(c)) for c in gone)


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


def test_the_checker_sees_a_circle_made_by_a_function_local_import(tmp_path: Path) -> None:
    """A function-local import closes a circle; one under ``if TYPE_CHECKING:`` does not."""
    (tmp_path / "a.py").write_text("import pkg.b\n")
    (tmp_path / "b.py").write_text("def f():\n    from pkg import a\n")
    (tmp_path / "c.py").write_text("from typing import TYPE_CHECKING\nimport pkg.a\n"
                                   "if TYPE_CHECKING:\n    from pkg.d import D\n")
    (tmp_path / "d.py").write_text("def g():\n    import pkg.c\n")
    modules = {f"pkg.{n}": tmp_path / f"{n}.py" for n in "abcd"}
    graph = {m: {t for t in (_resolve(n, modules) for n in _imports(m, p, top_level_only=False))
                 if t is not None and t != m}
             for m, p in modules.items()}
    assert graph["pkg.c"] == {"pkg.a"}
    assert _strongly_connected(graph) == [{"pkg.a", "pkg.b"}]


# --- trainer/'s layers (issue 28; docs/design.md, "Layers inside trainer/") ---------------

# Lowest first. A module of trainer/ may import its own layer and the layers before it here,
# never one after it; every import counts, function-local ones too.
TRAINER_LAYERS: tuple[tuple[str, str], ...] = (
    ("library", "trainer.library"),    # what trains, serves and routes
    ("hosts", "trainer.hosts"),        # the computers the device watches
    ("lab", "trainer.lab"),            # the thesis experiments
    ("services", "trainer.services"),  # HOST with its console, NEXUS
    ("commands", "trainer.commands"),  # the trainer's `pinfactory` subcommands
)
# Modules of trainer/ in no layer, each with why.
TRAINER_OUTSIDE_LAYERS: dict[str, str] = {
    "trainer": "the package; installs the old-name aliases of trainer.moved_modules",
    "trainer.moved_modules": "old module names as aliases, for runs and configs written before",
    "trainer.cli": "the old entry point's shim",  # pinfactory-move: keep
}


# Imports that break the order and cannot be undone yet: (module, imported module) -> why.
# Matched exactly; an entry that no longer matches must be removed.
KNOWN_LAYER_EXCEPTIONS: dict[tuple[str, str], str] = {
    # none: an entry is an upward import that cannot be removed yet, with the reason
}


def _layer(module: str) -> int | None:
    for i, (_, package) in enumerate(TRAINER_LAYERS):
        if module == package or module.startswith(package + "."):
            return i
    return None


def _layer_violations(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for module, targets in sorted(graph.items()):
        if module != "trainer" and not module.startswith("trainer."):
            continue
        here = _layer(module)
        if here is None:
            if module not in TRAINER_OUTSIDE_LAYERS:
                out.append(f"{module} is in no layer of trainer/ (see TRAINER_LAYERS)")
            continue
        for target in sorted(targets):
            there = _layer(target)
            known = (module, target) in KNOWN_LAYER_EXCEPTIONS
            if there is not None and there > here and not known:
                out.append(f"{module} imports {target} ({TRAINER_LAYERS[here][0]} may not "
                           f"import {TRAINER_LAYERS[there][0]})")
    return out


def test_trainer_layers_import_only_downward() -> None:
    graph = _module_graph()
    violations = _layer_violations(graph)
    assert not violations, "\n".join(violations)
    gone = [f"{m} -> {t}" for m, t in KNOWN_LAYER_EXCEPTIONS if t not in graph.get(m, ())]
    assert not gone, ("KNOWN_LAYER_EXCEPTIONS lists imports that are gone; remove:\n"
                      + "\n".join(gone))


def _folder(module: str) -> str:
    """A module's folder inside its layer (``trainer.library.graph``; ``trainer.library`` for
    the layer's own modules)."""
    parts = module.split(".")
    return ".".join(parts[:3]) if len(parts) > 3 or _is_package(module) else ".".join(parts[:2])


def _is_package(module: str) -> bool:
    return (ROOT / module.replace(".", "/") / "__init__.py").exists()


def test_no_import_cycles_between_folders_of_trainer() -> None:
    """graph/synth once sat under graph/ and imported routing/, which imports graph/: a
    circle of folders that no module-level cycle shows. Folders point one way too."""
    graph: dict[str, set[str]] = {}
    for module, targets in _module_graph().items():
        if _layer(module) is None:
            continue
        src = _folder(module)
        graph.setdefault(src, set()).update(
            _folder(t) for t in targets if _layer(t) is not None and _folder(t) != src
            and (module, t) not in KNOWN_LAYER_EXCEPTIONS)
    cycles = _strongly_connected(graph)
    assert not cycles, "folder cycles:\n" + "\n".join(" -> ".join(sorted(c)) for c in cycles)


def test_the_layer_check_refuses_an_upward_import(tmp_path: Path) -> None:
    """A function-local import from a lower layer to a higher one fails the layer rule."""
    (tmp_path / "low.py").write_text("def f():\n    from trainer.lab.calf import modes\n")
    (tmp_path / "modes.py").write_text("")
    (tmp_path / "high.py").write_text("import trainer.library.low\n")
    modules = {"trainer.library.low": tmp_path / "low.py",
               "trainer.lab.calf.modes": tmp_path / "modes.py",
               "trainer.lab.high": tmp_path / "high.py"}
    graph = {m: {t for t in (_resolve(n, modules) for n in _imports(m, p, top_level_only=False))
                 if t is not None and t != m}
             for m, p in modules.items()}
    assert _layer_violations(graph) == [
        "trainer.library.low imports trainer.lab.calf.modes (library may not import lab)"]
    graph["trainer.stray"] = set()
    assert _layer_violations(graph)[-1] == "trainer.stray is in no layer of trainer/ (see " \
        "TRAINER_LAYERS)"
