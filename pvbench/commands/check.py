"""``pvbench check DIR``: check a dataset's files and labels; non-zero exit on errors."""

from __future__ import annotations

import argparse
from pathlib import Path

from pvbench.errors import PvbenchError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", type=Path, metavar="DIR", help="dataset folder (BOP layout)")
    parser.add_argument("--split", help="split to check (default: every split)")
    parser.add_argument("--min-iou", type=float, default=0.9, help="minimum IoU of mask vs reprojected model (0.9)")
    parser.add_argument("--max-images", type=int, help="check this many evenly spaced images per split")
    parser.add_argument("--max-lines", type=int, default=20, help="findings to print per split (20)")


def run(args: argparse.Namespace) -> int:
    from pvbench.dataset.check import CheckConfig, check_dataset
    from pvbench.dataset.reader import list_splits

    if args.max_images is not None and args.max_images < 1:
        raise PvbenchError(f"--max-images must be >= 1, got {args.max_images}")
    if not 0 < args.min_iou <= 1:
        raise PvbenchError(f"--min-iou must be in (0, 1], got {args.min_iou}")
    splits = [args.split] if args.split else list_splits(args.dataset)
    if not splits:
        raise PvbenchError(f"{args.dataset}: no split folder with scenes (<split>/<scene>/scene_gt.json) found")
    cfg = CheckConfig(min_iou=args.min_iou, max_images=args.max_images)
    ok = True
    for split in splits:
        report = check_dataset(args.dataset, split, cfg)
        print(report.summary(args.max_lines))
        ok &= report.ok
    return 0 if ok else 1
