"""What the browser-host tests share: skip the module unless the host's parts are installed."""

from __future__ import annotations

import shutil

import pytest


def require_browser_host() -> None:
    """Skip the calling test module unless Selenium, python-xlib, miniwob, Xvfb, Chromium and
    chromedriver are all there (``scripts/setup.sh`` installs them)."""
    for module in ("selenium", "Xlib", "miniwob"):
        pytest.importorskip(module)
    if not (shutil.which("Xvfb") and shutil.which("chromium") and shutil.which("chromedriver")):
        pytest.skip("Xvfb, chromium and chromedriver are installed by scripts/setup.sh",
                    allow_module_level=True)
