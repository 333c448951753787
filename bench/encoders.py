"""Encoder benchmark: forward throughput (torch CPU vs the numpy reference), a small learning
comparison of miniconv-4, miniconv-16 and NatureCNN (like the thesis's Tables 7.2-7.4), and the
training speed of each (forward+backward per sample, PPO steps/s on pixel CartPole) beside the
implementation before training was made cheap.

    .venv/bin/python -m bench.encoders [--throughput-only] [--cartpole-steps N] [--pendulum-steps N]
    .venv/bin/python -m bench.encoders --speed [--ppo-steps N] [--ppo-rounds N]
    .venv/bin/python -m bench.encoders --first-conv-only   # the first conv's forms (seconds)

`--speed` also compares the first conv's two forms (one or two output columns per pass) inside
NatureCNN vs miniconv-4 updates, and prints the form `trainer.library.encoder_tuning` chose on this
machine; `--first-conv-only` runs just that and updates its part of encoders_speed.json.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import statistics
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

from bench.common import RESULTS, median_seconds, table, write_result
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights
from trainer.library.encoder_tuning import FIRST_CONV_FORMS
from trainer.library.extractor import nature_cnn_macs
from trainer.library.miniconv import MiniConvEncoder

LEARNING_ROWS = RESULTS / "encoders_learning.jsonl"
# The last commit whose trainer/miniconv.py is the unfused implementation (RGBA padding copy,
# per-layer padding, detach-based storage) and whose pixel CartPole copies every full frame.
BEFORE_COMMIT = "c7ca9f3afeb06e32918ae44235997dc927ec93b0"


def throughput(repeats: int) -> list[dict]:
    import gymnasium as gym
    from stable_baselines3.common.torch_layers import NatureCNN

    rows = []
    rng = np.random.default_rng(0)
    for size in (84, 400):
        obs = rng.integers(0, 256, (size, size, 9), np.uint8)
        x = torch.from_numpy(obs).permute(2, 0, 1)[None].float() / 255.0
        for preset in ("miniconv-4", "miniconv-16"):
            spec = get_preset(preset).with_input(size, size)
            weights = random_weights(spec, rng)
            enc = MiniConvEncoder(spec).eval()
            enc.load_weights(weights)
            ref = NumpyExecutor(spec, weights)
            with torch.no_grad():
                t_torch = median_seconds(lambda e=enc, v=x: e.encode_uint8(v), repeats)
            t_numpy = median_seconds(lambda r=ref, o=obs: r.encode_stack(o), repeats)
            rows.append({"encoder": preset, "input": f"{size}x{size}x9", "macs": spec.macs,
                         "torch_fps": 1 / t_torch, "numpy_fps": 1 / t_numpy,
                         "numpy_over_torch": t_torch / t_numpy})
        space = gym.spaces.Box(0, 255, (9, size, size), np.uint8)
        cnn = NatureCNN(space, features_dim=512).eval()
        with torch.no_grad():
            t_cnn = median_seconds(lambda c=cnn, v=x: c(v), repeats)
        rows.append({"encoder": "nature-cnn (torch, +linear)", "input": f"{size}x{size}x9",
                     "macs": nature_cnn_macs((9, size, size)), "torch_fps": 1 / t_cnn,
                     "numpy_fps": None, "numpy_over_torch": None})
    return rows


def learning(task: str, algo: str, steps: int, seed: int) -> list[dict]:
    from stable_baselines3.common.callbacks import BaseCallback

    from trainer.library.training import TrainConfig, build_model

    class Returns(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.returns: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.returns.append(float(info["episode"]["r"]))
            return True

    rows = []
    for encoder in ("miniconv-4", "miniconv-16", "nature-cnn"):
        cfg = TrainConfig(algo=algo, task=task, encoder=encoder, steps=steps, seed=seed,
                          out=str(RESULTS / "runs" / f"{task}-{encoder}"), tensorboard=False,
                          progress=False, buffer_size=min(steps, 30_000))
        model = build_model(cfg)
        cb = Returns()
        t0 = time.perf_counter()
        model.learn(steps, callback=cb)
        elapsed = time.perf_counter() - t0
        r = cb.returns or [float("nan")]
        final = float(np.mean(r[-max(1, min(20, len(r) // 5)):]))
        macs = get_preset(encoder).macs if encoder != "nature-cnn" else nature_cnn_macs((9, 84, 84))
        rows.append({"task": task, "algo": algo, "encoder": encoder, "steps": steps,
                     "episodes": len(cb.returns), "best": float(np.max(r)), "final": final,
                     "mean": float(np.mean(r)), "encoder_macs": macs, "seconds": elapsed})
        print(json.dumps(rows[-1]), flush=True)
        with LEARNING_ROWS.open("a") as f:  # each finished run survives an interrupted bench
            f.write(json.dumps(rows[-1]) + "\n")
    return rows


# --- training speed ------------------------------------------------------------------------

@dataclass(frozen=True)
class Variant:
    """One encoder implementation under test: `module` None is the current code."""

    label: str
    encoder: str
    module: ModuleType | None = None
    direct_render: bool = True  # pixel CartPole drawn directly (False: render() then resize)
    channels_last: bool = False  # the extractor's weights channels-last (input stays NCHW)
    first_conv: str = "auto"  # MiniConv's first-conv form (auto: as measured on this machine)

    @property
    def before(self) -> bool:
        return self.module is not None


def load_before() -> ModuleType | None:
    """trainer/miniconv.py as of `BEFORE_COMMIT`, imported as its own module (None where git or
    that commit is not available)."""
    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(["git", "show", f"{BEFORE_COMMIT}:trainer/miniconv.py"], cwd=root,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "miniconv_before.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location("miniconv_before", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def encoder_module(module: ModuleType | None) -> Iterator[None]:
    """Build `MiniConvExtractor`s from `module`'s encoder and head while inside."""
    import trainer.library.extractor as extractor

    if module is None:
        yield
        return
    saved = extractor.MiniConvEncoder, extractor.MiniConvHead
    extractor.MiniConvEncoder, extractor.MiniConvHead = module.MiniConvEncoder, module.MiniConvHead
    try:
        yield
    finally:
        extractor.MiniConvEncoder, extractor.MiniConvHead = saved


