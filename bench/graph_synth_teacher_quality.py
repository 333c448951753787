"""How teacher quality moves the synthesised graph's success: DAgger teachers of graded quality
(the expert imitated on growing budgets) through the same pipeline, next to the recorded PPO
teachers of the same environment.

Each budget is a base run ``<prefix><steps>`` (teacher by DAgger from the expert on ``steps``
environment steps, rollouts, saliency, silhouette K, units, fine-tuning, evaluation; masking is
skipped). Rows of earlier base runs named by ``--recorded`` (e.g. the PPO and curriculum
teachers) are read from their run directories and listed alongside. Writes
bench/results/graph_synth_teacher_quality_<env>.{json,md}.

    .venv/bin/python bench/graph_synth_teacher_quality.py --env MiniGrid-KeyCorridorS3R3-v0 \\
        [--budgets 1000,3000,10000] [--finetune-steps 15000] [--eval-episodes 30] \\
        [--recorded base,curriculum,expert,NAME]

A recorded run may be any base run directory of the environment, e.g. one made with
``pinfactory graph synth --teacher-from expert --expert-ppo-steps N --out
bench/results/runs/graph_synth/<env>/NAME``.
"""

from __future__ import annotations

import argparse
import json

from graph_synth_common import RUNS, base_run, tag, write


def _row(run) -> dict:
    manifest = json.loads((run / "manifest.json").read_text())
    ev = json.loads((run / "eval.json").read_text())
    teacher = manifest["stages"].get("teacher", {}).get("summary", {})
    cfg = manifest["config"]
    source = teacher.get("source", "?")
    if source == "trained":
        source = "PPO" + (" + curriculum" if cfg.get("curriculum") else "")
    elif teacher.get("ppo_steps"):
        source += f", then {teacher['ppo_steps']} PPO steps"
    return {"run": run.name, "source": source, "teacher_steps": cfg["teacher_steps"],
            "teacher_success_pct": ev["teacher_success_pct"], "k": ev.get("k", len(ev["usage"])),
            "graph_success_pct": ev["success_pct"], "graph_return": ev["return"],
            "eval_episodes": ev["episodes"], "finetune_steps": cfg["finetune_steps"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="MiniGrid-KeyCorridorS3R3-v0")
    p.add_argument("--budgets", default="1000,3000,10000")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--rollout-steps", type=int, default=20_000)
    p.add_argument("--finetune-steps", type=int, default=15_000)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--prefix", default="expert_q")
    p.add_argument("--recorded", default="base,curriculum,expert",
                   help="earlier base runs of the environment to list alongside")
    a = p.parse_args()
    rows = []
    for name in [x for x in a.recorded.split(",") if x]:
        run = RUNS / tag(a.env) / name
        if (run / "eval.json").exists():
            rows.append(_row(run))
    for steps in [int(x) for x in a.budgets.split(",") if x]:
        run = base_run(a.env, steps, a.rollout_steps, a.finetune_steps, mask_episodes=0,
                       eval_episodes=a.eval_episodes, base=f"{a.prefix}{steps}",
                       teacher_from="expert", dagger_iterations=min(a.iterations, steps))
        rows.append(_row(run))
    rows.sort(key=lambda r: r["teacher_success_pct"])
    lines = [f"### Teacher quality vs graph success ({a.env}; silhouette K, H = 10)", "",
             "| base run | teacher | teacher steps | teacher SR (%) | K | fine-tuning steps | "
             "graph SR (%) | episodes |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['source']} | {r['teacher_steps']} | "
                     f"{r['teacher_success_pct']:.1f} | {r['k']} | {r['finetune_steps']} | "
                     f"{r['graph_success_pct']:.1f} | {r['eval_episodes']} |")
    write(f"graph_synth_teacher_quality_{tag(a.env)}", {"env": a.env, "args": vars(a),
                                                         "rows": rows}, "\n".join(lines))


if __name__ == "__main__":
    main()
