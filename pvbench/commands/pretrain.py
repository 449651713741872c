"""``pvbench pretrain``: pretrain the shared encoder on pvbench's own renders.

With no ``--data`` it renders the pretraining set first (every bundled object,
occlusion 0 to 0.6, seed 500, 522 images, in the workspace), so one command
reproduces the packaged encoder (``assets/encoders/geometry-w0.5.pt``)::

    pvbench pretrain --out assets/encoders/geometry-w0.5.pt

See :mod:`pvbench.pvnet.pretrain`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pvbench.errors import PvbenchError

DATA_SEED = 500
#: Images of the default pretraining set (each image has its own seed, so any
#: count is a prefix of a larger set): the packaged encoder's.
DATA_COUNT = 522


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, help="rendered training split with depth (default: render one)")
    parser.add_argument("--split", default="train", help="split of --data (train)")
    parser.add_argument("--out", type=Path, help="encoder file to write (default: <workspace>/encoders/geometry-w<width>.pt)")
    parser.add_argument("--width", type=float, default=0.5, help="encoder width (0.5, the cpu profile's)")
    parser.add_argument("--steps", type=int, default=9000, help="optimiser steps (9000)")
    parser.add_argument("--batch-size", type=int, default=16, help="crops per step (16)")
    parser.add_argument("--crop", type=int, default=96, help="crop side in pixels (96)")
    parser.add_argument("--object-fraction", type=float, default=0.6, help="object diameter / crop side (0.6)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (0)")
    parser.add_argument("--count", type=int, default=DATA_COUNT, help=f"images to render without --data ({DATA_COUNT})")
    parser.add_argument("--workers", type=int, default=2, help="render workers (2)")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--amp", default="auto", choices=("auto", "bf16", "none"),
                        help="bf16 autocast: auto uses it where the CPU has native bf16 (auto)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the unfinished run that left OUT.partial (a snapshot every 500 steps)")


PRETRAIN_OBJECTS = "ape,can,cat,driller,duck,eggbox,glue,holepuncher"


def render_command(out: Path, count: int, workers: int) -> list[str]:
    """The ``pvbench render`` arguments of the default pretraining set."""
    return ["render", "--objects", PRETRAIN_OBJECTS, "--occlusion", "0:0.6", "--split", "train",
            "--count", str(count), "--seed", str(DATA_SEED), "--out", str(out), "--workers", str(workers)]


def _render_default(count: int, workers: int) -> Path:
    from pvbench.cli import main
    from pvbench.workspace import dataset_dir

    out = dataset_dir(f"pretrain-{count}")
    rc = main(render_command(out, count, workers))
    if rc:
        raise PvbenchError(f"rendering the pretraining set into {out} failed (exit {rc})")
    return out


def source_label(data_dir: Path) -> str:
    """How the encoder's record names its data: portable, not this machine's absolute path.

    A folder in the workspace is ``$PVBENCH_WORKSPACE/...``, one below the
    current folder is relative to it, any other is given as it was.
    """
    from pvbench.workspace import root

    path = Path(data_dir).expanduser().resolve()
    for base, prefix in ((root(), "$PVBENCH_WORKSPACE"), (Path.cwd().resolve(), "")):
        if path.is_relative_to(base):
            rel = path.relative_to(base).as_posix()
            return f"{prefix}/{rel}" if prefix else rel
    return str(data_dir)


def run(args: argparse.Namespace) -> int:
    from pvbench.pvnet.crops import CropSpec
    from pvbench.pvnet.pretrain import PretextData, PretrainConfig, pretrain
    from pvbench.workspace import root

    if args.steps < 1 or args.batch_size < 1:
        raise PvbenchError("--steps and --batch-size must be positive")
    import torch

    from pvbench.pvnet.device import resolve_amp

    config = PretrainConfig(width=args.width, crop=CropSpec(args.crop, args.object_fraction), steps=args.steps,
                            batch_size=args.batch_size, seed=args.seed,
                            amp=resolve_amp(args.amp, torch.device("cpu")))
    data_dir = args.data if args.data is not None else _render_default(args.count, args.workers)
    out = args.out or root() / "encoders" / f"geometry-w{args.width:g}.pt"
    data = PretextData(data_dir, args.split, config)
    print(f"pretrain: {len(data.items)} object crops from {len(data.images)} images of {data_dir}", flush=True)
    summary = pretrain(data, Path(out), config, threads=args.threads, sources=[source_label(data_dir)], resume=args.resume)
    print(f"pretrain: encoder -> {out} ({summary['train_seconds']:.0f} s; final {summary['final_losses']})")
    return 0
