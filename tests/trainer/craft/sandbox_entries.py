"""Entries the sandbox tests run in a worker (``"module:function"``, imported by the server
before the audit hook is installed, as the validation entry is)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path


def echo(folder: Path, stages, report):
    report("only")
    return {"folder": str(folder), "cwd": os.getcwd(), "stages": list(stages)}


def sleep_in_second_stage(folder: Path, stages, report):
    report("first")
    report("second")
    time.sleep(30)


def spin(folder: Path, stages, report):
    report("spin")
    while True:
        pass


def connect(folder: Path, stages, report):
    """`socket` was imported before the hook: creating a socket is still refused."""
    report("net")
    try:
        socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    except PermissionError as exc:
        return {"error": str(exc)}
    return {"error": None}


def files(folder: Path, stages, report):
    """What the worker may read and write."""
    from trainer.lab.craft.sandbox import refusals

    out = {"own": (folder / "data.txt").read_text()}
    import numpy

    out["numpy"] = Path(numpy.__file__).read_text()[:10] != ""
    for name, fn in [("outside", lambda: open("/etc/hostname").read()),
                     ("write", lambda: open(folder / "new.txt", "w")),
                     ("listdir", lambda: os.listdir("/")),
                     ("remove", lambda: os.remove(folder / "data.txt")),
                     ("fork", lambda: os.fork())]:
        try:
            fn()
            out[name] = "allowed"
        except PermissionError as exc:
            out[name] = str(exc)
    out["refusals"] = refusals()
    return out


def exit_quietly(folder: Path, stages, report):
    report("quit")
    os._exit(0)


def environ(folder: Path, stages, report):
    return sorted(os.environ)
