"""``"package.module:attribute"`` specs, resolved in one place.

Plug-in registries (capture sources, action sinks), deferred schema kinds, graph unit entries,
HOST service entries and the config reference all name code as ``"module:attribute"``
(``"module:Class.method"`` reaches an attribute of an attribute). :func:`resolve` imports the
module and returns the attribute; a spec that is malformed, names a module that does not
exist or an attribute the module lacks is refused with one :class:`EntryPointError` line. An
ImportError raised *inside* a module that exists (a library it needs is missing) passes
through unchanged, so it still names the missing library.

Stdlib only, in device/ because it is the lowest part the others may import.
"""

from __future__ import annotations

import importlib
from typing import Any


class EntryPointError(ValueError):
    """A ``"module:attribute"`` spec that cannot be resolved (one line, naming the spec)."""


def resolve(spec: str) -> Any:
    """The object ``spec`` (``"package.module:attr"`` or ``"package.module:attr.sub"``) names."""
    module_name, sep, attr = spec.partition(":") if isinstance(spec, str) else ("", "", "")
    if not sep or not module_name or not attr:
        raise EntryPointError(f"{spec!r} is not 'module:attribute'")
    try:
        target: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is None or not (module_name == exc.name
                                    or module_name.startswith(exc.name + ".")):
            raise  # the module exists; something it imports does not
        raise EntryPointError(f"{spec!r}: no module named {module_name!r}") from None
    for part in attr.split("."):
        try:
            target = getattr(target, part)
        except AttributeError:
            raise EntryPointError(f"{spec!r}: module {module_name!r} has no attribute "
                                  f"{attr!r}") from None
    return target
