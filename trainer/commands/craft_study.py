"""`pinfactory craft study DIR`: the diversity-generalisation study on a folder of candidates.

k-fold cross-validation over DIR's variants (the accepted ones where DIR/validation.json
exists): for each fold and each training-set size, a pixel DQN (`trainer.lab.craft.dqn`) is
seeded with privileged rollouts, pretrained on them, trained online over a curriculum of the
training variants, and scored on the held-out fold against a random policy
(`trainer.lab.craft.study`). Writes OUT/study.json, OUT/split.png, OUT/scaling.png and each
run's policy (safetensors + JSON) under OUT/runs/. The defaults finish in minutes on two cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from trainer.commands.options import non_negative_int, positive_int, refuse_earlier_output

# trainer.lab.craft.study.BUDGETS, spelled here so that building the parser imports no
# study code (tests/trainer/craft/test_study.py checks the two agree)
BUDGET_CHOICES = ("equal", "per-env")


def sizes_list(text: str) -> tuple[int, ...]:
    """``"10,30,90"`` -> (10, 30, 90): positive, distinct integers."""
    try:
        sizes = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers, "
                                         "e.g. 10,30,90") from None
    if not sizes or any(s < 1 for s in sizes) or len(set(sizes)) != len(sizes):
        raise argparse.ArgumentTypeError(f"{text!r}: sizes must be distinct integers >= 1")
    return tuple(sorted(sizes))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="a `craft generate` folder of candidates")
    p.add_argument("--folds", type=positive_int, default=3, help="cross-validation folds")
    p.add_argument("--sizes", type=sizes_list, default=(2, 6),
                   help="training-set sizes, comma-separated; each a subset of the other "
                        "folds' variants, the smaller inside the larger (default 2,6)")
    p.add_argument("--steps-per-env", type=positive_int, default=500,
                   help="curriculum: online steps on one training variant before rotating")
    p.add_argument("--online-steps", type=non_negative_int, default=None,
                   help="online steps per run, the same for every size (default: "
                        "--steps-per-env x the largest size)")
    p.add_argument("--budget", choices=BUDGET_CHOICES, default="equal",
                   help="equal: every size gets --online-steps (sizes differ in diversity "
                        "only); per-env: a run gets its size x --steps-per-env, the thesis's "
                        "protocol, and its epsilon schedule in proportion")
    p.add_argument("--pretrain-updates", type=non_negative_int, default=200,
                   help="gradient updates on the seeded replay alone before online training")
    p.add_argument("--seed-transitions", type=non_negative_int, default=200,
                   help="privileged transitions per training variant seeding the replay")
    p.add_argument("--encoder", choices=("miniconv", "nature"), default="miniconv",
                   help="MiniConv (miniconv-4, the project's) or NatureCNN")
    p.add_argument("--eval-episodes", type=positive_int, default=10,
                   help="episodes per held-out variant for the trained and the random policy")
    p.add_argument("--eps-anneal-steps", type=non_negative_int, default=None,
                   help="online steps over which epsilon falls 1.0 -> 0.1 (default: a quarter "
                        "of the online steps)")
    p.add_argument("--no-control", action="store_true",
                   help="skip the untrained-network control (scored against random and "
                        "against the trained policy)")
    p.add_argument("--seed", type=int, default=0, help="folds, training sets and learning")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="torch threads (the study is sequential; 1 or 2 on a small machine)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="write over an earlier study in --out")


def run(args: argparse.Namespace) -> int:
    import torch

    from trainer.lab.craft.study import StudyConfig, load_variants, run_study

    refuse_earlier_output(args.out, args.force, "study")
    torch.set_num_threads(args.threads)
    variants = load_variants(Path(args.dir))
    families = {v.family for v in variants}
    if args.budget == "per-env" and args.online_steps is not None:
        raise SystemExit("craft study: --online-steps and --budget per-env exclude each other "
                         "(a per-env run gets its size x --steps-per-env)")
    largest = args.steps_per_env * max(args.sizes)
    online = args.online_steps if args.online_steps is not None else largest
    anneal = args.eps_anneal_steps if args.eps_anneal_steps is not None else online // 4
    config = StudyConfig(folds=args.folds, sizes=args.sizes, steps_per_env=args.steps_per_env,
                         online_steps=None if args.budget == "per-env" else online,
                         budget=args.budget, pretrain_updates=args.pretrain_updates,
                         seed_transitions=args.seed_transitions,
                         eval_episodes=args.eval_episodes, control=not args.no_control,
                         encoder=args.encoder, seed=args.seed,
                         dqn={"eps_anneal_steps": anneal})
    doc = run_study(variants, config, Path(args.out), family=",".join(sorted(families - {""})))
    for row in doc["by_size"]:
        ci = "n/a" if row["lo"] is None else f"[{row['lo']:+.1f}, {row['hi']:+.1f}]"
        print(f"{row['size']:>5} training variants: mean improvement {row['mean']:+.1f}% "
              f"(95% CI {ci}) over {row['n']} held-out variants, "
              f"{100 * row['share_improving']:.0f}% improving")
        vs = row.get("vs_control")
        if vs:
            ci = "n/a" if vs["lo"] is None else f"[{vs['lo']:+.1f}, {vs['hi']:+.1f}]"
            print(f"{'':>5} against the untrained network: {vs['mean']:+.1f}% (95% CI {ci})")
    print(f"wrote {Path(args.out) / 'study.json'}, split.png, scaling.png")
    return 0
