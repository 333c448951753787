"""Re-run real-time modes of trained CALF runs, e.g. with more episodes where they are short.

    .venv/bin/python bench/calf_rt_extend.py /tmp/calf_runs/cartpole \
        --mode rt-wifi-degraded --episodes 20 [--link auto|netns|loopback]

Replaces those modes' entries in each run's ``eval.json`` (one policy process per run, the
links as ``pinfactory calf eval`` runs them); rerun the table scripts afterwards.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from trainer.calf.envs import env_spec  # noqa: E402
from trainer.calf.evaluate import RT_MODES, evaluate_rt_modes, find_runs  # noqa: E402
from trainer.calf.training import load_config  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("root", type=Path)
    p.add_argument("--mode", nargs="+", default=["rt-wifi-degraded"], choices=sorted(RT_MODES))
    p.add_argument("--episodes", type=int, default=10, help="episodes per mode")
    p.add_argument("--link", default="auto", choices=("auto", "netns", "loopback"))
    args = p.parse_args()
    for run_dir in find_runs(args.root):
        path = run_dir / "eval.json"
        if not path.exists():
            continue
        cfg = load_config(run_dir)
        record = json.loads(path.read_text())
        record["modes"] |= evaluate_rt_modes(run_dir, cfg, env_spec(cfg.env), list(args.mode),
                                             args.episodes, None, "udp", args.link, print)
        path.write_text(json.dumps(record, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
