"""The ENV-CRAFT generalisation study (thesis §6.5) at a budget this machine can run.

    .venv/bin/python -m bench.craft_study                    # the recorded run (34 min here)
    .venv/bin/python -m bench.craft_study --variants 12 --sizes 2,6 --online-steps 2000 \\
        --pretrain-updates 200 --eval-episodes 5              # a probe of a few minutes
    .venv/bin/python -m bench.craft_study --budget per-env --steps-per-env 1000 \\
        --name craft_study_per_env                            # the thesis's budget rule

Tetris variants (`craft generate --family tetris`), validated (`craft validate`, all stages;
the study uses the accepted ones), k-fold cross-validation with nested training sets of
several sizes: per fold and size a pixel DQN is seeded with privileged rollouts, pretrained on
them, trained online over a curriculum of the training variants and scored on the held-out
fold against a random policy (`trainer.lab.craft.study`). It first measures this machine's
environment and learner speed and prints the projected time. Prints the table; writes
bench/results/craft_study.json, craft_study_split.png and craft_study_scaling.png (copied to
docs/img/).

The thesis's budget per split: 900 training environments x 1,000 seeded transitions,
250,000 pretraining updates, ~9M online steps (10,000 per environment), 1,000 evaluation
episodes per policy and held-out environment. This run's is recorded beside it in the JSON.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, table, write_result

DOCS_IMG = Path(__file__).resolve().parent.parent / "docs" / "img"
THESIS = {"training_envs_per_split": 900, "seeded_transitions_per_env": 1000,
          "pretrain_updates": 250_000, "online_steps_per_split": 9_000_000,
          "steps_per_env": 10_000, "eval_episodes": 1000, "folds": 10,
          "sizes": [100, 300, 500, 700, 900]}


def measure_speed(family: Any, encoder: str, threads: int) -> dict[str, float]:
    """Random-policy environment steps per second and learner updates per second here."""
    import torch

    from trainer.lab.craft.dqn import DQNAgent, DQNConfig
    from trainer.lab.craft.replay import NStep, PrioritizedReplay

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    env = family.make_env(family.sample_params(rng))
    env.reset(seed=0)
    t0 = time.perf_counter()
    steps = 0
    frames = []
    while time.perf_counter() - t0 < 1.0:
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        frames.append(obs)
        steps += 1
        if term or trunc:
            env.reset()
    env_rate = steps / (time.perf_counter() - t0)
    agent = DQNAgent(DQNConfig(encoder=encoder))
    replay = PrioritizedReplay(512)
    for i in range(512):
        replay.add(NStep(frames[i % len(frames)], i % 20, 0.0, frames[(i + 1) % len(frames)],
                         False, 0.97))
    for _ in range(3):
        agent.update(replay)
    t0 = time.perf_counter()
    for _ in range(20):
        agent.update(replay)
    update_rate = 20 / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for i in range(100):
        agent.act(frames[i % len(frames)], 0.0)
    act_rate = 100 / (time.perf_counter() - t0)
    return {"env_steps_per_s": env_rate, "updates_per_s": update_rate,
            "greedy_actions_per_s": act_rate}


def projected_seconds(speed: dict[str, float], config: Any) -> float:
    """A rough time for the study (a `StudyConfig`): per run, pretraining, online steps (an
    action and a quarter update each) and seeding; evaluation is not counted."""
    per_step = 1 / speed["env_steps_per_s"] + 1 / speed["greedy_actions_per_s"] \
        + 0.25 / speed["updates_per_s"]
    online = sum(config.online_steps_for(size) for size in config.sizes)
    return config.folds * (len(config.sizes) * config.pretrain_updates / speed["updates_per_s"]
                           + online * per_step)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", type=int, default=45,
                    help="accepted Tetris variants in the study")
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--sizes", default="3,10,30", help="training-set sizes")
    ap.add_argument("--online-steps", type=int, default=15_000,
                    help="online steps per run (every size the same; budget equal)")
    ap.add_argument("--budget", choices=("equal", "per-env"), default="equal",
                    help="per-env: a run gets its size x --steps-per-env online steps (the "
                         "thesis's rule; default --steps-per-env 1000 then)")
    ap.add_argument("--steps-per-env", type=int, default=None,
                    help="curriculum: steps on one variant before rotating (default: online "
                         "steps / the largest size, one cycle through the largest set)")
    ap.add_argument("--pretrain-updates", type=int, default=1500)
    ap.add_argument("--seed-transitions", type=int, default=300,
                    help="privileged transitions per training variant")
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--encoder", default="miniconv", choices=("miniconv", "nature"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-validate", action="store_true",
                    help="use the generated variants without `craft validate`")
    ap.add_argument("--name", default="craft_study", help="result file stem")
    args = ap.parse_args(argv)

    import torch

    from trainer.lab.craft.candidates import write_family_candidates
    from trainer.lab.craft.families import FAMILIES
    from trainer.lab.craft.study import StudyConfig, load_variants, run_study

    torch.set_num_threads(args.threads)
    sizes = tuple(sorted(int(s) for s in args.sizes.split(",")))
    if args.steps_per_env is None:
        args.steps_per_env = 1000 if args.budget == "per-env" \
            else max(args.online_steps // max(sizes), 1)
    per_env = args.budget == "per-env"
    config = StudyConfig(folds=args.folds, sizes=sizes, steps_per_env=args.steps_per_env,
                         online_steps=None if per_env else args.online_steps,
                         budget=args.budget,
                         pretrain_updates=args.pretrain_updates,
                         seed_transitions=args.seed_transitions,
                         eval_episodes=args.eval_episodes, encoder=args.encoder,
                         seed=args.seed)
    largest_online = config.total_online_steps  # the largest size's, under either budget
    config.dqn = {"eps_anneal_steps": largest_online // 4,
                  "per_beta_steps": args.pretrain_updates + largest_online // 4}
    config.validate()
    t_all = time.perf_counter()
    speed = measure_speed(FAMILIES["tetris"], args.encoder, args.threads)
    runs = args.folds * len(sizes)
    projection = projected_seconds(speed, config)
    print(f"speed here: {speed['env_steps_per_s']:.0f} random env steps/s, "
          f"{speed['updates_per_s']:.1f} updates/s (batch 32), "
          f"{speed['greedy_actions_per_s']:.0f} greedy actions/s; "
          f"{runs} runs projected at ~{projection / 60:.0f} min plus seeding and evaluation")

    work = Path(tempfile.mkdtemp(prefix="craft-study-"))
    try:
        candidates = work / "candidates"
        # generate more than needed: some variants may not pass validation
        count = args.variants if args.no_validate else int(args.variants * 1.5) + 5
        write_family_candidates("tetris", count, candidates, seed=args.seed)
        validation: dict[str, Any] = {"validated": not args.no_validate}
        if not args.no_validate:
            from trainer.lab.craft.candidates import candidate_folders
            from trainer.lab.craft.validation import validate_candidate, write_validation

            t0 = time.perf_counter()
            verdicts = [validate_candidate(folder) for folder in candidate_folders(candidates)]
            write_validation(candidates, verdicts)
            accepted = [v.id for v in verdicts if v.accepted]
            validation.update(generated=count, accepted=len(accepted),
                              seconds=round(time.perf_counter() - t0, 1),
                              rejected={v.id: f"{v.stage}: {v.reason}" for v in verdicts
                                        if not v.accepted})
            print(f"validated {count} variants: {len(accepted)} accepted "
                  f"({validation['seconds']:.0f} s)")
            if len(accepted) < args.variants:
                raise SystemExit(f"only {len(accepted)} variants accepted, "
                                 f"{args.variants} asked for")
            variants = load_variants(candidates, accepted[:args.variants])
        else:
            variants = load_variants(candidates)[:args.variants]
        out = work / "study"
        doc = run_study(variants, config, out, family="tetris",
                        log=lambda line: print("  " + line, flush=True))
        RESULTS.mkdir(parents=True, exist_ok=True)
        DOCS_IMG.mkdir(parents=True, exist_ok=True)
        for fig in ("split", "scaling"):
            target = RESULTS / f"{args.name}_{fig}.png"
            shutil.copyfile(out / f"{fig}.png", target)
            shutil.copyfile(target, DOCS_IMG / target.name)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    wall = time.perf_counter() - t_all
    def ci(r: dict[str, Any]) -> str:
        return "n/a" if r["lo"] is None else f"[{r['lo']:+.1f}, {r['hi']:+.1f}]"

    rows = [[r["size"], r["n"], f"{r['mean']:+.1f}", ci(r),
             f"{100 * r['share_improving']:.0f}%",
             ", ".join(f"{m:+.1f}" for m in r["fold_means"]),
             f"{r['vs_control']['mean']:+.1f} {ci(r['vs_control'])}" if r["vs_control"]
             else "-"] for r in doc["by_size"]]
    print()
    print(table(["training variants", "held-out variants", "mean improvement over random %",
                 "95% CI", "improving", "fold means %", "vs untrained network % (95% CI)"],
                rows))
    if doc["control_summary"]:
        c = doc["control_summary"]
        print(f"untrained network (greedy) vs random: {c['mean']:+.1f}% (95% CI {ci(c)}) over "
              f"{c['n']} held-out variants")
    run_rows = [[r["fold"], r["size"], r["seeded"], r["online_steps"],
                 f"{r['summary']['mean']:+.1f}", f"{r['seconds']['total']:.0f}"]
                for r in doc["runs"]]
    print()
    print(table(["fold", "size", "seeded transitions", "online steps", "mean improvement %",
                 "seconds"], run_rows))
    budget = {"this_run": {"folds": args.folds, "variants": len(variants),
                           "sizes": list(sizes),
                           "seeded_transitions_per_env": args.seed_transitions,
                           "pretrain_updates": args.pretrain_updates,
                           "budget": args.budget,
                           "online_steps_per_run": {size: config.online_steps_for(size)
                                                    for size in sizes},
                           "steps_per_env": args.steps_per_env,
                           "eval_episodes": args.eval_episodes, "encoder": args.encoder,
                           "threads": args.threads},
              "thesis": THESIS,
              "online_steps_ratio_to_thesis": largest_online
              / THESIS["online_steps_per_split"]}
    path = write_result(args.name, {"speed": speed, "projected_seconds": projection,
                                    "wall_seconds": round(wall, 1), "budget": budget,
                                    "validation": validation, "study": doc})
    print(f"\nwall {wall / 60:.1f} min; wrote {path}, {args.name}_split.png, "
          f"{args.name}_scaling.png (and docs/img/)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
