"""Thesis Table 8.4: MiniGrid DoorKey-8x8 success rate per training regime and mode.

    .venv/bin/python bench/calf_table_8_4.py [--steps 200000 --seeds 0 --rt-episodes 2]
        [--whole-plan-steps N --schedule-ms 200 --plan-length 3]

RecurrentPPO (LSTM) on the flat symbolic view; the optional scheduled row credits whole plans
(RecurrentPPO has no per-entry credit). Writes bench/results/calf_table_8_4.{md,json,png}.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from calf_common import (  # noqa: E402
    RESULTS,
    WAIT,
    ensure_evaluated,
    ensure_trained,
    episodes_note,
    extra_rows,
    extra_rows_note,
    extra_rows_record,
    gap_findings,
    parser,
    write,
)

from trainer.lab.calf.evaluate import MODES, recorded_actions  # noqa: E402
from trainer.lab.calf.report import latency_table, markdown_table, plot, summarise  # noqa: E402

THESIS = {"baseline": (94, 76, 73, 61, 44), "delay-only": (91, 87, 84, 77, 64),
          "full": (89, 87, 85, 81, 74)}


def main() -> int:
    p = parser(__doc__, steps=200_000, rt_episodes=2, seeds=(0,))
    p.add_argument("--regimes", nargs="+", default=["baseline", "full"])
    p.add_argument("--env", default="doorkey", help="doorkey (8x8) or doorkey-5x5")
    args = p.parse_args()
    runs = Path(args.runs)
    WAIT["enabled"] = args.wait
    evals = []
    for regime in args.regimes:
        dirs = ensure_trained(runs, args.env, regime, args.seeds, args.steps)
        evals += ensure_evaluated(dirs, MODES, args.episodes, args.rt_episodes, args.reeval)
    more, extra_labels = extra_rows(runs, args, MODES, args.env)
    evals += more
    success = summarise(evals, "success")
    returns = summarise(evals, "return")
    modes = list(MODES)
    actions = ", ".join(sorted({recorded_actions(e) for e in evals}))
    thesis = "\n".join(["| regime | Sim-Clean | Sim+Net | Real-Eth | Wi-Fi-N | Wi-Fi-D |",
                        "|---|---|---|---|---|---|"]
                       + [f"| {r} | " + " | ".join(f"{x}%" for x in v) + " |"
                          for r, v in THESIS.items()])
    md = "\n\n".join([
        f"{args.env} success rate, mean ± std over seeds {args.seeds}; {args.steps} training "
        f"steps per seed{extra_rows_note(args)}; actions {actions}. {episodes_note(success)} "
        "Gap = (Sim-Clean - Wi-Fi-D) / Sim-Clean.",
        markdown_table(success, modes, 100, "%", gap_mode="rt-wifi-degraded"),
        "\n".join(gap_findings(success, args.env, [r for r in args.regimes if r != "baseline"]
                               + extra_labels, "success", 100, "%")),
        "Return (MiniGrid's 1 - 0.9 x steps / limit on success, else 0):",
        markdown_table(returns, modes, digits=2),
        "End-to-end latency p50 / p95 (median over seeds):", latency_table(success, modes),
        "Thesis Table 8.4 (10 seeds):", thesis])
    # one result set per map: the thesis's 8x8 keeps the plain name
    name = "calf_table_8_4" if args.env == "doorkey" else f"calf_table_8_4_{args.env}"
    plot(success, modes, RESULTS / f"{name}.png", "success rate (%)", scale=100,
         title=f"{args.env}: success by training regime and deployment mode")
    write(name, md, {"success": success, "return": returns, "steps": args.steps,
                     "seeds": args.seeds, "actions": actions} | extra_rows_record(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
