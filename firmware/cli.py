"""``python -m firmware {setup,teardown,rebind} --config device.toml``: the gadget service.

Exits non-zero with one clear line on error. The systemd unit ``pinfactory-gadget.service``
runs ``setup`` on start and ``teardown`` on stop.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from device.usb.identity import GadgetConfigError, load_gadget_config
from firmware import gadget


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pinfactory firmware", description=__doc__)
    p.add_argument("action", choices=["setup", "teardown", "rebind"])
    p.add_argument("--config", required=True, help="device TOML file with a [gadget] table")
    p.add_argument("--root", default=str(gadget.CONFIGFS_ROOT), help="configfs mount point")
    p.add_argument("--udc-dir", default=str(gadget.UDC_CLASS_DIR), help="UDC class dir")
    args = p.parse_args(argv)
    try:
        config = load_gadget_config(args.config)
        if args.action == "setup":
            gadget.setup(config, args.root, args.udc_dir)
        elif args.action == "teardown":
            gadget.teardown(config, args.root)
        else:
            gadget.rebind(config, args.root, args.udc_dir)
    except (GadgetConfigError, OSError) as e:
        print(f"pinfactory firmware {args.action}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
