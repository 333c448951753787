"""`pinfactory demo`: the main job on embedded defaults.

1. trains a small MiniConv policy on pixel CartPole (PPO, briefly);
2. compiles its encoder to GLSL and checks that the device encoder (numpy reference and GLSL on
   this machine's GL driver) computes the trained torch encoder's uint8 map;
3. plays CartPole through the whole split policy on localhost: a policy server process, an
   emulated device (DisplayPort capture, GL encoder, bridge client, USB HID keyboard gadget) and
   an emulated host that only sees HID reports; then the server-only baseline (raw frames);
4. prints return, decision latency p50/p95 and bytes per decision for both.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from trainer.commands.options import non_negative_int, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=positive_int, default=8192, help="training steps")
    p.add_argument("--encoder", default="miniconv-4", choices=("miniconv-4", "miniconv-16"),
                   help="the MiniConv encoder")
    p.add_argument("--decisions", type=positive_int, default=300, help="decisions per mode")
    p.add_argument("--out", help="keep the run here (default: a temporary directory)")
    p.add_argument("--force", action="store_true", help="write over an earlier demo in --out")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed")


def _parity(model, out: Path, seed: int) -> None:
    import numpy as np

    from device.executors import open_executor
    from shaders.encoder_file import EncoderFile
    from trainer.envs import make_pixel_env
    from trainer.parity import compare, torch_encode
    from trainer.training import find_extractor

    encoder = find_extractor(model).encoder
    env = make_pixel_env("cartpole")
    obs, _ = env.reset(seed=seed + 1)
    stacks = []
    for _ in range(200):
        stacks.append(obs)
        action, _ = model.predict(obs[None].transpose(0, 3, 1, 2), deterministic=True)
        obs, _, terminated, truncated, _ = env.step(int(action[0]))
        if terminated or truncated:
            obs, _ = env.reset()
    rng = np.random.default_rng(seed)
    batches = {"rollout": np.stack(stacks),
               "random": rng.integers(0, 256, (100, *stacks[0].shape), dtype=np.uint8)}
    saved = EncoderFile.load(out)
    for kind in ("numpy", "gl"):
        try:
            executor = open_executor(kind, saved.spec, saved.weights)
        except RuntimeError as exc:
            print(f"      {kind}: unavailable ({exc})")
            continue
        for label, batch in batches.items():
            theirs = np.stack([executor.encode_stack(s) for s in batch])
            parity = compare(torch_encode(encoder, batch), theirs)
            status = "OK" if parity.ok() else "FAIL"
            print("      " + parity.line(f"{executor.name:>5} vs torch, {label} inputs")
                  + f"  [{status}]")
        executor.close()


def run(args: argparse.Namespace) -> int:
    from shaders.compiler import compile_encoder
    from shaders.encoder_file import EncoderFile
    from trainer.emulation.loop import policy_server, run_emulated_device, write_keys
    from trainer.training import TrainConfig, check_out_dir, train

    if args.out:
        check_out_dir(args.out, args.force)
    out = Path(args.out or tempfile.mkdtemp(prefix="pinfactory-demo-"))
    cfg = TrainConfig(algo="ppo", task="cartpole", encoder=args.encoder, steps=args.steps,
                      seed=args.seed, out=str(out / "run"), n_envs=4, tensorboard=False)
    print(f"[1/4] training PPO + {cfg.encoder} on pixel CartPole for {cfg.steps} steps")
    model, run_dir = train(cfg)

    print("[2/4] compiling the encoder to GLSL (llvmpipe profile) and checking parity")
    saved = EncoderFile.load(run_dir)
    bundle_dir = compile_encoder(saved.spec, saved.weights, "llvmpipe").write(out / "bundle")
    _parity(model, run_dir, args.seed)

    keys_file, key = write_keys(out)
    results = []
    for step, mode in ((3, "split"), (4, "server-only")):
        print(f"[{step}/4] playing CartPole through the {mode} loop on localhost "
              f"({args.decisions} decisions)")
        with policy_server(run_dir, mode, keys_file) as port:
            results.append(run_emulated_device(port, key, mode, bundle_dir, args.decisions,
                                               seed=args.seed))
    print()
    print(f"{'mode':<12}{'episodes':>9}{'return':>9}{'p50 ms':>9}{'p95 ms':>9}"
          f"{'bytes/decision':>16}{'timeouts':>10}")
    for r in results:
        print(f"{r.mode:<12}{r.episodes:>9}{r.mean_return:>9.1f}{r.latency_ms_p50:>9.2f}"
              f"{r.latency_ms_p95:>9.2f}{r.bytes_per_decision:>16,.0f}{r.timeouts:>10}")
    split, baseline = results
    print(f"split sends {baseline.bytes_per_decision / split.bytes_per_decision:,.0f}x fewer "
          f"bytes per decision; run and bundle kept in {out}")
    print("(loopback has no bandwidth limit, so latency here is compute; bench/split_latency.py "
          "measures shaped links)")
    return 0
