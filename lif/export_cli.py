"""``lif export``: a trained run folder to ONNX for the edge (needs the [train] extra).

    lif export --weights runs/default --out export/onnx/default [--int8] [--calib-frames N] [--opset 17]
               [--no-check]

Writes ``OUT/encoder.onnx``, one ``OUT/fusion_<variant>.onnx`` per stage-2 checkpoint the
folder holds (full, vpe, bobev), with ``--int8`` their ``*_int8.onnx`` (static QDQ,
calibrated on N UAV frames of the train split), and ``OUT/manifest.json`` (files, sizes,
sha256). Unless ``--no-check``, every FP32 model is run in onnxruntime against torch on one
real keyframe and the export fails beyond 1e-4. The work is :func:`export.onnx_export.export_run`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lif.errors import CliError


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--weights", "--ckpt", dest="weights", type=Path, required=True,
                        help="run folder of lif train (or lif.ship): config.toml, stage1.pt, stage2*.pt; "
                             "--ckpt FILE takes the folder of that checkpoint")
    parser.add_argument("--out", type=Path, required=True, help="folder for the .onnx files and manifest.json")
    parser.add_argument("--int8", action="store_true", help="also write static INT8 (QDQ) models")
    parser.add_argument("--calib-frames", type=int, default=10, metavar="N",
                        help="UAV frames (5 per keyframe) to calibrate INT8 on (default: 10)")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset, >= 17 (default: 17)")
    parser.add_argument("--no-check", dest="check", action="store_false",
                        help="skip the onnxruntime-vs-torch parity check")
    parser.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        raise CliError("lif export needs PyTorch: pip install -e '.[train]'")
    from export.onnx_export import ParityError, export_run
    from sim_link.synth import stream_samples

    try:
        weights = args.weights.parent if args.weights.is_file() else args.weights  # a checkpoint: its run folder
        report = export_run(weights, args.out, opset=args.opset, int8=args.int8,
                            calib_frames=args.calib_frames, check=args.check, stream=stream_samples)
    except (FileNotFoundError, ValueError, ParityError) as exc:
        raise CliError(str(exc)) from exc
    for p in report.parity:
        print(f"parity  {p.summary()}")
    for p in report.int8:
        diffs = ", ".join(f"{k} {v:.1e}" for k, v in p.max_abs.items())
        print(f"int8    {p.model}: max |diff| vs fp32 {diffs}; boxes fp32 {p.n_boxes[0]} / int8 {p.n_boxes[1]}")
    for name, why in report.int8_failed.items():
        print(f"int8    {name}: not quantized, kept fp32 ({why})")
    for f in report.files:
        print(f"{f}  {f.stat().st_size / 1e3:.1f} kB")
    return 0
