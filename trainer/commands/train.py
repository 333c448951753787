"""`pinfactory train`: train a pixel policy and save the model, encoder and head weights."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML file with any of the options below")
    p.add_argument("--algo", help="ppo, a2c, dqn, sac, ddpg or td3 (default ppo)")
    p.add_argument("--task", help="cartpole, pendulum, minigrid-empty, minigrid-doorkey")
    p.add_argument("--encoder", help="miniconv-4, miniconv-16 or nature-cnn")
    p.add_argument("--steps", type=int, help="environment steps (default 20000)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--out", help="output directory (default runs/train)")
    p.add_argument("--n-envs", dest="n_envs", type=int, help="parallel envs for on-policy algos")
    p.add_argument("--no-progress", dest="progress", action="store_const", const=False)


def run(args: argparse.Namespace) -> int:
    from trainer.config import config_from
    from trainer.training import TrainConfig, train

    cfg = config_from(TrainConfig, args)
    cfg.validate()
    _, out = train(cfg)
    print(f"saved {out}/model.zip" + (f" and {out}/encoder.json" if cfg.encoder != "nature-cnn"
                                      else ""))
    return 0
