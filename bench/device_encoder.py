"""Device encoder benchmark: the GL executor on this machine's driver vs torch CPU vs the numpy
reference, the executor's own overhead, and the cost model's Pi Zero 2 W prediction.

    .venv/bin/python -m bench.device_encoder [--repeats N]
"""

from __future__ import annotations

import argparse
import statistics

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
from trainer.miniconv import MiniConvEncoder


def hand_loop(ex: GLExecutor):
    """A minimal GL loop drawing the executor's programs: the ceiling the executor is held to."""
    gl = ex.gl
    draws = []
    for p in ex._layer_passes:
        draws.append((p.fbo, p.viewport, p.program, ex._texture_ids(p.inputs)))
    out_fbo = ex.fbos[ex._out_tex]
    h, w, _ = ex._atlas.shape
    buf = np.empty((h, w, 4), np.uint8)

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


def bench_config(ctx: EGLContext, preset: str, size: int, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    spec = get_preset(preset).with_input(size, size)
    weights = random_weights(spec, rng)
    bundle = compile_encoder(spec, weights, "llvmpipe")
    obs = rng.integers(0, 256, (size, size, 9), np.uint8)
    frames = [rng.integers(0, 256, (size, size, 4), np.uint8) for _ in range(4)]
    ex = GLExecutor(bundle, context=ctx)
    ref = NumpyExecutor(spec, weights)
    enc = MiniConvEncoder(spec).eval()
    enc.load_weights(weights)
    x = torch.from_numpy(obs).permute(2, 0, 1)[None].float() / 255.0

    i = [0]

    def gl_frame() -> None:
        i[0] += 1
        ex.push_frame(frames[i[0] % 4])

    t_gl = median_seconds(gl_frame, repeats)
    ex.upload_stack(obs)
    t_exec_layers = median_seconds(lambda: (ex.run_layers(), ex.read_features()), repeats)
    t_hand_layers = median_seconds(hand_loop(ex), repeats)
    with torch.no_grad():
        t_torch = median_seconds(lambda: enc.encode_uint8(x), repeats)
    t_numpy = median_seconds(lambda: ref.encode_stack(obs), max(5, repeats // 4))
    # Per-pass GPU time (glFinish after each pass) against the texel-samples it performs.
    per_pass = []
    for _ in range(max(5, repeats // 4)):
        timings: list[float] = []
        ex.run_layers(timings)
        per_pass.append(timings)
    pass_ms = [statistics.median(c) * 1e3 for c in zip(*per_pass, strict=True)]
    texel_samples = [p["viewport"][2] * p["viewport"][3] * p["samples"]
                     for p in bundle.passes[1:]]
    ex.close()
    # Executor overhead: the same pass structure with shaders that do nothing on 1x1 viewports.
    null = GLExecutor(bundle, context=ctx, null_passes=True)
    t_null = median_seconds(lambda: null.run_layers(), repeats)
    null.close()
    n_passes = len(bundle.passes) - 1
    cost_pi = frame_cost(compile_encoder(spec, weights, "llvmpipe"), get_profile("pi-zero-2w"))
    slope = float(np.polyfit(texel_samples, pass_ms, 1)[0]) * 1e6  # ns per texel-sample
    return {
        "encoder": preset, "input": f"{size}x{size}x9", "passes": n_passes, "macs": spec.macs,
        "gl_fps": 1 / t_gl, "torch_fps": 1 / t_torch, "numpy_fps": 1 / t_numpy,
        "gl_over_torch": t_torch / t_gl,
        "executor_layers_ms": t_exec_layers * 1e3, "hand_loop_layers_ms": t_hand_layers * 1e3,
        "executor_vs_hand_loop": t_hand_layers / t_exec_layers,
        "python_overhead_ms": t_null * 1e3, "fixed_cost_per_pass_ms": t_null * 1e3 / n_passes,
        "achieved_macs_per_s": spec.macs / t_gl,
        "pass_ms": pass_ms, "pass_texel_samples": texel_samples,
        "ns_per_texel_sample": slope,
        "pi_zero_2w_predicted_ms": cost_pi.predicted_seconds * 1e3,
        "pi_zero_2w_predicted_fps": 1 / cost_pi.predicted_seconds,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ctx = EGLContext(gles_major=2)
    rows = [bench_config(ctx, preset, size, args.repeats)
            for size in (84, 400) for preset in ("miniconv-4", "miniconv-16")]
    print(f"renderer: {ctx.describe()}")
    print(table(["encoder", "input", "passes", "GL fps", "torch fps", "numpy fps", "GL/torch",
                 "exec/hand loop", "overhead ms", "ms/pass fixed", "GMAC/s", "Pi 0 2W ms"],
                [[r["encoder"], r["input"], r["passes"], r["gl_fps"], r["torch_fps"],
                  r["numpy_fps"], f"{r['gl_over_torch']:.2f}",
                  f"{r['executor_vs_hand_loop']:.2f}", f"{r['python_overhead_ms']:.3f}",
                  f"{r['fixed_cost_per_pass_ms']:.3f}", f"{r['achieved_macs_per_s'] / 1e9:.2f}",
                  f"{r['pi_zero_2w_predicted_ms']:.1f}"] for r in rows]))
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
                   label=f"{r['encoder']} {r['input']}")
    ax.set_xlabel("texel samples per pass (thousands)")
    ax.set_ylabel("GPU time per pass (ms, llvmpipe)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "device_encoder.png", dpi=120)


if __name__ == "__main__":
    main()
