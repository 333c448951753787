"""`pinfactory demo`: the main job on embedded defaults.

Trains a small MiniConv policy on pixel CartPole briefly, then shows that the encoder the device
runs (numpy reference, and the GLSL passes on this machine's GL driver) computes the same uint8
feature map as the trained torch encoder.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=2048, help="training steps (default 2048)")
    p.add_argument("--encoder", default="miniconv-4", help="miniconv-4 or miniconv-16")
    p.add_argument("--out", help="keep the run here (default: a temporary directory)")
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from trainer.envs import make_pixel_env
    from trainer.parity import compare, torch_encode
    from trainer.training import TrainConfig, find_extractor, train

    out = Path(args.out or tempfile.mkdtemp(prefix="pinfactory-demo-"))
    cfg = TrainConfig(algo="ppo", task="cartpole", encoder=args.encoder, steps=args.steps,
                      seed=args.seed, out=str(out), n_envs=2, tensorboard=False)
    print(f"[1/3] training PPO + {cfg.encoder} on pixel CartPole for {cfg.steps} steps")
    model, out = train(cfg)
    encoder = find_extractor(model).encoder

    print("[2/3] collecting observations from the trained policy")
    env = make_pixel_env("cartpole")
    obs, _ = env.reset(seed=args.seed + 1)
    stacks, episode_return, returns = [], 0.0, []
    for _ in range(300):
        stacks.append(obs)
        action, _ = model.predict(obs[None].transpose(0, 3, 1, 2), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(int(action[0]))
        episode_return += float(reward)
        if terminated or truncated:
            returns.append(episode_return)
            episode_return = 0.0
            obs, _ = env.reset()
    rng = np.random.default_rng(args.seed)
    random_stacks = rng.integers(0, 256, (100, *stacks[0].shape), dtype=np.uint8)
    print(f"      mean episode return after {cfg.steps} steps: "
          f"{np.mean(returns) if returns else episode_return:.1f}")

    print("[3/3] parity of the device encoder with the trained torch encoder")
    from device.executors import open_executor
    from shaders.encoder_file import EncoderFile

    saved = EncoderFile.load(out)
    for kind in ("numpy", "gl"):
        try:
            executor = open_executor(kind, saved.spec, saved.weights)
        except RuntimeError as exc:
            print(f"      {kind}: unavailable ({exc})")
            continue
        for label, batch in (("rollout", np.stack(stacks)), ("random", random_stacks)):
            theirs = np.stack([executor.encode_stack(s) for s in batch])
            parity = compare(torch_encode(encoder, batch), theirs)
            status = "OK" if parity.ok() else "FAIL"
            print("      " + parity.line(f"{executor.name:>5} vs torch, {label} inputs")
                  + f"  [{status}]")
        executor.close()
    print(f"run saved in {out}")
    return 0
