"""Write the zero reports to every HID node of the gadget: nothing held on the host.

``device run`` releases its keys on every way out it can see; a SIGKILL (systemd's last word
after a stop or watchdog abort times out) leaves no chance. The device unit's
``ExecStopPost`` runs this after every stop, crash or kill::

    python3 -m device.hid.release --config /etc/pinfactory/device.toml

Each HID function of ``[gadget] functions`` gets its release report on its ``/dev/hidgN``
(the ``[actuator] node``, when set, for the mapping's function): keys and modifiers up,
buttons up; the absolute pointer is parked at the screen's centre, since its last position
died with the process. A node that does not exist (no gadget, host unplugged) is skipped.
"""

from __future__ import annotations

import argparse
import sys

from device.hid.descriptors import HidFunction
from device.hid.gadget import HidGadgetWriter, SendResult, gadget_node, open_node


def release_nodes(cfg) -> list[tuple[HidFunction, str, SendResult]]:
    """Send the release report of every HID function of a DeviceConfig; returns (function,
    node, result) for each, in gadget order."""
    from device.actuate import MAPPINGS

    gadget = cfg.gadget_or_default()
    nodes = {f: gadget_node(gadget, f) for _, f in gadget.hid_functions}
    if cfg.actuator.type == "hid" and cfg.actuator.node is not None:
        nodes[MAPPINGS[cfg.actuator.mapping].function] = cfg.actuator.node
    done = []
    for function, node in nodes.items():
        writer = HidGadgetWriter(function, open_node(node), retries=20, backoff_s=0.005)
        try:
            result = writer.release_all(force=True)
        finally:
            writer.close()
        done.append((function, node, result or SendResult.SENT))
    return done


def main(argv: list[str] | None = None) -> int:
    """The command line: one line on what was released, or one line on the error."""
    parser = argparse.ArgumentParser(
        prog="python3 -m device.hid.release",
        description="release every key and button on the host (the device unit's ExecStopPost)")
    parser.add_argument("--config", required=True, help="the device TOML (device.toml)")
    args = parser.parse_args(argv)
    from device.config import load_device_config

    try:
        done = release_nodes(load_device_config(args.config))
    except (OSError, ValueError) as exc:
        print(f"release: error: {exc}", file=sys.stderr)
        return 1
    print("released: " + ", ".join(f"{f.name} {node} ({result.value})"
                                   for f, node, result in done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
