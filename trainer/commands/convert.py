"""`pinfactory convert PATH --trust-pickle`: an SB3 ``.zip`` rewritten as data, once.

    pinfactory convert runs/old --trust-pickle
    pinfactory convert teacher.zip --trust-pickle --algo SAC

SB3's ``NAME.zip`` keeps its ``data`` fields as cloudpickle: loading one runs whatever code
its author put there. Every pinfactory loader reads ``NAME.json`` + ``NAME.safetensors``
instead (`trainer.library.run_files`) and refuses a ``.zip`` alone. For a ``.zip`` you trust (one
you trained yourself, before those files existed), this command loads it once and writes the two
files beside it; nothing later needs ``--trust-pickle``. See docs/security.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", metavar="PATH",
                   help="a run directory (its model.zip) or an SB3 .zip file")
    p.add_argument("--trust-pickle", action="store_true",
                   help="required: you trust the .zip (unpickling it runs its code)")
    p.add_argument("--algo", help="the SB3 algorithm (PPO, SAC, DQN, RecurrentPPO, ...); "
                                  "default: the run's train.json or config.json, else PPO")
    p.add_argument("--force", action="store_true",
                   help="replace NAME.json and NAME.safetensors where they exist")


def run(args: argparse.Namespace) -> int:
    from trainer.library.run_files import (
        has_policy,
        load_policy,
        policy_files,
        refusal,
        save_policy,
    )

    manifest, weights, zip_path = policy_files(args.path)
    if not zip_path.is_file():
        raise FileNotFoundError(f"{zip_path}: no such SB3 model")
    if not args.trust_pickle:
        raise ValueError(refusal(zip_path))
    if has_policy(args.path) and not args.force:
        raise ValueError(f"{manifest} exists already (--force replaces it)")
    model = load_policy(zip_path, trust_pickle=True, algo=args.algo or _run_algo(zip_path.parent))
    save_policy(model, zip_path)
    print(f"wrote {manifest} and {weights} (loaders read these; {zip_path} is no longer needed "
          "by pinfactory)")
    return 0


def _run_algo(directory: Path) -> str:
    """The algorithm a run directory's train.json or config.json names (PPO if none)."""
    for name in ("train.json", "config.json"):
        path = directory / name
        if path.is_file():
            algo = json.loads(path.read_text()).get("algo")
            if isinstance(algo, str) and algo != "PlanPPO":
                return algo
    return "PPO"
