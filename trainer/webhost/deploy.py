"""The device's config for playing a host (`pinfactory webhost run`) through capture and HID.

`device_config` turns the host's ready record (display, gadget nodes, the page's origin) and a
policy server's address into a ``device.toml`` for `pinfactory device run`: ``[capture] type =
"x11"`` on the host's display, cropped to MiniWoB++'s task area, and the HID sink writing the
absolute mouse's reports (``mapping = "absolute"``, ``button = "click"``) to the host's node.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def device_config(ready: Mapping[str, Any], bundle: str | Path, port: int, *,
                  host: str = "127.0.0.1", executor: str = "gl", decisions: int = 0,
                  deadline_ms: float = 2000.0, fps: float = 60.0) -> str:
    """A ``device.toml`` (text) that plays the host of ``ready`` with the policy at
    ``host:port`` and the encoder ``bundle``."""
    def v(value: object) -> str:
        return json.dumps(value)  # JSON strings, numbers and lists are TOML values

    return "\n".join([
        "[server]", f"host = {v(host)}", f"port = {int(port)}", "",
        "[encoder]", f"bundle = {v(str(bundle))}", f"executor = {v(executor)}",
        'mode = "split"', "",
        "[capture]", 'type = "x11"', f"display = {v(ready['display'])}", f"fps = {v(fps)}",
        "",
        "[control]", f"deadline_ms = {v(deadline_ms)}", f"decisions = {int(decisions)}", "",
        "[actuator]", 'type = "hid"', 'mapping = "absolute"', 'button = "click"',
        f"node = {v(ready['hid']['abs-mouse'])}", ""])