def speed_variants(before: ModuleType | None) -> list[Variant]:
    out = []
    for enc in ("miniconv-4", "miniconv-16"):
        if before is not None:
            out.append(Variant(f"{enc} (before)", enc, before, direct_render=False))
        out.append(Variant(enc, enc))
    out.append(Variant("nature-cnn", "nature-cnn"))
    return out


def channels_last_baseline() -> Variant:
    """SB3's NatureCNN with channels-last weights (same NCHW float input): the baseline given
    the memory-layout tuning MiniConv gets, for the update comparison."""
    return Variant("nature-cnn (channels-last)", "nature-cnn", channels_last=True)


def render_variant() -> Variant:
    """The current miniconv-4 on the general render path: the encoder's share of the PPO gain."""
    return Variant("miniconv-4 (render())", "miniconv-4", direct_render=False)


def features_extractor(v: Variant, features_dim: int = 256) -> torch.nn.Module:
    """The features extractor PPO's CnnPolicy builds for `v` (encoder and its linear layer)."""
    import gymnasium as gym

    from trainer.library.extractor import policy_kwargs_for

    space = gym.spaces.Box(0, 255, (9, 84, 84), np.uint8)
    kw = policy_kwargs_for(v.encoder, features_dim, v.first_conv)
    with encoder_module(v.module):
        net = kw["features_extractor_class"](space, **kw["features_extractor_kwargs"])
    return net.to(memory_format=torch.channels_last) if v.channels_last else net


def update_times(variants: list[Variant], batch: int, repeats: int, warmup: int = 3,
                 seed: int = 0, adam: bool = False) -> dict[str, dict[str, float]]:
    """Median forward+backward wall and CPU ms per sample, the variants taken in turn: each
    gets the same (batch, 9, 84, 84) float input in [0, 1] (what SB3's image normalisation
    hands a features extractor), on the same torch thread count, and no optimizer step
    (with `adam`: zeroed gradients and an Adam step each, as a training update)."""
    torch.manual_seed(seed)
    nets = {v.label: features_extractor(v) for v in variants}
    opts = {k: torch.optim.Adam(n.parameters(), lr=1e-4) for k, n in nets.items()} if adam \
        else {}
    x = torch.rand(batch, 9, 84, 84)
    wall: dict[str, list[float]] = {k: [] for k in nets}
    cpu: dict[str, list[float]] = {k: [] for k in nets}
    for r in range(warmup + repeats):
        for label, net in nets.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            if adam:
                opts[label].zero_grad(set_to_none=True)
            net(x).sum().backward()
            if adam:
                opts[label].step()
            t1, c1 = time.perf_counter(), time.thread_time()
            if r >= warmup:
                wall[label].append((t1 - t0) * 1e3 / batch)
                cpu[label].append((c1 - c0) * 1e3 / batch)
    return {k: {"wall_ms_per_sample": statistics.median(wall[k]),
                "cpu_ms_per_sample": statistics.median(cpu[k])} for k in nets}


def env_steps_per_second(steps: int, rounds: int, seed: int = 0) -> dict[str, float]:
    """Pixel CartPole steps/s (random actions) on the direct and the general render path."""
    from trainer.library.pixel_envs import make_pixel_env

    rates: dict[str, list[float]] = {"direct": [], "general": []}
    for r in range(rounds):
        for path in rates:
            env = make_pixel_env("cartpole", direct_render=path == "direct")
            env.reset(seed=seed + r)
            env.action_space.seed(seed + r)
            t0 = time.perf_counter()
            for _ in range(steps):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()
            rates[path].append(steps / (time.perf_counter() - t0))
            env.close()
    return {k: statistics.median(v) for k, v in rates.items()}


def ppo_steps_per_second(variants: list[Variant], steps: int, rounds: int,
                         seed: int = 0) -> dict[str, list[float]]:
    """SB3 PPO environment steps/s on pixel CartPole with the project's PPO settings
    (`trainer.library.training.build_model`)."""
    from stable_baselines3.common.env_util import make_vec_env

    from trainer.library.pixel_envs import make_pixel_env
    from trainer.library.training import TrainConfig, build_model

    out: dict[str, list[float]] = {v.label: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            for v in variants:
                cfg = TrainConfig(algo="ppo", task="cartpole", encoder=v.encoder, steps=steps,
                                  seed=seed, out=tmp, progress=False, tensorboard=False)
                env = make_vec_env(lambda d=v.direct_render: make_pixel_env("cartpole",
                                                                            direct_render=d),
                                   n_envs=cfg.n_envs, seed=seed)
                with encoder_module(v.module):
                    model = build_model(cfg, env)
                t0 = time.perf_counter()
                model.learn(steps)
                out[v.label].append(model.num_timesteps / (time.perf_counter() - t0))
                env.close()
                print(f"  PPO {v.label}: {out[v.label][-1]:.1f} steps/s", flush=True)
    return out


FORM_BATCHES = (64, 256)


def form_variants() -> list[Variant]:
    """NatureCNN and miniconv-4 with each of its first conv's forms forced."""
    return [Variant("nature-cnn", "nature-cnn"),
            *(Variant(f"miniconv-4 ({form})", "miniconv-4", first_conv=form)
              for form in FIRST_CONV_FORMS)]


def chosen_form(batch: int) -> dict:
    """The form `trainer.library.encoder_tuning` picks for miniconv-4 at `batch` on this machine
    (from its cache, else measured now), with its own first-conv timings."""
    net = features_extractor(Variant("miniconv-4", "miniconv-4"))
    net(torch.rand(batch, 9, 84, 84)).sum().backward()
    first = net.encoder.layers[0]
    if first.choice is None:  # a width two columns cannot split: one form only
        return {"choice": "one", "source": "only form", "first_conv_ms": {}}
    return {"choice": first.choice.name, "source": first.choice.source,
            "timed_batch": first.choice.key["shape"]["batch"],
            "first_conv_ms": {k: v * 1e3 for k, v in first.choice.seconds.items()}}


def first_conv_forms(args: argparse.Namespace) -> dict:
    """The first conv's forms side by side: the choice made on this machine, and fwd+bwd+Adam
    ms per sample of NatureCNN and miniconv-4 in each form (medians), batches 64 and 256."""
    from trainer.library.encoder_tuning import cache_dir, machine_key

    out: dict = {"key": machine_key(), "cache": str(cache_dir()), "chosen": {}, "update": {},
                 "ratios": {}}
    variants = form_variants()
    for batch in FORM_BATCHES:
        b = str(batch)
        out["chosen"][b] = chosen_form(batch)
        repeats = args.form_repeats if batch < 256 else max(3, args.form_repeats * 2 // 3)
        out["update"][b] = update_times(variants, batch, repeats, warmup=2, adam=True)
        rows = out["update"][b]
        one, two = (rows[f"miniconv-4 ({f})"]["wall_ms_per_sample"] for f in FIRST_CONV_FORMS)
        out["ratios"][f"one_over_two_b{b}"] = one / two
        out["ratios"][f"nature_over_fastest_miniconv4_b{b}"] = (
            rows["nature-cnn"]["wall_ms_per_sample"] / min(one, two))
    _print_forms(out)
    return out


def _print_forms(out: dict) -> None:
    key = out["key"]
    print(f"first conv forms on {key['cpu']} ({key['capability']}, torch {key['torch']}, "
          f"{key['threads']} thread(s)); cache {out['cache']}")
    rows = []
    for b, chosen in out["chosen"].items():
        up = out["update"][b]
        tuner = " / ".join(f"{v:.2f}" for v in chosen["first_conv_ms"].values()) or "-"
        rows.append([b, f"{chosen['choice']} ({chosen['source']})", tuner,
                     f"{up['nature-cnn']['wall_ms_per_sample']:.3f}",
                     f"{up['miniconv-4 (one)']['wall_ms_per_sample']:.3f}",
                     f"{up['miniconv-4 (two)']['wall_ms_per_sample']:.3f}",
                     f"{out['ratios'][f'one_over_two_b{b}']:.2f}"])
    print(table(["batch", "chosen", "tuner first conv ms (one / two)",
                 "nature-cnn ms/sample", "miniconv-4 one", "miniconv-4 two", "one / two"],
                rows))


def speed(args: argparse.Namespace) -> dict:
    before = load_before()
    if before is None:
        print(f"git show {BEFORE_COMMIT[:7]} failed: no 'before' rows")
    variants = speed_variants(before)
    result: dict = {"torch_threads": args.threads, "before_commit": BEFORE_COMMIT,
                    "update": {}, "ppo": {}}
    update_variants = [*variants, channels_last_baseline()]
    for batch, repeats in ((64, args.repeats), (256, max(5, args.repeats // 3))):
        result["update"][str(batch)] = update_times(update_variants, batch, repeats)
    result["env_steps_per_second"] = env_steps_per_second(args.env_steps, args.ppo_rounds)
    ppo_variants = [*variants, render_variant()]
    runs = ppo_steps_per_second(ppo_variants, args.ppo_steps, args.ppo_rounds, args.seed)
    result["ppo"] = {k: {"steps_per_second": statistics.median(r), "runs": r}
                     for k, r in runs.items()}
    result["ppo_settings"] = {"task": "cartpole", "steps": args.ppo_steps,
                              "rounds": args.ppo_rounds, "seed": args.seed}
    result["ratios"] = _speed_ratios(result, before is not None)
    _print_speed(result, variants)
    _plot_speed(result, variants)
    result["first_conv"] = first_conv_forms(args)
    return result


def _speed_ratios(result: dict, with_before: bool) -> dict[str, float]:
    r: dict[str, float] = {}
    for batch, rows in result["update"].items():
        for clock in ("wall", "cpu"):
            key = f"{clock}_ms_per_sample"
            r[f"nature_over_miniconv4_update_b{batch}_{clock}"] = (
                rows["nature-cnn"][key] / rows["miniconv-4"][key])
            r[f"nature_channels_last_over_miniconv4_update_b{batch}_{clock}"] = (
                rows[channels_last_baseline().label][key] / rows["miniconv-4"][key])
            if with_before:
                r[f"before_over_now_miniconv4_update_b{batch}_{clock}"] = (
                    rows["miniconv-4 (before)"][key] / rows["miniconv-4"][key])
    if with_before:
        ppo = result["ppo"]
        for enc in ("miniconv-4", "miniconv-16"):
            r[f"ppo_now_over_before_{enc}"] = (ppo[enc]["steps_per_second"]
                                               / ppo[f"{enc} (before)"]["steps_per_second"])
        r["ppo_encoder_only_over_before_miniconv-4"] = (
            ppo["miniconv-4 (render())"]["steps_per_second"]
            / ppo["miniconv-4 (before)"]["steps_per_second"])
    env = result["env_steps_per_second"]
    r["env_direct_over_general"] = env["direct"] / env["general"]
    return r


def _print_speed(result: dict, variants: list[Variant]) -> None:
    up, ppo = result["update"], result["ppo"]
    print(table(["encoder", "fwd+bwd ms/sample b64 (wall / CPU)",
                 "fwd+bwd ms/sample b256 (wall / CPU)", "PPO steps/s"],
                [[v.label,
                  f"{up['64'][v.label]['wall_ms_per_sample']:.3f} / "
                  f"{up['64'][v.label]['cpu_ms_per_sample']:.3f}",
                  f"{up['256'][v.label]['wall_ms_per_sample']:.3f} / "
                  f"{up['256'][v.label]['cpu_ms_per_sample']:.3f}",
                  ppo[v.label]["steps_per_second"] if v.label in ppo else "-"]
                 for v in [*variants, channels_last_baseline()]]))
    render = render_variant().label
    print(f"PPO with the current miniconv-4 on render(): {ppo[render]['steps_per_second']:.1f} "
          "steps/s")
    env = result["env_steps_per_second"]
    print(f"pixel CartPole alone: {env['direct']:.0f} steps/s direct, "
          f"{env['general']:.0f} general")
    for k, v in result["ratios"].items():
        print(f"{k}: {v:.2f}")


def _plot_speed(result: dict, variants: list[Variant]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [v.label for v in variants]
    colours = ["tab:gray" if v.before else "tab:blue" for v in variants]
    update_labels = [*labels, channels_last_baseline().label]
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    for ax, batch in zip(axes[:2], ("64", "256"), strict=True):
        ax.bar(update_labels,
               [result["update"][batch][k]["wall_ms_per_sample"] for k in update_labels],
               color=[*colours, "tab:olive"])
        ax.set_title(f"forward+backward, batch {batch}, 1 thread")
        ax.set_ylabel("ms per sample (median)")
    ppo_labels = [*labels, render_variant().label]
    axes[2].bar(ppo_labels, [result["ppo"][k]["steps_per_second"] for k in ppo_labels],
                color=[*colours, "tab:cyan"])
    axes[2].set_title(f"PPO on pixel CartPole ({result['ppo_settings']['steps']} steps)")
    axes[2].set_ylabel("environment steps/s")
    for ax in axes:
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(RESULTS / "encoders_speed.png", dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--throughput-only", action="store_true")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--cartpole-steps", type=int, default=40_000)
    p.add_argument("--pendulum-steps", type=int, default=8_000)
    p.add_argument("--pendulum-algo", default="sac")
    p.add_argument("--tasks", nargs="+", default=["cartpole", "pendulum"],
                   choices=["cartpole", "pendulum"], help="learning tasks to run")
    p.add_argument("--report", action="store_true",
                   help="no training: tabulate the runs recorded in encoders_learning.jsonl")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--speed", action="store_true",
                   help="only the training-speed comparison (encoders_speed.json)")
    p.add_argument("--ppo-steps", type=int, default=2048)
    p.add_argument("--ppo-rounds", type=int, default=2)
    p.add_argument("--env-steps", type=int, default=500)
    p.add_argument("--first-conv-only", action="store_true",
                   help="only the first conv's forms (the \"first_conv\" part of "
                        "encoders_speed.json; the rest of that file is kept)")
    p.add_argument("--form-repeats", type=int, default=7,
                   help="timed updates per variant for the first-conv forms at batch 64 "
                        "(2/3 of it at 256)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.speed:
        print(f"wrote {write_result('encoders_speed', speed(args))}")
        return
    if args.first_conv_only:
        path = RESULTS / "encoders_speed.json"
        # the rest of the file (and its "machine") as it was; this part names its own machine
        earlier = json.loads(path.read_text()) if path.exists() else {}
        forms = first_conv_forms(args)
        print(f"wrote {write_result('encoders_speed', {**earlier, 'first_conv': forms})}")
        return

    thr = throughput(args.repeats)
    print(table(["encoder", "input", "MACs", "torch fps", "numpy fps", "numpy/torch"],
                [[r["encoder"], r["input"], f"{r['macs']:,}", r["torch_fps"],
                  r["numpy_fps"] if r["numpy_fps"] else "-",
                  f"{r['numpy_over_torch']:.2f}" if r["numpy_over_torch"] else "-"]
                 for r in thr]))
    result: dict = {"throughput": thr, "torch_threads": args.threads}
    if not args.throughput_only:
        if not args.report:
            if "cartpole" in args.tasks:
                learning("cartpole", "ppo", args.cartpole_steps, args.seed)
            if "pendulum" in args.tasks:
                learning("pendulum", args.pendulum_algo, args.pendulum_steps, args.seed)
        # The latest run of each (task, encoder) recorded so far.
        latest = {}
        for line in LEARNING_ROWS.read_text().splitlines():
            row = json.loads(line)
            latest[(row["task"], row["encoder"])] = row
        learn = list(latest.values())
        result["learning"] = learn
        print(table(["task", "algo", "encoder", "steps", "episodes", "best", "final", "mean",
                     "encoder MACs", "minutes"],
                    [[r["task"], r["algo"], r["encoder"], r["steps"], r["episodes"], r["best"],
                      r["final"], r["mean"], f"{r['encoder_macs']:,}", r["seconds"] / 60]
                     for r in learn]))
        _plot(learn)
    print(f"wrote {write_result('encoders', result)}")


def _plot(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.5))
    for ax, task in zip(np.atleast_1d(axes), tasks, strict=True):
        sub = [r for r in rows if r["task"] == task]
        xs = np.arange(len(sub))
        for offset, key in ((-0.25, "best"), (0.0, "final"), (0.25, "mean")):
            ax.bar(xs + offset, [r[key] for r in sub], width=0.25, label=key)
        ax.set_xticks(xs, [r["encoder"] for r in sub])
        ax.set_title(f"pixel {task} ({sub[0]['algo'].upper()}, {sub[0]['steps']} steps)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "encoders.png", dpi=120)


if __name__ == "__main__":
    main()
