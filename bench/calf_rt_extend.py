"""Re-run real-time modes of trained CALF runs, e.g. with more episodes where they are short.

    .venv/bin/python bench/calf_rt_extend.py /tmp/calf_runs/cartpole \
        --mode rt-ethernet rt-wifi-normal rt-wifi-degraded --episodes 2 2 10

Replaces those modes' entries in each run's ``eval.json`` (one policy process per run);
rerun the table scripts afterwards.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from trainer.calf.envs import env_spec  # noqa: E402
from trainer.calf.evaluate import (  # noqa: E402
    EVAL_SEED,
    RT_MODES,
    PolicyProcess,
    evaluate_rt,
    find_runs,
    mode_edge,
)
from trainer.calf.training import load_config  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("root", type=Path)
    p.add_argument("--mode", nargs="+", default=["rt-wifi-degraded"], choices=sorted(RT_MODES))
    p.add_argument("--episodes", type=int, nargs="+", default=[10], help="one per mode")
    args = p.parse_args()
    if len(args.episodes) != len(args.mode):
        raise ValueError(f"--episodes has {len(args.episodes)} values for {len(args.mode)} modes")
    for run_dir in find_runs(args.root):
        path = run_dir / "eval.json"
        if not path.exists():
            continue
        cfg = load_config(run_dir)
        spec = env_spec(cfg.env)
        record = json.loads(path.read_text())
        with PolicyProcess(run_dir) as proc:
            for mode, episodes in zip(args.mode, args.episodes, strict=True):
                res = evaluate_rt(proc.address, spec, mode_edge(mode), episodes, EVAL_SEED,
                                  trace_dir=run_dir / "traces" / mode,
                                  delivery=cfg.delivery())
                record["modes"][mode] = res.summary()
                print(f"{run_dir}: {mode} {res.summary()}", flush=True)
        path.write_text(json.dumps(record, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
