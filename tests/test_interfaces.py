"""One interface idiom (docs/design.md, "Interfaces"): an interface is a `typing.Protocol`;
what every implementation must provide is an ``@abstractmethod``, shared defaults are plain
methods, and implementations subclass the protocol explicitly where they take its defaults.
No `abc.ABC` bases and no ``raise NotImplementedError`` placeholders."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PARTS = ("shaders", "bridge", "device", "trainer", "firmware", "bench")


def _sources():
    for part in PARTS:
        yield from sorted((ROOT / part).rglob("*.py"))


def _name(node: ast.expr) -> str:
    return node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", "")


def test_no_abc_bases_and_no_not_implemented_placeholders():
    found = []
    for path in _sources():
        tree = ast.parse(path.read_text(), str(path))
        where = path.relative_to(ROOT)
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                if any(_name(b) == "ABC" for b in node.bases) or any(
                        k.arg == "metaclass" and _name(k.value) == "ABCMeta"
                        for k in node.keywords):
                    found.append(f"{where}:{node.lineno} class {node.name}: an ABC base")
            elif isinstance(node, ast.Raise) and node.exc is not None:
                exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                if _name(exc) == "NotImplementedError":
                    found.append(f"{where}:{node.lineno}: raise NotImplementedError")
    assert not found, "use a typing.Protocol with @abstractmethod:\n" + "\n".join(found)


def test_the_interfaces_refuse_an_incomplete_implementation():
    import pytest

    from device.actuate import ActionSink
    from device.capture.source import FrameSource

    class NoSend(ActionSink):
        pass

    class NoFrames(FrameSource):
        pass

    for incomplete in (NoSend, NoFrames):
        with pytest.raises(TypeError, match="abstract"):
            incomplete()
