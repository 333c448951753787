"""`pinfactory demo`: the main job on embedded defaults.

1. distils a MiniConv policy for pixel CartPole from a privileged teacher, a linear controller
   on the true state that balances even with noisy observations, by DAgger into the split
   policy on the pixel frames the device sees, its features also regressing the state;
2. compiles its encoder to GLSL and checks that the device encoder (numpy reference and GLSL on
   this machine's GL driver) computes the trained torch encoder's uint8 map;
3. plays CartPole through the whole split policy on localhost: a policy server process, an
   emulated device (DisplayPort capture, GL encoder, bridge client, USB HID keyboard gadget) and
   an emulated host that only sees HID reports; then the server-only baseline (raw frames);
4. prints return, decision latency p50/p95 and bytes per decision for both, what the returns
   mean (CartPole's maximum is 500; random play scores ~25.6 over 10 seeded episodes, the
   figure `pinfactory train` prints) and a one-line verdict.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from trainer.commands.options import non_negative_int, positive_int

if TYPE_CHECKING:
    from trainer.hosts.emulation.loop import LoopResult

DEMO_STEPS = 45_000
DEMO_ROUNDS = 15
# a policy "plays" CartPole when it averages this much of the maximum 500
PLAYS = 475.0
# the loops' episodes start from seeds far from those the distillation trained on
LOOP_SEED = 2_000_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=positive_int, default=DEMO_STEPS,
                   help="pixel frames labelled by the teacher over all DAgger rounds")
    p.add_argument("--rounds", type=positive_int, default=DEMO_ROUNDS, help="DAgger rounds")
    p.add_argument("--encoder", default="miniconv-4", choices=("miniconv-4", "miniconv-16"),
                   help="the MiniConv encoder")
    p.add_argument("--decisions", type=positive_int, default=1100,
                   help="decisions per mode (an episode that balances lasts 500)")
    p.add_argument("--out", help="keep the run here (default: a temporary directory)")
    p.add_argument("--force", action="store_true", help="write over an earlier demo in --out")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    p.add_argument("--via-nexus", action="store_true",
                   help="run both loops through a NEXUS hub (nats-server, started and stopped "
                        "by the demo) instead of direct TCP; docs/nexus.md")


def _parity(model, out: Path, seed: int, preprocess) -> None:
    import numpy as np

    from device.executors import open_executor
    from shaders.encoder_file import EncoderFile
    from trainer.library.parity import compare, torch_encode
    from trainer.library.pixel_envs import make_pixel_env
    from trainer.library.training import find_extractor

    encoder = find_extractor(model).encoder
    env = make_pixel_env("cartpole", preprocess=preprocess)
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
    from trainer.hosts.emulation.loop import policy_server, run_emulated_device, write_keys
    from trainer.lab.distillation.state_distill import DistillConfig, distill, summary_line
    from trainer.library.training import TrainConfig, check_out_dir

    if args.out:
        check_out_dir(args.out, args.force)
    out = Path(args.out or tempfile.mkdtemp(prefix="pinfactory-demo-"))
    cfg = TrainConfig(algo="ppo", task="cartpole", encoder=args.encoder, steps=args.steps,
                      seed=args.seed, out=str(out / "run"), n_envs=4, tensorboard=False)
    # the area filter on CartPole's crop window keeps the 1.4 px pole's position as grey levels
    dcfg = DistillConfig(rounds=args.rounds, filter="area", crop=True, eval_episodes=3)
    pre = dcfg.preprocess(cfg.task)
    print(f"[1/4] distilling PPO + {cfg.encoder} for pixel CartPole: a linear teacher on the "
          f"true state, then {dcfg.rounds} DAgger rounds over {cfg.steps} frames")
    result = distill(cfg, dcfg)
    model, run_dir = result.student, result.out
    print("      " + summary_line(result, cfg, dcfg))

    print(f"[2/4] compiling the encoder to GLSL (llvmpipe profile, {pre.filter} preprocess on "
          "the task's crop window) and checking parity")
    saved = EncoderFile.load(run_dir)
    bundle_dir = compile_encoder(saved.spec, saved.weights, "llvmpipe",
                                 preprocess=pre).write(out / "bundle")
    _parity(model, run_dir, args.seed, pre)

    keys_file, key = write_keys(out)
    results = []
    with contextlib.ExitStack() as stack:
        hub = _start_hub(out / "nexus", stack) if args.via_nexus else None
        for step, mode in ((3, "split"), (4, "server-only")):
            print(f"[{step}/4] playing CartPole through the {mode} loop on localhost "
                  f"({args.decisions} decisions{', through the NEXUS hub' if hub else ''})")
            if hub is not None:
                results.append(_play_via_hub(hub, run_dir, mode, bundle_dir, args))
                continue
            with policy_server(run_dir, mode, keys_file) as port:
                results.append(run_emulated_device(port, key, mode, bundle_dir,
                                                   args.decisions, seed=LOOP_SEED + args.seed))
    print()
    print(f"{'mode':<12}{'episodes':>9}{'return':>9}{'p50 ms':>9}{'p95 ms':>9}"
          f"{'bytes/decision':>16}{'timeouts':>10}")
    for r in results:
        print(f"{r.mode:<12}{r.episodes:>9}{r.mean_return:>9.1f}{r.latency_ms_p50:>9.2f}"
              f"{r.latency_ms_p95:>9.2f}{r.bytes_per_decision:>16,.0f}{r.timeouts:>10}")
    split, baseline = results
    from trainer.library.training import return_scale

    print("CartPole's return is the number of steps the pole stays up: 500 is the maximum (the "
          f"time limit); {return_scale('cartpole')}.")
    print(_verdict(results))
    print(f"split sends {baseline.bytes_per_decision / split.bytes_per_decision:,.0f}x fewer "
          f"bytes per decision; run and bundle kept in {out}")
    print("(loopback has no bandwidth limit, so latency here is compute; bench/split_latency.py "
          "measures shaped links)")
    return 0


def _start_hub(directory: Path, stack: contextlib.ExitStack):
    """A one-node hub on a free loopback port with the demo's device and server users."""
    from trainer.hosts.emulation.loop import DEVICE_ID
    from trainer.services.nexus.hub import Hub, HubConfig

    hub = Hub(HubConfig(dir=str(directory), port=0, cluster_port=0, monitor_port=0))
    hub.add_device(DEVICE_ID, force=True)
    hub.add_server("demo-server", "default", force=True)
    stack.enter_context(hub)
    print(f"      NEXUS hub at {hub.url} (state in {directory})")
    return hub


