"""`pinfactory config`: check a config file against its schema, or print the reference.

    pinfactory config check device.toml            # kind from the file name
    pinfactory config check my.toml --kind graph
    pinfactory config docs > docs/config.md
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

from device.entry_points import resolve


@dataclass(frozen=True)
class FileKind:
    """A kind of config file: how `config check` loads it, and the file names that mean it."""

    name: str
    loader: str  # "module:function" taking the path; imported only when used
    patterns: tuple[str, ...]
    read_by: str


KINDS: tuple[FileKind, ...] = (
    FileKind("gadget", "device.config:load_gadget_config", ("gadget*.toml",),
             "device.toml whose [gadget] table (optional: the defaults) `pinfactory firmware "
             "setup` reads"),
    FileKind("can", "device.can_sink:load_can_config", ("can*.toml",),
             "device.toml that must have a [can] table (the CAN sink)"),
    FileKind("device", "device.config:load_device_config", ("device*.toml",),
             "`pinfactory device run --config`, `pinfactory firmware build --device-config`"),
    FileKind("firstboot", "firmware.firstboot:load_config", ("*firstboot*.toml",),
             "`pinfactory-firstboot.service` on the device's first boot"),
    FileKind("graph", "trainer.library.graph.graph_config:load_config",
             ("graph*.toml", "*.graph.toml", "*-graph.toml", "*_graph.toml"),
             "`pinfactory graph run`, `pinfactory serve --handler graph`"),
    FileKind("train", "trainer.commands.config:load_train", ("train*.toml",),
             "`pinfactory train --config`"),
    FileKind("calf-train", "trainer.commands.config:load_calf_train", ("calf*.toml",),
             "`pinfactory calf train --config`"),
    FileKind("serve", "trainer.commands.config:load_serve", ("serve*.toml",),
             "`pinfactory serve --config`"),
)

# every schema the reference documents, in order
SCHEMAS = ("device.config:DEVICE_SCHEMA", "firmware.firstboot:FIRSTBOOT_SCHEMA",
           "trainer.library.graph.graph_config:GRAPH_SCHEMA",
           "trainer.commands.train_config:TRAIN_SCHEMA",
           "trainer.commands.calf:TRAIN_SCHEMA", "trainer.commands.serve:SERVE_SCHEMA")


def kind_of(path: str | Path) -> FileKind:
    """The kind a file's name implies (first matching pattern); ValueError if none does."""
    name = Path(path).name.lower()
    for kind in KINDS:
        if any(fnmatch(name, p) for p in kind.patterns):
            return kind
    raise ValueError(f"{path}: cannot tell its kind from the file name; give --kind (one of "
                     f"{', '.join(k.name for k in KINDS)})")


def load_train(path: str | Path) -> Any:
    """A `pinfactory train` config file, checked as the command checks it."""
    from device.schema import load
    from trainer.commands.train_config import TRAIN_SCHEMA

    cfg = load(TRAIN_SCHEMA, path)
    cfg.validate()
    return cfg


def load_calf_train(path: str | Path) -> Any:
    """A `pinfactory calf train` config file; required options may be left to the flags."""
    from device.schema import read_toml
    from trainer.commands.calf import TRAIN_SCHEMA

    return TRAIN_SCHEMA.table.values(read_toml(path), partial=True)


def load_serve(path: str | Path) -> Any:
    """A `pinfactory serve` config file; TARGET may be left to the command line."""
    from device.schema import read_toml
    from trainer.commands.serve import SERVE_SCHEMA

    return SERVE_SCHEMA.table.values(read_toml(path), partial=True)


def check(path: str | Path, kind: str | None = None) -> str:
    """Load ``path`` as ``kind`` (default: from its name); returns the kind's name.

    ValueError (one line, naming the file) when the file does not pass."""
    found = next(k for k in KINDS if k.name == kind) if kind else kind_of(path)
    try:
        resolve(found.loader)(path)
    except UnicodeDecodeError as exc:  # a binary file given by mistake
        from trainer.commands.options import not_text

        raise not_text(path, f"a TOML config file ({found.name})", exc) from None
    except ValueError as exc:
        if not str(exc).startswith(str(path)):
            raise ValueError(f"{path}: {exc}") from None
        raise
    return found.name


def reference() -> str:
    """The Markdown reference of every config file (docs/config.md)."""
    from device.schema import markdown

    lines = [
        "# Config files",
        "",
        "Generated from the schemas in the code by `pinfactory config docs`; do not edit by "
        "hand. Every file is checked against its schema when it is read: a table or key not "
        "listed here, a value of the wrong type (a string for a number, `5.5` for an "
        "integer, `1` for a boolean) or outside its range is refused with one line naming "
        "the file, the `[table] key`, the value and what is allowed. An integer is accepted "
        "where a number is expected.",
        "",
        "`pinfactory config check FILE [--kind KIND]` checks a file without running anything; "
        "without `--kind`, the kind comes from the file name:",
        "",
        "| kind | file names | read by |",
        "|---|---|---|",
    ]
    for k in KINDS:
        names = ", ".join(f"`{p}`" for p in k.patterns)
        lines.append(f"| {k.name} | {names} | {k.read_by} |")
    lines.append("")
    body = [markdown(resolve(target)) for target in SCHEMAS]
    return "\n".join(lines) + "\n" + "\n".join(body)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``check`` and ``docs`` subcommands."""
    sub = parser.add_subparsers(dest="config_command", required=True)
    c = sub.add_parser(
        "check", help="check a config file against its schema",
        description="Check a config file against its schema; prints 'FILE: ok (KIND)' or one "
                    "error line (exit status 2). Without --kind the kind comes from the file "
                    "name: " + "; ".join(f"{', '.join(k.patterns)} -> {k.name}" for k in KINDS)
                    + " (first match).",
    )
    c.add_argument("file", help="the TOML file")
    c.add_argument("--kind", choices=[k.name for k in KINDS],
                   help="what the file is (default: from its name)")
    sub.add_parser("docs", help="print the reference of every config file (docs/config.md)")


def run(args: argparse.Namespace) -> int:
    """Run ``config check`` or ``config docs``."""
    if args.config_command == "docs":
        print(reference(), end="")
        return 0
    print(f"{args.file}: ok ({check(args.file, args.kind)})")
    return 0
