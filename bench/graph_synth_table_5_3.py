"""Thesis Table 5.3 and the masking validation: regime statistics of the silhouette-selected K,
each stage's time, and top-20% saliency masking vs random masking (teacher only).

Runs (or resumes) the environment's base run: teacher, rollouts, saliency, regimes, masking,
units, fine-tuning, graph, evaluation, figures. Writes
bench/results/graph_synth_table_5_3_<env>.{json,md} and copies the run's figures next to them.

    .venv/bin/python bench/graph_synth_table_5_3.py --env MiniGrid-KeyCorridorS3R3-v0 \\
        [--teacher-steps 400000] [--rollout-steps 20000] [--finetune-steps 50000] \\
        [--base NAME] [--curriculum ID,ID] [--teacher-from ppo|expert] [--expert explore]
"""

from __future__ import annotations

import argparse
import shutil

from graph_synth_common import RESULTS, base_run, tag, write


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="MiniGrid-KeyCorridorS3R3-v0")
    p.add_argument("--teacher-steps", type=int, default=400_000)
    p.add_argument("--rollout-steps", type=int, default=20_000)
    p.add_argument("--finetune-steps", type=int, default=50_000)
    p.add_argument("--mask-episodes", type=int, default=20)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--base", default="base", help="name of the base run directory")
    p.add_argument("--curriculum", default="", help="easier ids the teacher trains on first")
    p.add_argument("--teacher-from", choices=("ppo", "expert"), default="ppo",
                   help="expert: DAgger from the privileged planner (--teacher-steps steps)")
    p.add_argument("--expert", choices=("explore", "omniscient"), default="explore")
    p.add_argument("--dagger-iterations", type=int, default=6)
    a = p.parse_args()
    run = base_run(a.env, a.teacher_steps, a.rollout_steps, a.finetune_steps, a.mask_episodes,
                   a.eval_episodes, base=a.base,
                   curriculum=tuple(x for x in a.curriculum.split(",") if x),
                   teacher_from=a.teacher_from, expert=a.expert,
                   dagger_iterations=a.dagger_iterations)
    import json

    reg = json.loads((run / "regimes.json").read_text())
    mask = json.loads((run / "masking.json").read_text())
    ev = json.loads((run / "eval.json").read_text())
    stages = json.loads((run / "manifest.json").read_text())["stages"]
    secs = {name: rec["seconds"] for name, rec in stages.items()}
    to_regimes = sum(secs.get(s, 0.0) for s in ("rollouts", "saliency", "regimes"))
    lines = [f"### Table 5.3: regimes of the silhouette-selected K = {reg['k']} ({a.env}, "
             f"base run {a.base!r})", "",
             "| regime | size (%) | frames | silhouette | dominant action (%) | mean position |",
             "|---|---|---|---|---|---|"]
    for r in reg["regimes"]:
        sil = "—" if r["silhouette"] is None else f"{r['silhouette']:.3f}"
        pos = "—" if r["mean_position"] is None else f"{r['mean_position']:.2f}"
        lines.append(f"| {r['regime']} | {r['size_pct']:.1f} | {r['frames']} | {sil} | "
                     f"{r['dominant_action']} ({r['dominant_action_pct']:.0f}%) | {pos} |")
    sil = ", ".join(f"K={k}: {v:.3f}" for k, v in reg["silhouette"].items())
    lines += ["", f"Silhouette by K (PCA {reg['pca']['components']} components, "
              f"{100 * reg['pca']['explained']:.1f}% of variance): {sil}.",
              f"Label switch rate per step: raw {reg['switch_rate_raw']:.3f}, smoothed "
              f"{reg['switch_rate_smoothed']:.3f}.", ""]
    if not mask.get("skipped"):
        lines += [f"Masking validation ({mask['episodes']} held-out episodes per mode, "
                  f"{100 * mask['fraction']:.0f}% of inputs set to 0): teacher success "
                  f"unmasked {mask['none']['success_pct']:.1f}%, top-saliency masked "
                  f"{mask['top']['success_pct']:.1f}%, random masked "
                  f"{mask['random']['success_pct']:.1f}%.", ""]
    lines += ["Stage times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in secs.items()),
              f"Rollouts + saliency + regime selection: {to_regimes:.1f} s.",
              f"Graph after fine-tuning: success {ev['success_pct']:.1f}% over {ev['episodes']} "
              f"episodes (teacher {ev['teacher_success_pct']:.1f}% on its rollouts)."]
    name = f"graph_synth_table_5_3_{tag(a.env)}" + ("" if a.base == "base" else f"_{a.base}")
    for png in ("saliency_maps", "pca", "labels", "timeline"):
        shutil.copyfile(run / f"{png}.png", RESULTS / f"{name}_{png}.png")
    write(name, {"env": a.env, "regimes": reg, "masking": mask, "stage_seconds": secs,
                 "saliency_to_regimes_s": to_regimes, "eval": ev, "args": vars(a)},
          "\n".join(lines))


if __name__ == "__main__":
    main()
