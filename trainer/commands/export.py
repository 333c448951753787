"""`pinfactory export MODEL --profile P --out BUNDLE [--report]`: compile a trained encoder.

The run's preprocess (``metadata.preprocess`` of its encoder.json: filter and task crop window)
goes into the bundle, so the device resizes frames as training did; a run without one was
trained on nearest, whole-frame pixels and gets that.
"""

from __future__ import annotations

import argparse

from trainer.commands.options import positive_int, refuse_earlier_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="a training run directory (with encoder.json) or encoder.json")
    p.add_argument("--profile", default="pi-zero-2w",
                   help="pi-zero-2w, jetson-nano or llvmpipe")
    p.add_argument("--out", help="bundle directory to write")
    p.add_argument("--force", action="store_true", help="write over an earlier bundle in --out")
    p.add_argument("--report", action="store_true", help="print the cost model")
    p.add_argument("--input-size", type=positive_int, nargs=2, metavar=("H", "W"),
                   help="compile for another encoder input size (same layers and weights)")
    p.add_argument("--frame-size", type=positive_int, nargs=2, metavar=("H", "W"),
                   help="captured frame size for the report's raw-frame comparison")


def run(args: argparse.Namespace) -> int:
    from shaders.compiler import compile_encoder
    from shaders.cost import frame_cost
    from shaders.encoder_file import EncoderFile
    from shaders.preprocess import Preprocess

    if not args.out and not args.report:
        raise ValueError("--out: give a bundle directory to write (or --report to only print "
                         "the cost model)")
    if args.out:
        refuse_earlier_output(args.out, args.force, "bundle")
    _check_exportable(args.model)
    saved = EncoderFile.load(args.model)
    spec = saved.spec.with_input(*args.input_size) if args.input_size else saved.spec
    try:
        preprocess = Preprocess.from_dict(saved.metadata.get("preprocess"))
    except ValueError as exc:
        raise ValueError(f"{args.model}: {exc}") from None
    bundle = compile_encoder(spec, saved.weights, args.profile, preprocess=preprocess)
    if args.out:
        bundle.write(args.out)
        k, h, w = spec.output_shape
        crop = "" if preprocess.crop is None else f", crop {preprocess.crop.as_list()}"
        print(f"wrote {args.out}: {len(bundle.passes)} passes for {args.profile}, "
              f"{preprocess.filter} preprocess{crop}, features {k}x{h}x{w} uint8, "
              f"content hash {bundle.manifest['content_hash'][:16]}")
    if args.report:
        print(frame_cost(bundle, frame_size=tuple(args.frame_size) if args.frame_size
                         else None).report())
    return 0


def _check_exportable(model: str) -> None:
    """ValueError in one line for a run directory whose encoder no GLSL bundle can hold: a
    NatureCNN run (no encoder.json) or a CALF run."""
    import json
    from pathlib import Path

    from shaders.spec import PRESETS

    d = Path(model)
    if not d.is_dir() or (d / "encoder.json").exists():
        return
    presets = " or ".join(PRESETS)
    if (d / "train.json").is_file():
        try:
            encoder = json.loads((d / "train.json").read_text()).get("encoder")
        except (OSError, ValueError, AttributeError):
            encoder = None
        if encoder and encoder not in PRESETS:
            raise ValueError(f"{model}: encoder {encoder} cannot be exported to GLSL; only the "
                             f"MiniConv presets can ({presets}: `pinfactory train --encoder "
                             f"{next(iter(PRESETS))}`)")
    elif (d / "config.json").is_file():
        raise ValueError(f"{model}: a CALF run (`pinfactory calf train`) has no pixel encoder "
                         f"to export; only `pinfactory train` runs of the MiniConv presets "
                         f"({presets}) export to GLSL")
