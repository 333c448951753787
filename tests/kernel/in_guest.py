"""Runs inside the test guest: every kernel check, each result a JSON object in OUT/NAME.json.

One Python process does them all, as a start under TCG takes seconds. A check that raises
records its traceback instead of results, and the others still run.
"""

from __future__ import annotations

import asyncio
import importlib
import json
import sys
import time
import traceback
from pathlib import Path

CHECKS = ("v4l2", "gadget", "loop")


def main(out: str, names: list[str]) -> int:
    modules = {}
    for name in names or CHECKS:  # what takes long to start starts first (guest_loop: serve)
        try:
            modules[name] = importlib.import_module(f"tests.kernel.guest_{name}")
            getattr(modules[name], "prestart", lambda: None)()
        except BaseException:  # noqa: BLE001 - reported as the check's error below
            modules.pop(name, None)
    for name in names or CHECKS:
        results: dict = {}
        start = time.monotonic()
        try:
            module = modules.get(name) or importlib.import_module(f"tests.kernel.guest_{name}")
            outcome = module.check(results)
            if asyncio.iscoroutine(outcome):
                asyncio.run(outcome)
        except BaseException:  # noqa: BLE001 - recorded and reported by the host-side test
            results["error"] = traceback.format_exc()
        results["wall_s"] = time.monotonic() - start
        Path(out, f"{name}.json").write_text(json.dumps(results, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2:]))
