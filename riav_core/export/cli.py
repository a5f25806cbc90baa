"""riav-export-onnx: one checkpoint, one GRU iteration count, one size, one view count -> one ONNX file.

    riav-export-onnx CHECKPOINT -o OUT.onnx --gru-iters 12 --size 320x256 --views 3 [--opset 17] [--overwrite]
                     [--precision int8 [--calibration-sequences 4] [--calibration-folder FOLDER]]

CHECKPOINT is any file riav_core.load_model reads (official releases, project checkpoints) or `default` for the
packaged weights. Inputs of the file: images [1,N,3,H,W] in [0,1], intrinsics [1,N,3,3] pixels, cam_to_world
[1,N,4,4], depth_range [2] metres; outputs depth [1,1,H,W] metres (+ confidence [1,1,H,W] for the full variant).
--precision int8 writes the statically quantised copy (QDQ convolutions, riav_core.export.quantize) calibrated on
keyframes of synthetic training sequences and, with --calibration-folder, of a real recording (frames 0-499).
Exit status: 0 written, 1 checkpoint or export problem, 2 usage error (including an existing OUT without
--overwrite).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from riav_core.cli_alias import add_hidden_alias
from riav_core.model.checkpoint import DEFAULT_WEIGHTS, CheckpointError, load_model
from riav_core.export.onnx_file import DEFAULT_OPSET, GRAPH_PRECISIONS, OPSETS, ExportSpec, export_onnx, file_sha256
from riav_core.export.quantize import CalibrationSet


def parse_size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not sep or not width.isdigit() or not height.isdigit():
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 320x256, got {text[:40]!r}")
    return int(width), int(height)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="riav-export-onnx", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="checkpoint file, or 'default' for the packaged weights")
    parser.add_argument("-o", "--output", required=True, type=Path, help="ONNX file to write")
    iters = parser.add_argument("--gru-iters", type=int, help="GRU iterations per depth pass (unrolled; required)")
    add_hidden_alias(parser, "--iters", iters)
    parser.add_argument("--size", type=parse_size, required=True, help="input WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--views", type=int, required=True, help="views per prediction (reference + sources)")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                        help=f"ONNX opset, {OPSETS.start}..{OPSETS.stop - 1} (default {DEFAULT_OPSET})")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--precision", choices=GRAPH_PRECISIONS, default="fp32",
                        help="fp32 (default) or int8 (statically quantised convolutions, for the CPU)")
    parser.add_argument("--calibration-sequences", type=int, default=CalibrationSet.synthetic_sequences,
                        help="int8: synthetic sequences whose keyframes calibrate the activation ranges "
                             f"(default {CalibrationSet.synthetic_sequences})")
    parser.add_argument("--calibration-folder", default="",
                        help="int8: a recording folder (riav-eval --data layout) adding real keyframes")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.gru_iters is None:
        parser.error("the following arguments are required: --gru-iters")
    try:
        calibration = None
        if args.precision == "int8":
            calibration = CalibrationSet(synthetic_sequences=args.calibration_sequences,
                                         real_folder=args.calibration_folder)
        spec = ExportSpec(args.gru_iters, *args.size, args.views, args.opset, args.precision, calibration)
        spec.validate()
    except ValueError as err:
        print(f"riav-export-onnx: {err}", file=sys.stderr)
        return 2
    if args.output.exists() and not args.overwrite:
        print(f"riav-export-onnx: {args.output} exists (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    source = DEFAULT_WEIGHTS if args.checkpoint == "default" else Path(args.checkpoint)
    try:
        model = load_model(source)
        sha = file_sha256(source)
    except (FileNotFoundError, CheckpointError) as err:
        print(f"riav-export-onnx: {err}", file=sys.stderr)
        return 1
    started = time.monotonic()
    try:
        export_onnx(model, args.output, spec, checkpoint_sha256=sha)
    except Exception as err:  # the exporter or onnx.checker refused the graph: report, do not trace back
        print(f"riav-export-onnx: export failed: {type(err).__name__}: {str(err)[:500]}", file=sys.stderr)
        return 1
    print(f"wrote {args.output} ({model.variant}, T={spec.iters}, {spec.width}x{spec.height}, {spec.views} views, "
          f"opset {spec.opset}, {spec.precision}) in {time.monotonic() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
