"""The `pinfactory` command line: one entry point, a subcommand per part.

Every subcommand module is imported only when it runs, so the device's subcommands work on an
edge image that has no torch installed.

A mistake in what the user gave (a bad flag, a missing file, a port in use, an unknown
environment id, an interrupted run) ends in one line on stderr, ``pinfactory CMD: error: ...``,
and exit status 2 (130 when interrupted); ``-v`` adds the traceback. Any other exception is a
bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import importlib.util
import logging
import re
import sys
import traceback
from importlib import metadata

# subcommand -> (module, help). Each module exposes `add_arguments(parser)` and `run(args)`.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("trainer.commands.train", "train a policy with a MiniConv or NatureCNN encoder"),
    "eval": ("trainer.commands.eval", "a trained run's mean return over unseen episodes"),
    "export": ("trainer.commands.export", "compile a trained encoder to a GLSL bundle"),
    "convert": ("trainer.commands.convert", "rewrite a trusted SB3 model.zip (a pickle) as "
                                            "model.json + model.safetensors (data)"),
    "device": ("device.cli", "edge-device commands: encode, bench, run, init-config, "
                             "screenshot"),
    "serve": ("trainer.commands.serve", "serve policy heads to many devices over the bridge"),
    "keys": ("trainer.commands.keys", "make device keys for the server and the device"),
    "firmware": ("firmware.cli", "edge image: gadget setup, image build, flash"),
    "devices": ("device.usb.cli", "list attached edge devices (host side, USB)"),
    "calf": ("trainer.commands.calf", "network-aware training and evaluation across links"),
    "graph": ("trainer.commands.graph", "policy graphs: run locally or split, print traces"),
    "demo": ("trainer.commands.demo", "the main job on embedded defaults"),
    "host": ("trainer.commands.host", "run this machine's services from module packages, with "
                                      "local routing and a web console"),
    "webhost": ("trainer.commands.webhost", "a real host: Xvfb + Chromium + MiniWoB++ via HID"),
    "fileshost": ("trainer.commands.fileshost", "a real host: Xvfb + PCManFM over a scratch "
                                                "folder tree via HID"),
    "config": ("trainer.commands.config", "check a config file against its schema; print the "
                                          "reference of every config file"),
    "nexus": ("trainer.commands.nexus", "the NEXUS hub (nats-server): devices and policy "
                                        "servers across networks"),
    "craft": ("trainer.commands.craft", "ENV-CRAFT environments: generate, validate (sandboxed, "
                                        "on Ray), privileged rollouts, the generalisation "
                                        "study"),
}

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

# Exceptions that report a mistake in what the user gave (or the machine lacks), not a bug;
# ConfigError and FileExistsError are among them as ValueError and OSError subclasses.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, RuntimeError, OSError,
                                                OverflowError)
# ... except these subclasses, which are bugs
BUGS: tuple[type[BaseException], ...] = (NotImplementedError, RecursionError)


class HelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to every option help that has a meaningful, unstated default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("default" in text or not action.option_strings or default is None
                or isinstance(default, bool) or default is argparse.SUPPRESS):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, list | tuple) else str(default)
        if not shown:
            return text
        return f"{text} (default: {shown.replace('%', '%%')})"


class ArgumentParser(argparse.ArgumentParser):
    """argparse with the project's help formatter and one-line usage errors.

    Sub-parsers inherit the class, so every subcommand's mistakes read the same way, and each
    takes ``-v`` wherever it is put (``pinfactory -v train ...`` or ``pinfactory train ... -v``).
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        # SUPPRESS: a sub-parser that was not given -v leaves an earlier -v in place
        self.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                          help="debug logging, and a traceback with any error")

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        namespace, extras = super().parse_known_args(args, namespace)
        if not hasattr(namespace, "_prog"):  # the innermost parser's: "pinfactory device run"
            namespace._prog = self.prog
        return namespace, extras

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        namespace, extras = self.parse_known_args(args, namespace)
        if extras:  # named by the subcommand that was given them, not the top-level command
            argv = list(sys.argv[1:] if args is None else args)
            command = getattr(namespace, "command", None)
            before = (command in argv and extras[0] in argv
                      and argv.index(extras[0]) < argv.index(command))
            self._usage_error(self.prog if before else getattr(namespace, "_prog", self.prog),
                              f"unrecognized arguments: {' '.join(extras)}")
        return namespace

    def error(self, message: str) -> None:  # type: ignore[override]
        self._usage_error(self.prog, message)

    def _usage_error(self, prog: str, message: str) -> None:
        self.exit(EXIT_USAGE, f"{prog}: error: {message} (see {prog} --help)\n")


def version() -> str:
    """The installed package's version, or "unknown" when it is not installed."""
    try:
        return metadata.version("pinfactory")
    except metadata.PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every registered subcommand."""
    parser = ArgumentParser(prog="pinfactory", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"pinfactory {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            part = module_name.partition(".")[0]
            if exc.name != part:
                raise  # the part is here; something it imports is not
            # a part this machine lacks (the edge image may carry no trainer/): the
            # subcommand stays listed; running it says so in one line (absent_part)
            p.set_defaults(_missing=part)
            continue
        module.add_arguments(p)
    return parser


def describe_error(exc: BaseException, args: argparse.Namespace) -> str | None:
    """One line for a user mistake, or None when ``exc`` is a bug (keeps its traceback)."""
    if _is_gymnasium_error(exc):
        return f"environment id: {exc}"
    if isinstance(exc, OSError) and exc.errno == errno.EADDRINUSE:
        host, port = _address(exc, args)
        return f"port {port} is already in use on {host}"
    if isinstance(exc, BUGS) or not isinstance(exc, USER_ERRORS):
        return None
    if isinstance(exc, OSError) and exc.strerror:  # raised by the OS, not with a message of ours
        return f"{exc.filename}: {exc.strerror}" if exc.filename is not None else exc.strerror
    return str(exc) or type(exc).__name__


def _is_gymnasium_error(exc: BaseException) -> bool:
    # matched by module, so this file need not import gymnasium (absent on the device image)
    return any(c.__module__ == "gymnasium.error" for c in type(exc).__mro__)


def _address(exc: OSError, args: argparse.Namespace) -> tuple[str, object]:
    """The (host, port) a failed bind was for: from the message when it names one."""
    m = re.search(r"\('([^']*)', (\d+)\)", str(exc))
    if m:
        return m[1], m[2]
    return getattr(args, "host", "this machine"), getattr(args, "port", "?")


def absent_part(argv: list[str] | None) -> tuple[str, str] | None:
    """(subcommand, part) when ``argv`` names a subcommand whose part is not installed."""
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    if not words or words[0] not in SUBCOMMANDS:
        return None
    part = SUBCOMMANDS[words[0]][0].partition(".")[0]
    try:
        found = importlib.util.find_spec(part) is not None
    except ImportError:
        found = False
    return None if found else (words[0], part)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the process exit status."""
    absent = absent_part(argv)
    if absent is not None:  # before parsing: the part's parser is not there to read the flags
        print(f"pinfactory {absent[0]}: error: needs the {absent[1]}/ part, which is not "
              "installed here", file=sys.stderr)
        return EXIT_USAGE
    args = build_parser().parse_args(argv)
    verbose = getattr(args, "verbose", False)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    prefix = getattr(args, "_prog", f"pinfactory {args.command}")
    try:
        module = importlib.import_module(args._module)
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        if verbose:
            traceback.print_exc()
        print(f"{prefix}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        line = describe_error(exc, args)
        if line is None:
            raise
        if verbose:
            traceback.print_exc()
        print(f"{prefix}: error: {line}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
