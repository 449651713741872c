"""``pvbench export --checkpoint MODEL_DIR --out model.onnx [--int8 --calibrate DATASET]``.

Writes the network as ONNX with everything needed to turn an image into a
pose in its metadata (:mod:`pvbench.pvnet.export`); ``pvbench predict
--runtime onnx --checkpoint model.onnx`` runs it. Needs the ``deploy`` extra.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pvbench.errors import PvbenchError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="checkpoint.pt or its model folder")
    parser.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    parser.add_argument("--int8", action="store_true",
                        help="quantise statically to int8 (onnxruntime), calibrated on --calibrate's images")
    parser.add_argument("--calibrate", type=Path, metavar="DATASET",
                        help="a BOP dataset whose images calibrate --int8 (its test split, else train)")
    parser.add_argument("--calibration-images", type=int, default=32, help="images to calibrate on (32)")
    parser.add_argument("--fixed-size", metavar="HxW",
                        help="export for this input size only (default: any multiple of 8)")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (17)")


def _size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise PvbenchError(f"--fixed-size: expected HxW (e.g. 96x96), got {text!r}") from None
    return h, w


def run(args: argparse.Namespace) -> int:
    from pvbench.pvnet.export import export_onnx

    meta = export_onnx(args.checkpoint, args.out, int8=args.int8, calibrate=args.calibrate,
                       calibration_images=args.calibration_images, fixed_size=_size(args.fixed_size),
                       opset=args.opset)
    size = args.out.stat().st_size / 1e6
    objects = ", ".join(o["name"] for o in meta["meta"]["objects"])
    print(f"{meta['meta']['variant']} ({objects}, {meta['pipeline']}, filter {meta['voting']['filter']}"
          f"{', int8' if meta['int8'] else ''}) -> {args.out} ({size:.1f} MB)")
    return 0
