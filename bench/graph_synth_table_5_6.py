"""Thesis Table 5.6: teacher, synthesised graph and monolithic student on the auxiliary
environments (FourRooms, UnlockPickup, MemoryS13 by default), each from its own base run.
Writes bench/results/graph_synth_table_5_6[_BASE][_calls][_novalues][_lbX].{json,md} (or
``--name``).

    .venv/bin/python bench/graph_synth_table_5_6.py [--envs MiniGrid-FourRooms-v0,...] \\
        [--teacher-steps 300000] [--seeds 3] [--finetune-steps 20000] [--eval-episodes 30] \\
        [--base NAME] [--teacher-from ppo|expert] [--expert explore|omniscient] \\
        [--specialist-data regimes|calls] [--no-pretrain-values] [--load-balance 0.01] \\
        [--name NAME]
"""

from __future__ import annotations

import argparse
import json

from graph_synth_common import (
    add_variant_options,
    base_run,
    condition_runs,
    pm,
    variant,
    variant_label,
    variant_suffix,
    write,
)

DEFAULT = "MiniGrid-FourRooms-v0,MiniGrid-UnlockPickup-v0,MiniGrid-MemoryS13-v0"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default=DEFAULT)
    p.add_argument("--teacher-steps", type=int, default=300_000)
    p.add_argument("--rollout-steps", type=int, default=20_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--finetune-steps", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--mask-episodes", type=int, default=20)
    p.add_argument("--base", default="base", help="name of each environment's base run")
    add_variant_options(p)
    p.add_argument("--name", help="the result files' name (default: from the base and the "
                                  "variant options)")
    p.add_argument("--teacher-from", choices=("ppo", "expert"), default="ppo",
                   help="expert: DAgger from the privileged planner (--teacher-steps steps)")
    p.add_argument("--expert", default="explore",
                   help="the expert's view (explore|omniscient), one for all or one per env")
    a = p.parse_args()
    envs = a.envs.split(",")
    views = a.expert.split(",")
    if len(views) not in (1, len(envs)):
        p.error(f"--expert={a.expert!r}: give one view or one per environment ({len(envs)})")
    views = views * len(envs) if len(views) == 1 else views
    rows = {}
    source = "PPO" if a.teacher_from == "ppo" else f"DAgger from the {a.expert} expert"
    source = source if len(set(views)) < 2 else "DAgger from the expert (view per row)"
    lines = [f"### Table 5.6 ({a.teacher_steps} teacher steps, {source}, "
             f"{a.finetune_steps} fine-tuning "
             f"steps, {a.eval_episodes} evaluation episodes x {a.seeds} seeds)"
             f"{variant_label(**variant(a))}", "",
             "| environment | K | teacher SR (%) | graph SR (%) | monolithic SR (%) | "
             "masking top / random / none (%) |", "|---|---|---|---|---|---|"]
    for env, view in zip(envs, views, strict=True):
        base = base_run(env, a.teacher_steps, a.rollout_steps, a.finetune_steps,
                        a.mask_episodes, a.eval_episodes, base=a.base,
                        teacher_from=a.teacher_from, expert=view)
        k = json.loads((base / "regimes.json").read_text())["k"]
        mask = json.loads((base / "masking.json").read_text())
        common = {"k": k, "horizon": 10, "finetune_steps": a.finetune_steps,
                  "eval_episodes": a.eval_episodes, "base_name": a.base, **variant(a)}
        graph = condition_runs(env, "saliency", a.seeds, **common)
        mono = condition_runs(env, "mono-std", a.seeds, **common)
        teacher = graph[0]["teacher_success_pct"]
        rows[env] = {"expert": view if a.teacher_from == "expert" else None, "k": k,
                     "teacher_success_pct": teacher, "graph": graph, "mono": mono,
                     "masking": mask}
        m = "—" if mask.get("skipped") else (f"{mask['top']['success_pct']:.0f} / "
                                             f"{mask['random']['success_pct']:.0f} / "
                                             f"{mask['none']['success_pct']:.0f}")
        name = env if a.teacher_from == "ppo" or len(set(views)) < 2 else f"{env} ({view})"
        lines.append(f"| {name} | {k} | {teacher:.1f} | {pm(graph, 'success_pct')} | "
                     f"{pm(mono, 'success_pct')} | {m} |")
    write(a.name or ("graph_synth_table_5_6" + ("" if a.base == "base" else f"_{a.base}")
                     + variant_suffix(**variant(a))),
          {"args": vars(a), "envs": rows}, "\n".join(lines))


if __name__ == "__main__":
    main()
