"""Thesis Table 5.4: the saliency graph against its baselines over fine-tuning seeds.

Conditions (``trainer.lab.synthesis.baselines``): saliency (ours), random decomposition, raw
observation clustering, hidden-state clustering, no temporal smoothing, monolithic students
with standard and teacher hyperparameters (HMM is in Table 5.5). Every condition starts from
the base run's teacher, rollouts and saliency (run graph_synth_table_5_3.py first) at the
base run's K. Writes bench/results/graph_synth_table_5_4_<env>.{json,md}.

    .venv/bin/python bench/graph_synth_table_5_4.py --env MiniGrid-KeyCorridorS3R3-v0 \\
        [--seeds 3] [--finetune-steps 20000] [--eval-episodes 30] [--conditions saliency,...] \\
        [--base NAME] [--specialist-data regimes|calls] [--no-pretrain-values] \\
        [--load-balance 0.01] [--name NAME]

``--specialist-data``, ``--no-pretrain-values`` and ``--load-balance`` are `pinfactory graph
synth`'s; away from their defaults each adds a suffix (``_calls``, ``_novalues``, ``_lbX``) to
the run directories and the result files.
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

DEFAULT = "saliency,random,raw,hidden,no-smoothing,mono-std,mono-teacher"
LABEL = {"saliency": "Saliency graph (ours)", "random": "Random decomposition",
         "raw": "Raw observation clustering", "hidden": "Hidden-state clustering",
         "no-smoothing": "No temporal smoothing", "mono-std": "Monolithic (std. HP)",
         "mono-teacher": "Monolithic (teacher HP)", "hmm": "HMM segmentation"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="MiniGrid-KeyCorridorS3R3-v0")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--finetune-steps", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--conditions", default=DEFAULT)
    p.add_argument("--base", default="base", help="name of the base run directory")
    add_variant_options(p)
    p.add_argument("--name", help="the result files' name (default: from the env, the base "
                                  "and the variant options)")
    a = p.parse_args()
    base = RUNS / tag(a.env) / a.base
    k = json.loads((base / "regimes.json").read_text())["k"]
    teacher = json.loads((base / "eval.json").read_text())["teacher_success_pct"]
    rows = {}
    for cond in a.conditions.split(","):
        rows[cond] = condition_runs(a.env, cond, a.seeds, k=k, horizon=a.horizon,
                                    finetune_steps=a.finetune_steps,
                                    eval_episodes=a.eval_episodes, base_name=a.base,
                                    **variant(a))
    lines = [f"### Table 5.4: {a.env}, K = {k}, H = {a.horizon}, {a.finetune_steps} fine-tuning "
             f"steps, {a.eval_episodes} evaluation episodes x {a.seeds} seeds"
             f"{variant_label(**variant(a))}", "",
             "| condition | return | SR (%) | entropy (nats) | collapse |", "|---|---|---|---|---|",
             f"| Teacher (reference, its rollouts) | — | {teacher:.1f} | — | — |"]
    for cond, res in rows.items():
        mono = cond.startswith("mono")
        lines.append(f"| {LABEL.get(cond, cond)} | {pm(res, 'return', '.3f')} | "
                     f"{pm(res, 'success_pct')} | {'—' if mono else pm(res, 'entropy', '.3f')} | "
                     f"{'—' if mono else pm(res, 'collapse', '.2f')} |")
    suffix = ("" if a.base == "base" else f"_{a.base}") + variant_suffix(**variant(a))
    write(a.name or f"graph_synth_table_5_4_{tag(a.env)}{suffix}",
          {"env": a.env, "k": k, "teacher_success_pct": teacher, "args": vars(a),
           "conditions": rows}, "\n".join(lines))


if __name__ == "__main__":
    main()
