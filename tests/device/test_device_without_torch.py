"""The device package must run on an edge image with no torch, gymnasium or SB3."""

import subprocess
import sys
import textwrap


def test_device_modules_import_and_encode_with_desktop_libraries_blocked():
    code = textwrap.dedent("""
        import importlib, pkgutil, sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {"torch", "gymnasium", "stable_baselines3"}:
                    raise ImportError("blocked " + name)
        sys.meta_path.insert(0, Block())
        import device
        for m in pkgutil.walk_packages(device.__path__, "device."):
            importlib.import_module(m.name)
        import numpy as np
        from device.executors import open_executor
        from shaders.spec import get_preset
        from shaders.weights import random_weights
        spec = get_preset("miniconv-4")
        ex = open_executor("numpy", spec, random_weights(spec, np.random.default_rng(0)))
        from device.command_line import build_parser
        build_parser()  # every subcommand registers without importing torch
        print(ex.push_frame(np.zeros((100, 100, 4), np.uint8)).shape)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("(4, 11, 11)")
