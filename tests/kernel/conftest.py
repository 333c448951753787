"""One guest boot for the session: every kernel check runs in it, each test reads its part.

A machine that cannot boot the guest fails these tests with one line saying why; they are
never skipped (scripts/setup.sh installs what they need).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.kernel.guest import GuestUnavailable, run_in_guest
from tests.kernel.in_guest import CHECKS

ROOT = Path(__file__).resolve().parents[2]


def prepare_loop(python: Path, loop: Path) -> None:
    """What the guest's whole-loop check needs, made here where torch is fast: a small
    CartPole run, its bundle for the Pi, a key store and device configs that read vivid and
    write the gadget's keyboard (tests/kernel/guest_loop.py)."""
    pinfactory = str(python.with_name("pinfactory"))
    loop.mkdir()

    def run(*argv: str) -> None:
        done = subprocess.run([pinfactory, *argv], cwd=loop, capture_output=True, text=True)
        if done.returncode != 0:
            pytest.fail(f"preparing the guest's loop: pinfactory {' '.join(argv)}: "
                        f"{done.stderr.strip()[-500:]}", pytrace=False)

    run("train", "--algo", "ppo", "--task", "cartpole", "--encoder", "miniconv-4",
        "--steps", "64", "--out", "run")
    run("export", "run", "--profile", "pi-zero-2w", "--out", "bundle")
    run("keys", "new", "--device", "pi-01", "--out", "keys.json", "--device-key-file",
        "device.key")
    for name, decisions in (("device.toml", 60), ("forever.toml", 0)):
        run("device", "init-config", "--out", name, "--server", "192.168.7.1:7600",
            "--device-id", "pi-01", "--key-file", str(loop / "device.key"), "--bundle",
            str(loop / "bundle"), "--actuator", "hid", "--decisions", str(decisions))
        path = loop / name
        text = path.read_text().replace('device = "/dev/pinfactory/capture"',
                                        'device = "/dev/video0"')
        # the guest runs under TCG: a decision's budget is a few times a Pi's
        text = text.replace("# deadline_ms = 100.0", "deadline_ms = 300.0")
        path.write_text(text)


@pytest.fixture(scope="session")
def guest_results(tmp_path_factory) -> dict[str, dict]:
    """name -> the results the guest recorded for that check (tests/kernel/guest_NAME.py)."""
    out = tmp_path_factory.mktemp("guest")
    python = Path(sys.executable)
    if not python.is_relative_to(ROOT):
        python = ROOT / ".venv" / "bin" / "python"
    prepare_loop(python, out / "loop")
    script = (f"export EGL_PLATFORM=surfaceless PYOPENGL_PLATFORM=egl PF_GUEST_OUT={out} "
              f"PYTHONDONTWRITEBYTECODE=1 HOME=/tmp PATH={os.environ.get('PATH', '')}\n"
              f"{python} -m tests.kernel.in_guest {out} {' '.join(CHECKS)}\n")
    try:
        result = run_in_guest(script, cwd=ROOT, out_dir=out, timeout_s=600)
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
