"""One guest boot for the session: every kernel check runs in it, each test reads its part.

A machine that cannot boot the guest fails these tests with one line saying why; they are
never skipped (scripts/setup.sh installs what they need).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from tests.kernel.guest import GuestUnavailable, run_in_guest
from tests.kernel.guest_loop import prepare_loop
from tests.kernel.in_guest import CHECKS

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def guest_results(tmp_path_factory) -> dict[str, dict]:
    """name -> the results the guest recorded for that check (tests/kernel/guest_NAME.py)."""
    out = tmp_path_factory.mktemp("guest")
    python = Path(sys.executable)
    if not python.is_relative_to(ROOT):
        python = ROOT / ".venv" / "bin" / "python"
    try:
        prepare_loop(python, out / "loop")
    except RuntimeError as exc:
        pytest.fail(str(exc), pytrace=False)
    script = (f"export EGL_PLATFORM=surfaceless PYOPENGL_PLATFORM=egl PF_GUEST_OUT={out} "
              f"PYTHONDONTWRITEBYTECODE=1 PATH={os.environ.get('PATH', '')}\n"
              f"{python} -m tests.kernel.in_guest {out} {' '.join(CHECKS)}\n")
    try:
        result = run_in_guest(script, cwd=ROOT, out_dir=out, timeout_s=1200)
    except GuestUnavailable as exc:
        pytest.fail(f"kernel tests cannot run on this machine: {exc}", pytrace=False)
    if result.rc != 0:
        pytest.fail(f"the guest's checks exited {result.rc}: {result.stderr[-3000:]}",
                    pytrace=False)
    found = {}
    for name in CHECKS:
        path = out / f"{name}.json"
        found[name] = json.loads(path.read_text()) if path.exists() else {
            "error": f"no results: {result.stderr[-2000:]}"}
    return found


@pytest.fixture
def check_results(guest_results, request) -> dict:
    """The results of the check named by the test module's CHECK, failing on its error."""
    results = guest_results[request.module.CHECK]
    if "error" in results:
        pytest.fail(f"the guest check {request.module.CHECK!r} raised:\n{results['error']}",
                    pytrace=False)
    return results
