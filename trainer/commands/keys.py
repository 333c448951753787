"""`pinfactory keys new --device ID`: a fresh device key, for the server and for the device.

    pinfactory keys new --device pi-01 --out keys.json --device-key-file device.key

writes the server's key store (``{"devices": {"pi-01": "<hex>"}}``, what ``serve --keys``
reads; ``.toml`` for TOML) and the device's key file (the same key as bare hex, what
``[server] key_file`` in ``device.toml`` names). Both are created mode 0600 (never wider,
not even for a moment); ``--force`` replaces a file whole.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bridge.secure_files import write_private
from trainer.commands.options import refuse_overwrite


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="keys_command", required=True)
    new = sub.add_parser("new", help="make a key store with one new device key, and the "
                                     "device's key file")
    new.add_argument("--device", required=True, metavar="ID", help="the device's id")
    new.add_argument("--out", default="keys.json",
                     help="server key store to write (.json, or .toml)")
    new.add_argument("--device-key-file", default="device.key",
                     help="the device's key file to write (the same key, bare hex)")
    new.add_argument("--force", action="store_true", help="replace files that exist")


def run(args: argparse.Namespace) -> int:
    from bridge import KeyStore
    from bridge.auth import generate_key

    store, device_file = Path(args.out), Path(args.device_key_file)
    if not args.device.strip():
        raise ValueError("--device: give a non-empty device id")
    if store.resolve() == device_file.resolve():
        raise ValueError(f"--out and --device-key-file are both {store}; give two files")
    for path in (store, device_file):
        refuse_overwrite(path, args.force)
    key = generate_key()
    for path in (store, device_file):
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    write_private(device_file, key.hex() + "\n", overwrite=args.force)
    KeyStore({args.device: key}).save(store, overwrite=args.force)
    KeyStore.load(store)  # what `serve --keys` will read back
    print(f"wrote {store} (server key store, device {args.device!r}) and {device_file} "
          f"(the device's key, hex); keep both private")
    return 0
