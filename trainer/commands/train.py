"""`pinfactory train`: train a pixel policy and save the model, encoder and head weights."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML file with any of the options below (flags given "
                                    "override it; keys: docs/config.md)")
    p.add_argument("--algo", help="ppo, a2c, dqn, sac, ddpg or td3 (default ppo)")
    p.add_argument("--task", "--env", dest="task",
                   help="cartpole, pendulum, minigrid-empty, minigrid-doorkey (default cartpole)")
    p.add_argument("--encoder", help="miniconv-4, miniconv-16 or nature-cnn")
    p.add_argument("--steps", type=int, help="environment steps (default 20000)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--out", help="output directory (default runs/train)")
    p.add_argument("--n-envs", dest="n_envs", type=int, help="parallel envs for on-policy algos")
    p.add_argument("--no-progress", dest="progress", action="store_const", const=False)
    p.add_argument("--force", action="store_true", help="write over an earlier run in --out")


def run(args: argparse.Namespace) -> int:
    from trainer.config import config_from
    from trainer.training import TrainConfig, summary_line, train

    cfg = config_from(TrainConfig, args)
    cfg.validate()
    model, out = train(cfg, force=args.force)
    print(f"saved {out}/model.zip" + (f" and {out}/encoder.json" if cfg.encoder != "nature-cnn"
                                      else ""))
    if cfg.tensorboard:
        print(f"TensorBoard logs in {out}/tb (tensorboard --logdir {out}/tb)")
    print(summary_line(model, cfg))
    return 0
