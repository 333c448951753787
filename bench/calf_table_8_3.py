"""Thesis Table 8.3: CartPole return per training regime (rows) and deployment mode (columns).

    .venv/bin/python bench/calf_table_8_3.py [--steps 150000 --seeds 0 1 2 --rt-episodes 2]

Writes bench/results/calf_table_8_3.{md,json,png}.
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

from trainer.lab.calf.evaluate import MODES  # noqa: E402
from trainer.lab.calf.report import latency_table, markdown_table, plot, summarise  # noqa: E402

REGIMES = ("baseline", "delay-only", "full")
THESIS = {"baseline": (495, 310, 288, 173, 92), "delay-only": (482, 468, 425, 348, 218),
          "full": (476, 472, 458, 442, 378)}


def main() -> int:
    args = parser(__doc__, steps=150_000, rt_episodes=2).parse_args()
    runs = Path(args.runs)
    WAIT["enabled"] = args.wait
    evals = []
    for regime in REGIMES:
        dirs = ensure_trained(runs, "cartpole", regime, args.seeds, args.steps)
        evals += ensure_evaluated(dirs, MODES, args.episodes, args.rt_episodes, args.reeval)
    more, extra_labels = extra_rows(runs, args, MODES)
    evals += more
    summary = summarise(evals, "return")
    modes = list(MODES)
    fulls = ["full", *extra_labels]
    thesis = "\n".join(["| regime | Sim-Clean | Sim+Net | Real-Eth | Wi-Fi-N | Wi-Fi-D |",
                        "|---|---|---|---|---|---|"]
                       + [f"| {r} | " + " | ".join(map(str, v)) + " |" for r, v in THESIS.items()])
    findings = gap_findings(summary, "cartpole", fulls)
    extra = extra_rows_note(args)
    md = "\n\n".join([
        f"CartPole return, mean ± std over seeds {args.seeds}; {args.steps} training steps per "
        f"seed{extra}. {episodes_note(summary)} Gap = (Sim-Clean - Wi-Fi-D) / Sim-Clean.",
        markdown_table(summary, modes, gap_mode="rt-wifi-degraded"),
        "\n".join(findings),
        "End-to-end latency p50 / p95 (median over seeds):", latency_table(summary, modes),
        "Thesis Table 8.3 (10 seeds):", thesis])
    plot(summary, modes, RESULTS / "calf_table_8_3.png", "episode return",
         title="CartPole: return by training regime and deployment mode")
    write("calf_table_8_3", md, {"summary": summary, "steps": args.steps, "seeds": args.seeds,
                                 "episodes": args.episodes, "rt_episodes": args.rt_episodes}
          | extra_rows_record(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
