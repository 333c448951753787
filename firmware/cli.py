"""``pinfactory firmware {setup,teardown,rebind,build,flash}``: the edge image and its gadget.

``setup``/``teardown``/``rebind`` manage the configfs USB gadget (the systemd unit
``pinfactory-gadget.service`` runs ``python -m firmware setup`` on start and ``teardown`` on
stop); ``build`` makes the SD-card image (or, with ``--overlay-only``, a tarball of the
pinfactory files for Raspberry Pi OS); ``flash`` writes an image to a removable disk.

This module imports only the standard library at top level: the project CLI imports it when
it builds its parser.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from device.options import int_range


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the firmware actions as sub-parsers of ``parser``."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    for name, help_text in [
        ("setup", "create and bind the USB gadget"),
        ("teardown", "unbind and remove the USB gadget"),
        ("rebind", "unbind and bind the gadget again"),
    ]:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--config", required=True,
                       help="device TOML file; without a [gadget] table, the default gadget")
        p.add_argument("--root", help="configfs mount point (default /sys/kernel/config)")
        if name != "teardown":
            p.add_argument("--udc-dir", help="UDC class dir (default /sys/class/udc)")

    b = sub.add_parser("build", help="build the SD-card image for the Pi Zero 2 W")
    b.add_argument("--out", default="build/pinfactory.img", help="image (or tarball) to write")
    b.add_argument(
        "--overlay-only",
        action="store_true",
        help="only write a tarball of the pinfactory overlay (for Raspberry Pi OS)",
    )
    b.add_argument("--work-dir", default=None, help="scratch directory (default: next to --out)")
    b.add_argument("--suite", default="trixie", help="Debian suite")
    b.add_argument("--mirror", default="http://deb.debian.org/debian", help="Debian mirror")
    b.add_argument("--wheel", default=None, help="pinfactory wheel (default: build from source)")
    b.add_argument("--source", default=".", help="project source tree for the wheel")
    b.add_argument("--keep-work", action="store_true", help="keep the rootfs after the build")
    b.add_argument("--bundle", help="encoder bundle to install at /opt/pinfactory/bundle")
    b.add_argument("--device-config", help="device TOML to install as /etc/pinfactory/device.toml")
    b.add_argument(
        "--reuse-rootfs", action="store_true", help="reuse a kept rootfs instead of mmdebstrap"
    )

    f = sub.add_parser("flash", help="write an image to an SD card, then verify it")
    f.add_argument("image", help="image file; IMAGE.manifest.json beside it must match")
    f.add_argument("--device", required=True, help="target block device, e.g. /dev/sdb")
    f.add_argument(
        "--force",
        action="store_true",
        help="write even to a mounted, system or non-removable disk",
    )
    f.add_argument(
        "--file-target",
        action="store_true",
        help="allow a regular file as the target (for tests and image copies)",
    )
    f.add_argument(
        "--no-manifest",
        action="store_true",
        help="flash an image that has no IMAGE.manifest.json beside it (not built here)",
    )
    f.add_argument("--chunk-mib", type=int_range(1, 1024), default=4, help="write size in MiB")


def run(args: argparse.Namespace) -> int:
    """Run the chosen firmware action; errors are ValueError, FileNotFoundError, RuntimeError."""
    if args.action in ("setup", "teardown", "rebind"):
        return _gadget(args)
    if args.action == "build":
        from firmware import image

        if args.overlay_only:
            entries = image.overlay_entries(args.bundle, args.device_config)
            path = image.write_overlay_tarball(args.out, entries)
        else:
            path = image.build_image(
                args.out,
                work_dir=args.work_dir,
                suite=args.suite,
                mirror=args.mirror,
                wheel=args.wheel,
                source=args.source,
                keep_work=args.keep_work,
                reuse_rootfs=args.reuse_rootfs,
                bundle=args.bundle,
                device_config=args.device_config,
            )
        what = "overlay tarball" if args.overlay_only else "image"
        print(f"wrote {path}: {what}, {_size(path)}{_device_files(args)}")
        return 0
    if args.action == "flash":
        import os

        from firmware import flash, image

        digest = flash.flash(
            args.image,
            args.device,
            force=args.force,
            allow_file=args.file_target,
            chunk_size=args.chunk_mib << 20,
            require_manifest=not args.no_manifest,
        )
        size = os.path.getsize(args.image)
        mpath = image.manifest_path(args.image)
        checked = f"matches {mpath.name}" if mpath.exists() else "no manifest, --no-manifest"
        print(f"wrote {args.image} to {args.device}: {size:,} bytes, read back and verified, "
              f"sha256 {digest} ({checked})")
        return 0
    raise ValueError(f"unknown firmware action {args.action!r}")


def _device_files(args: argparse.Namespace) -> str:
    """What the build carries besides the pinfactory files, for its success line."""
    parts = []
    if args.bundle:
        parts.append(f"bundle {args.bundle} at /opt/pinfactory/bundle")
    if args.device_config:
        parts.append(f"{args.device_config} as /etc/pinfactory/device.toml")
    return f"; with {' and '.join(parts)}" if parts else ""


def _size(path: object) -> str:
    import os

    return f"{os.path.getsize(path):,} bytes"


def _gadget(args: argparse.Namespace) -> int:
    from device.config import load_gadget_config
    from firmware import gadget

    config = load_gadget_config(args.config)
    root = args.root or gadget.CONFIGFS_ROOT
    udc_dir = getattr(args, "udc_dir", None) or gadget.UDC_CLASS_DIR
    try:
        if args.action == "setup":
            gadget.setup(config, root, udc_dir)
        elif args.action == "teardown":
            gadget.teardown(config, root)
        else:
            gadget.rebind(config, root, udc_dir)
    except FileNotFoundError:
        raise
    except OSError as e:
        raise RuntimeError(str(e)) from e
    done = {"setup": "set up and bound", "teardown": "unbound and removed",
            "rebind": "rebound"}[args.action]
    print(f"gadget {config.name!r} {done} (configfs {root})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m firmware``: same actions; one clear line and exit status 1 on error."""
    parser = argparse.ArgumentParser(prog="python -m firmware", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError, RuntimeError) as e:
        print(f"pinfactory firmware {args.action}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
