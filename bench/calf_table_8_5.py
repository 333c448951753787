"""Thesis Table 8.5: CartPole ablation of network pathologies, evaluated on Wi-Fi-degraded.

    .venv/bin/python bench/calf_table_8_5.py [--steps 150000 --seeds 0 1 2 --rt-episodes 2]

Baseline, latency-only (constant 50 ms: the same link, so the same runs, as Table 8.3's
delay-only) and full come from the Table 8.3 runs when present; stochastic and loss-only are
trained here. Writes bench/results/calf_table_8_5.{md,json,png}.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from calf_common import (  # noqa: E402
    RESULTS,
    SCHEDULED_ROWS,
    WAIT,
    ensure_evaluated,
    ensure_trained,
    episodes_note,
    extra_rows,
    extra_rows_note,
    extra_rows_record,
    parser,
    write,
)

from trainer.lab.calf.evaluate import compare_regimes  # noqa: E402
from trainer.lab.calf.report import markdown_table, plot, summarise  # noqa: E402

# (row label, training regime directory); latency-only shares delay-only's link and runs.
ROWS = (("baseline", "baseline"), ("latency-only", "delay-only"),
        ("stochastic", "stochastic"), ("loss-only", "loss-only"), ("full", "full"))
MODES = ("sim-clean", "sim-degraded", "rt-wifi-degraded")
THESIS = {"baseline": "92 ± 54", "latency-only": "275 ± 52", "stochastic": "315 ± 47",
          "loss-only": "308 ± 49", "full": "378 ± 41"}


def main() -> int:
    args = parser(__doc__, steps=150_000, rt_episodes=2).parse_args()
    runs = Path(args.runs)
    WAIT["enabled"] = args.wait
    evals = []
    for label, reg in ROWS:
        dirs = ensure_trained(runs, "cartpole", reg, args.seeds, args.steps)
        for ev in ensure_evaluated(dirs, MODES, args.episodes, args.rt_episodes, args.reeval):
            ev["config"]["regime"] = label
            evals.append(ev)
    more, extra_labels = extra_rows(runs, args, MODES)
    evals += more
    rows = list(ROWS) + [(label, label) for label in extra_labels]
    thesis = dict(THESIS)
    for label in extra_labels:  # the thesis has no scheduled row
        scheduled = label in {row_label for row_label, _, _ in SCHEDULED_ROWS.values()}
        thesis[label] = "-" if scheduled else THESIS["full"]
    summary = summarise(evals, "return")
    summary = {f"cartpole/{label}": summary[f"cartpole/{label}"] for label, _ in rows}
    def per_seed(label: str, mode: str) -> list[float]:
        return summary[f"cartpole/{label}"]["modes"][mode]["per_seed"]

    tests = {mode: {label: compare_regimes(per_seed("full", mode), per_seed(label, mode))
                    for label, _ in rows if label != "full"}
             for mode in ("sim-degraded", "rt-wifi-degraded")}
    table = markdown_table(summary, list(MODES), gap_mode="rt-wifi-degraded")
    lines = table.splitlines()
    lines[0] += " thesis (Wi-Fi-D) | full vs row, Sim+Net-D | full vs row, Wi-Fi-D |"
    lines[1] += "---|---|---|"
    for i, (label, _) in enumerate(rows):
        cells = []
        for mode in ("sim-degraded", "rt-wifi-degraded"):
            t = tests[mode].get(label, {})
            cells.append(f"t={t['t']:.2f}, p={t['p']:.3f}" if t else "-")
        lines[i + 2] += f" {thesis[label]} | {cells[0]} | {cells[1]} |"
    extra = extra_rows_note(args)
    md = "\n\n".join([
        f"CartPole ablation: return, mean ± std over seeds {args.seeds}; {args.steps} steps "
        f"per seed{extra}. {episodes_note(summary)} Paired t-tests across seeds. "
        "Sim+Net-D: virtual clock with the "
        "Wi-Fi-degraded model; Wi-Fi-D: real time over the bridge through the wall-clock shim.",
        "\n".join(lines)])
    plot(summary, list(MODES), RESULTS / "calf_table_8_5.png", "episode return",
         title="CartPole ablation under Wi-Fi-degraded")
    write("calf_table_8_5", md, {"summary": summary, "tests_full_vs": tests,
                                 "steps": args.steps, "seeds": args.seeds}
          | extra_rows_record(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
