"""``python -m trainer.lab.calf.rt_client RUN_DIR HOST PORT``: real-time episodes as a process.

The environment side of a real-time evaluation, run where the device would be (for example
inside a network namespace): it plays ``--episodes`` episodes of RUN_DIR's environment against
the policy server at HOST:PORT through a wall-clock shim with the ``--mode`` link, writes the
latency traces to ``--trace-dir`` if given, and prints one JSON line with the per-episode
returns, successes and per-decision latencies.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from trainer.lab.calf.calf_training import load_run_config
    from trainer.lab.calf.evaluate import RT_MODES, evaluate_rt, mode_edge

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run_dir", type=Path)
    p.add_argument("host")
    p.add_argument("port", type=int)
    p.add_argument("--mode", required=True, choices=sorted(RT_MODES))
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--transport", choices=("udp", "tcp"), default="udp")
    p.add_argument("--trace-dir", type=Path, default=None)
    args = p.parse_args(argv)
    from trainer.lab.calf.calf_envs import env_spec

    cfg = load_run_config(args.run_dir)
    res = evaluate_rt((args.host, args.port), env_spec(cfg.env), mode_edge(args.mode),
                      args.episodes, args.seed, args.max_steps, args.transport,
                      args.trace_dir, cfg.delivery())
    print(json.dumps({"returns": res.returns, "successes": res.successes,
                      "latencies_ms": res.latencies_ms}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
