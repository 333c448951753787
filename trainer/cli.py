"""The `pinfactory` command line: one entry point, a subcommand per part.

Every subcommand module is imported only when it runs, so the device's subcommands work on an
edge image that has no torch installed.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> (module, help). Each module exposes `add_arguments(parser)` and `run(args)`.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("trainer.commands.train", "train a policy with a MiniConv or NatureCNN encoder"),
    "export": ("trainer.commands.export", "compile a trained encoder to a GLSL bundle"),
    "device": ("device.cli", "edge-device commands: encode, bench, run"),
    "serve": ("trainer.commands.serve", "serve policy heads to many devices over the bridge"),
    "firmware": ("firmware.cli", "edge image: gadget setup, image build, flash"),
    "devices": ("device.usb.cli", "list attached edge devices (host side, USB)"),
    "calf": ("trainer.commands.calf", "network-aware training and evaluation across links"),
    "graph": ("trainer.commands.graph", "policy graphs: run locally or split, print traces"),
    "demo": ("trainer.commands.demo", "the main job on embedded defaults"),
}


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every registered subcommand."""
    parser = argparse.ArgumentParser(prog="pinfactory", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        module = importlib.import_module(module_name)
        module.add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the process exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"pinfactory {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