def _play_via_hub(hub, run_dir: Path, mode: str, bundle_dir: Path,
                  args: argparse.Namespace) -> LoopResult:
    """One loop with the policy server and the device both on the hub."""
    import functools

    from bridge.nats_transport import NexusEndpoint, connect_nats
    from trainer.hosts.emulation.loop import DEVICE_ID, run_emulated_device, start_policy_server

    extra = ["--nexus", hub.url, "--nexus-seed", str(hub.seed_path("demo-server"))]
    device = NexusEndpoint(tuple(hub.urls), "default", str(hub.seed_path(DEVICE_ID)))
    with start_policy_server(run_dir, mode, extra=extra):
        return run_emulated_device(0, b"", mode, bundle_dir, args.decisions,
                                   seed=LOOP_SEED + args.seed,
                                   connect=functools.partial(connect_nats, device,
                                                             device_id=DEVICE_ID))


def _verdict(results: list[LoopResult]) -> str:
    """One line: does the policy play (>= PLAYS on average) in every mode?"""
    parts = ", ".join(f"{r.mode} {r.mean_return:.1f} over {r.episodes} episodes"
                      for r in results)
    if all(r.episodes and r.mean_return >= PLAYS for r in results):
        return f"verdict: it plays — {parts}, each >= {PLAYS:g} of 500"
    return f"verdict: it does not play yet — {parts}; the target is >= {PLAYS:g} of 500"
