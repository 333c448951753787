"""Thesis Table 5.5: commitment horizon H sweep (base K, ``--h-seeds`` seeds), number of
specialists K sweep (H = 10) and the HMM segmentation baseline at K = 2, from the base run's
teacher.
Writes bench/results/graph_synth_table_5_5_<env>[_BASE][_calls][_novalues][_lbX].{json,md}.

    .venv/bin/python bench/graph_synth_table_5_5.py --env MiniGrid-KeyCorridorS3R3-v0 \\
        [--horizons 1,5,10,20,50] [--ks 2,3,4,5,6] [--h-seeds 1] [--k-seeds 1] [--hmm-seeds 1] \\
        [--finetune-steps 20000] [--eval-episodes 30] [--base NAME] \\
        [--specialist-data regimes|calls] [--no-pretrain-values] [--load-balance 0.01]
"""

from __future__ import annotations

import argparse
import json

from graph_synth_common import (
    RUNS,
    add_variant_options,
    condition_runs,
    pm,
    tag,
    variant,
    variant_label,
    variant_suffix,
    write,
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="MiniGrid-KeyCorridorS3R3-v0")
    p.add_argument("--horizons", default="1,5,10,20,50")
    p.add_argument("--ks", default="2,3,4,5,6")
    p.add_argument("--h-seeds", type=int, default=1)
    p.add_argument("--k-seeds", type=int, default=1)
    p.add_argument("--hmm-seeds", type=int, default=1)
    p.add_argument("--finetune-steps", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--base", default="base", help="name of the base run directory")
    add_variant_options(p)
    a = p.parse_args()
    base = RUNS / tag(a.env) / a.base
    k0 = json.loads((base / "regimes.json").read_text())["k"]
    common = {"finetune_steps": a.finetune_steps, "eval_episodes": a.eval_episodes,
              "base_name": a.base, **variant(a)}
    sweeps: dict[str, dict[str, list]] = {"horizon": {}, "k": {}, "hmm": {}}
    for h in [int(x) for x in a.horizons.split(",") if x]:
        sweeps["horizon"][str(h)] = condition_runs(a.env, "saliency", a.h_seeds, k=k0, horizon=h,
                                                   **common)
    for k in [int(x) for x in a.ks.split(",") if x]:
        sweeps["k"][str(k)] = condition_runs(a.env, "saliency", a.k_seeds, k=k, horizon=10,
                                             **common)
    if a.hmm_seeds:
        sweeps["hmm"]["2"] = condition_runs(a.env, "hmm", a.hmm_seeds, k=2, horizon=10,
                                            **common)
    lines = [f"### Table 5.5: {a.env} ablations ({a.finetune_steps} fine-tuning steps, "
             f"{a.eval_episodes} evaluation episodes per seed){variant_label(**variant(a))}", "",
             "| ablation | return | SR (%) | collapse | seeds |", "|---|---|---|---|---|"]
    titles = {"horizon": f"Commitment horizon H for the K = {k0} graph",
              "k": "Number of specialists K with H = 10",
              "hmm": "HMM segmentation at K = 2, H = 10"}
    for sweep, runs in sweeps.items():
        if not runs:
            continue
        lines.append(f"| *{titles[sweep]}* | | | | |")
        for key, res in runs.items():
            name = f"H = {key}" if sweep == "horizon" else f"K = {key}"
            lines.append(f"| {name} | {pm(res, 'return', '.3f')} | {pm(res, 'success_pct')} | "
                         f"{pm(res, 'collapse', '.2f')} | {len(res)} |")
    write(f"graph_synth_table_5_5_{tag(a.env)}" + ("" if a.base == "base" else f"_{a.base}")
          + variant_suffix(**variant(a)),
          {"env": a.env, "base_k": k0, "args": vars(a), "sweeps": sweeps}, "\n".join(lines))


if __name__ == "__main__":
    main()
