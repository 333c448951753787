"""The argparse types every subcommand shares (``port_number``, ``positive_int``, ...) and the
no-overwrite-without-``--force`` rules, and the ``--trust-pickle`` flag every loader of runs
shares.

They are defined once in ``device.options`` (``device`` may not import ``trainer``, and the
device commands use them too) and re-exported here for the trainer's commands.
"""

from __future__ import annotations

import argparse
from typing import Any

from device.options import (
    MAX_PORT,
    host_port,
    int_range,
    non_negative_float,
    non_negative_int,
    port_number,
    positive_int,
    refuse_earlier_output,
    refuse_overwrite,
)

__all__ = ["MAX_PORT", "add_trust_pickle", "host_port", "int_range", "non_negative_float",
           "non_negative_int", "not_text", "port_number", "positive_int",
           "refuse_earlier_output", "refuse_overwrite"]


def not_text(path: object, what: str, exc: UnicodeDecodeError) -> ValueError:
    """The one-line error for a file that should be text (``what``: "a TOML config file")
    but is not UTF-8: a binary file given by mistake."""
    return ValueError(f"{path}: not a text file (its bytes are not UTF-8: {exc.reason}); "
                      f"expected {what}")


def add_trust_pickle(parser: argparse.ArgumentParser, what: str, **kwargs: Any) -> None:
    """``--trust-pickle`` on `parser`: `what` says which file it lets be an SB3 ``.zip``
    alone; `kwargs` go to ``add_argument`` (``default=None`` where a config file may set it)."""
    parser.add_argument("--trust-pickle", dest="trust_pickle", action="store_true",
                        help=f"{what} (a pickle: it runs code when loaded; only for files you "
                             "trust, see docs/security.md)", **kwargs)


def stop_on_sigterm() -> None:
    """Make SIGTERM raise KeyboardInterrupt, so a host's ``with`` unwinds and stops everything
    it started, as Ctrl-C does."""
    import signal

    def _interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _interrupt)


def hold_host(host: object, seconds: float) -> None:
    """Print a started host's ready line, then keep it up for ``seconds`` (0: until Ctrl-C or
    SIGTERM, see `stop_on_sigterm`); RuntimeError when its Xvfb exits meanwhile. The line is
    printed inside the wait, so a stop signal right after it still unwinds cleanly."""
    import time

    deadline = time.monotonic() + seconds if seconds else None
    try:
        print(host.ready_line(), flush=True)  # type: ignore[attr-defined]
        while deadline is None or time.monotonic() < deadline:
            xserver = host.xserver  # type: ignore[attr-defined]
            if xserver is not None and not xserver.running:
                raise RuntimeError(f"Xvfb on {host.display} exited")  # type: ignore[attr-defined]
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass

