"""Device encoder benchmark: the GL executor on this machine's driver vs torch CPU vs the numpy
reference, the executor's own overhead, and the cost model's Pi Zero 2 W prediction.

    .venv/bin/python -m bench.device_encoder [--repeats N] [--before] [--sizes 84 400]

With `--before`, each configuration also runs the earlier shader formulation (the byte scale of
the per-sample rounding as a compile-time constant, `rounding="constant-scale"`), labelled
"before", interleaved frame by frame with the current one so both see the same machine load.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from bench.common import RESULTS, median_seconds, table, write_result
from device.gl.egl import EGLContext
from device.gl.executor import GLExecutor
from shaders.compiler import compile_encoder
from shaders.cost import frame_cost
from shaders.profiles import get_profile
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights
from trainer.library.miniconv import MiniConvEncoder
from trainer.library.parity import compare, torch_encode

FORMULATIONS = {"after": "uniform-scale", "before": "constant-scale"}


def hand_loop(ex: GLExecutor):
    """A minimal GL loop drawing the executor's programs: the ceiling the executor is held to."""
    gl = ex.gl
    draws = []
    for p in ex._layer_passes:
        draws.append((p.fbo, p.viewport, p.program, ex._texture_ids(p.inputs)))
    out_fbo = ex.fbos[ex._out_tex]
    h, w, _ = ex._atlas.shape
    buf = np.empty((h, w, 4), np.uint8)
    ex.bind_quad()

    def frame() -> None:
        for fbo, (x, y, vw, vh), program, textures in draws:
            gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, fbo)
            gl.glViewport(x, y, vw, vh)
            gl.glUseProgram(program)
            for unit, tex in enumerate(textures):
                gl.glActiveTexture(gl.GL_TEXTURE0 + unit)
                gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
            gl.glDrawArrays(gl.GL_TRIANGLE_STRIP, 0, 4)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, out_fbo)
        gl.glReadPixels(0, 0, w, h, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, buf)

    return frame


def interleaved_medians(fns: dict[str, Callable[[], object]], repeats: int,
                        warmup: int = 3) -> dict[str, float]:
    """Median wall time of each function, calling them in turn so they share the load."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - t0)
    return {name: statistics.median(s) for name, s in samples.items()}


def per_pass_ms(ex: GLExecutor, repeats: int) -> list[float]:
    """Median GPU time of each layer pass (glFinish after each)."""
    runs = []
    for _ in range(repeats):
        timings: list[float] = []
        ex.run_layers(timings)
        runs.append(timings)
    return [statistics.median(c) * 1e3 for c in zip(*runs, strict=True)]


def bench_config(ctx: EGLContext, preset: str, size: int, repeats: int,
                 labels: list[str]) -> list[dict]:
    rng = np.random.default_rng(0)
    spec = get_preset(preset).with_input(size, size)
    weights = random_weights(spec, rng)
    bundles = {label: compile_encoder(spec, weights, "llvmpipe", FORMULATIONS[label])
               for label in labels}
    stacks = rng.integers(0, 256, (4, size, size, 9), np.uint8)
    frames = [rng.integers(0, 256, (size, size, 4), np.uint8) for _ in range(4)]
    executors = {label: GLExecutor(b, context=ctx) for label, b in bundles.items()}
    ref = NumpyExecutor(spec, weights)
    enc = MiniConvEncoder(spec).eval()
    enc.load_weights(weights)
    x = torch.from_numpy(stacks[0]).permute(2, 0, 1)[None].float() / 255.0

    # Parity on the same stacks: each formulation vs the numpy reference and vs torch.
    want = np.stack([ref.encode_stack(s) for s in stacks])
    with torch.no_grad():
        want_torch = torch_encode(enc, stacks)
    parity = {}
    for label, ex in executors.items():
        got = np.stack([ex.encode_stack(s) for s in stacks])
        parity[label] = (compare(got, want), compare(got, want_torch))

    counters = dict.fromkeys(executors, 0)

    def frame_fn(label: str) -> Callable[[], object]:
        ex = executors[label]

        def push() -> None:
            counters[label] += 1
            ex.push_frame(frames[counters[label] % 4])
        return push

    t_gl = interleaved_medians({label: frame_fn(label) for label in executors}, repeats)
    with torch.no_grad():
        t_torch = median_seconds(lambda: enc.encode_uint8(x), repeats)
    t_numpy = median_seconds(lambda: ref.encode_stack(stacks[0]), max(5, repeats // 4))
    n_passes = len(bundles[labels[0]].passes) - 1
    cost_pi = frame_cost(bundles[labels[0]], get_profile("pi-zero-2w"))
    rows = []
    for label, ex in executors.items():
        ex.upload_stack(stacks[0])
        t_layers = median_seconds(lambda ex=ex: (ex.run_layers(), ex.read_features()), repeats)
        t_hand = median_seconds(hand_loop(ex), repeats)
        pass_ms = per_pass_ms(ex, max(5, repeats // 4))
        texel_samples = [p["viewport"][2] * p["viewport"][3] * p["samples"]
                         for p in bundles[label].passes[1:]]
        # Per texel-sample GPU time, fit over the passes (it includes the pass's MACs).
        slope = float(np.polyfit(texel_samples, pass_ms, 1)[0]) * 1e6
        ex.close()
        # Executor overhead: the same passes with shaders that do nothing on 1x1 viewports.
        null = GLExecutor(bundles[label], context=ctx, null_passes=True)
        t_null = median_seconds(lambda null=null: null.run_layers(), repeats)
        null.close()
        vs_ref, vs_torch = parity[label]
        rows.append({
            "encoder": preset, "input": f"{size}x{size}x9", "shaders": label,
            "rounding": FORMULATIONS[label], "passes": n_passes, "macs": spec.macs,
            "gl_fps": 1 / t_gl[label], "torch_fps": 1 / t_torch, "numpy_fps": 1 / t_numpy,
            "gl_over_torch": t_torch / t_gl[label],
            "gl_over_before": t_gl["before"] / t_gl[label] if "before" in t_gl else None,
            "exact_vs_numpy": vs_ref.exact_fraction, "max_diff_vs_numpy": vs_ref.max_difference,
            "exact_vs_torch": vs_torch.exact_fraction, "max_diff_vs_torch": vs_torch.max_difference,
            "parity_elements": vs_ref.elements,
            "executor_layers_ms": t_layers * 1e3, "hand_loop_layers_ms": t_hand * 1e3,
            "executor_vs_hand_loop": t_hand / t_layers,
            "python_overhead_ms": t_null * 1e3, "fixed_cost_per_pass_ms": t_null * 1e3 / n_passes,
            "achieved_macs_per_s": spec.macs / t_gl[label],
            "pass_ms": pass_ms, "pass_texel_samples": texel_samples,
            "ns_per_texel_sample": slope,
            "pi_zero_2w_texel_samples": cost_pi.texel_samples,
            "pi_zero_2w_sample_ns": cost_pi.sample_seconds * 1e9,
            "pi_zero_2w_predicted_ms": cost_pi.predicted_seconds * 1e3,
            "pi_zero_2w_predicted_fps": 1 / cost_pi.predicted_seconds,
        })
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--sizes", type=int, nargs="+", default=[84, 400])
    p.add_argument("--presets", nargs="+", default=["miniconv-4", "miniconv-16"])
    p.add_argument("--before", action="store_true",
                   help="also run the earlier shader formulation, labelled 'before'")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    labels = ["after", "before"] if args.before else ["after"]
    ctx = EGLContext(gles_major=2)
    rows = [row for size in args.sizes for preset in args.presets
            for row in bench_config(ctx, preset, size, args.repeats, labels)]
    print(f"renderer: {ctx.describe()}")

    def speedup(r: dict) -> str:
        return "-" if r["gl_over_before"] is None else f"{r['gl_over_before']:.2f}"

    print(table(["encoder", "input", "shaders", "passes", "GL fps", "GL / before", "torch fps",
                 "numpy fps", "GL/torch", "exact vs numpy %", "exact vs torch %", "max diff",
                 "ns/texel-sample", "exec/hand loop", "overhead ms", "Pi 0 2W ms"],
                [[r["encoder"], r["input"], r["shaders"], r["passes"], r["gl_fps"], speedup(r),
                  r["torch_fps"], r["numpy_fps"], f"{r['gl_over_torch']:.2f}",
                  f"{r['exact_vs_numpy'] * 100:.3f}", f"{r['exact_vs_torch'] * 100:.3f}",
                  max(r["max_diff_vs_numpy"], r["max_diff_vs_torch"]),
                  f"{r['ns_per_texel_sample']:.2f}", f"{r['executor_vs_hand_loop']:.2f}",
                  f"{r['python_overhead_ms']:.3f}", f"{r['pi_zero_2w_predicted_ms']:.1f}"]
                 for r in rows]))
    _plot(rows)
    ctx.close()
    print(f"wrote {write_result('device_encoder', {'renderer': ctx.describe(), 'rows': rows})}")


def _plot(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        ax.scatter(np.array(r["pass_texel_samples"]) / 1e3, r["pass_ms"],
                   marker="o" if r["shaders"] == "after" else "x",
                   label=f"{r['encoder']} {r['input']} ({r['shaders']})")
    ax.set_xlabel("texel samples per pass (thousands)")
    ax.set_ylabel("GPU time per pass (ms, llvmpipe)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "device_encoder.png", dpi=120)


if __name__ == "__main__":
    main()
