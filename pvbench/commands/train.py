"""``pvbench train``: train a PVNet variant on a dataset.

    pvbench train --variant cos-pvnet --objects duck --profile cpu   # data: workspace/datasets/duck-...
    pvbench train --variant pvnet-vc --objects duck --strategy vc-head \\
        --init-from workspace/models/pvnet-duck-cpu/checkpoint.pt
    pvbench train --list                      # variants and profiles

Writes ``checkpoint.pt``, ``train_log.jsonl`` and ``model.json`` to ``--out``
(default ``$PVBENCH_WORKSPACE/models/<variant>-<objects>-<profile>``). The
profiles, strategies and every default are described in
:mod:`pvbench.pvnet.train`. Nothing heavy is imported until :func:`run`.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from pvbench.commands import parse_range
from pvbench.errors import PvbenchError


def _crop(text: str) -> tuple[int, int]:
    """``"96x128"`` (height x width) or ``"96"`` -> ``(96, 128)`` / ``(96, 96)``."""
    parts = text.lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 96x96, got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected HxW with positive sizes, got {text!r}")
    return values[0], values[1]


def _crop_jitter(text: str | None) -> tuple[float, float] | None:
    """``--crop-jitter``: a positive ``LOW:HIGH`` scale range (or one fixed scale)."""
    if text is None:
        return None
    lo, hi = parse_range(text, "crop-jitter")
    if not lo > 0:
        raise PvbenchError(f"--crop-jitter '{text}': the scale factors must be positive")
    return lo, hi


def add_arguments(parser: argparse.ArgumentParser) -> None:
    ws = "$PVBENCH_WORKSPACE (default ./workspace)"
    parser.add_argument("--variant", default="pvnet", help="network variant: pvnet, pvnet-vc, cos-pvnet (default pvnet)")
    parser.add_argument("--objects", default="duck",
                        help="object name(s); one per model by default, several (duck,cat) share one model")
    parser.add_argument("--profile", default="cpu", help="tiny (CI), cpu (a real CPU run) or paper (GPU); default cpu")
    parser.add_argument("--data", type=Path, action="append",
                        help=f"dataset folder (BOP layout); repeat to pool several (the object scene and the "
                             f"robot scenes, say); default: the one dataset under {ws}/datasets/ "
                             "(as pvbench render writes them) whose name has the objects")
    parser.add_argument("--split", help="dataset split (default: train, or the only split)")
    parser.add_argument("--out", type=Path, help=f"model folder (default {ws}/models/<variant>-<objects>-<profile>)")
    parser.add_argument("--resume", action="store_true", help="continue the checkpoint in --out (same settings)")
    parser.add_argument("--overwrite", action="store_true", help="start again even if --out holds a checkpoint")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    parser.add_argument("--deterministic", action="store_true",
                        help="deterministic algorithms: bit-identical weights for the same seed on a CPU")
    parser.add_argument("--seed", type=int, default=0, help="seed of weights, data order and augmentation (0)")
    g = parser.add_argument_group("profile overrides")
    g.add_argument("--epochs", type=int, help="train for this many epochs (replaces the profile's length)")
    g.add_argument("--steps", type=int, help="train for this many optimiser steps (replaces the profile's length)")
    g.add_argument("--batch-size", type=int)
    g.add_argument("--lr", type=float, help="initial Adam learning rate")
    g.add_argument("--width", type=float, help="channel multiplier (1.0 = ResNet-18)")
    g.add_argument("--input-scale", type=float, help="image scale (0.25: 640x480 -> 160x120)")
    g.add_argument("--crop", type=_crop, help="training crop HxW at the input scale, multiples of 8")
    g.add_argument("--object-crop", type=int, metavar="SIDE",
                   help="train on object-centric SIDExSIDE crops and predict in two stages (0: off)")
    g.add_argument("--object-fraction", type=float, help="object diameter / crop side of --object-crop (0.6)")
    g.add_argument("--crop-jitter", metavar="LOW:HIGH",
                   help="object-centric crops: the training scale jitter, a factor uniform in LOW:HIGH (0.7:1.4)")
    g.add_argument("--background-crops", type=float, metavar="P",
                   help="object-centric crops: the share centred at a random point of the image instead of on the "
                        "object, negatives for the whole-image pass (0: off, every profile's default)")
    g.add_argument("--colour-aug", type=float, metavar="P",
                   help="the share of samples given a strong colour jitter: saturation x0.5-1.5, each channel "
                        "x0.6-1.4 and +-25 levels (GDRNPP's ranges; 0: off, every profile's default)")
    g.add_argument("--vector-beta", type=float, help="smooth-L1 transition of the vector loss (1: PVNet's)")
    g.add_argument("--proxy-weight", type=float, metavar="W",
                   help="add the proxy voting loss (keypoint-to-ray distance, px) with this weight (0: off)")
    g.add_argument("--amodal", action=argparse.BooleanOptionalAction, default=None,
                   help="also predict each object's amodal mask (hidden parts included), which the rotation search "
                        "then compares its candidates with (off in every profile)")
    g.add_argument("--amodal-branch", action=argparse.BooleanOptionalAction, default=None,
                   help="predict the amodal mask (--amodal, implied) by a branch of its own on the decoder's "
                        "stride-4 features, which its loss does not train: the rest of the network learns as "
                        "without it (off in every profile)")
    g.add_argument("--ema", type=float, metavar="DECAY", help="use an exponential moving average of the weights (0: off)")
    g.add_argument("--lr-schedule", choices=("step", "cosine", "constant"))
    g.add_argument("--amp", choices=("none", "bf16", "auto"),
                   help="bf16 autocast; none: fp32; auto: bf16 where the device computes it natively")
    g.add_argument("--workers", type=int, help="data-loading processes (0: in the training process)")
    g.add_argument("--checkpoint-every", type=int, help="save every N steps (0: per epoch / at the end)")
    g.add_argument("--no-augment", action="store_true", help="no augmentation (centred crops)")
    g.add_argument("--num-keypoints", type=int, default=9, help="keypoints incl. the centre (9)")
    s = parser.add_argument_group("initialisation")
    s.add_argument("--strategy", default="full", choices=("full", "vc-head", "frozen-encoder", "amodal-branch"),
                   help="full: train every layer; vc-head: the spherical-robot paper's PVNet-VC training "
                        "(freeze all but the last layer, Adam 5e-3), needs --init-from; frozen-encoder: keep "
                        "the (pretrained) encoder fixed and train the rest, each step about 1.8x cheaper; "
                        "amodal-branch: train the amodal branch alone on a trained network (--init-from, "
                        "--amodal-branch), every other weight kept as it is")
    s.add_argument("--init-from", type=Path, help="start from this checkpoint's weights (e.g. a trained pvnet)")
    s.add_argument("--encoder", metavar="NAME|FILE",
                   help="start the encoder from this pretrained encoder: 'geometry' (packaged, `pvbench pretrain`), "
                        "a file, or 'none' (the profile's choice by default)")
    s.add_argument("--backbone-weights", type=Path,
                   help="a local torchvision-layout ResNet-18 state dict for the encoder (width 1.0); "
                        "without it the encoder starts from scratch")
    parser.add_argument("--ddp", type=int, metavar="N",
                        help="data-parallel training in N local processes (torchrun; gloo on CPUs, nccl on GPUs): "
                             "the profile's batch split over them, the weights those of one process")
    parser.add_argument("--no-progress", action="store_true", help="no progress output")
    parser.add_argument("--list", action="store_true", help="list the variants and profiles and exit")


def _print_list() -> None:
    from pvbench.pvnet.registry import get_variant, list_variants
    from pvbench.pvnet.train import PROFILES

    print("variants:")
    for name in list_variants():
        print(f"  {name:10s} {get_variant(name).description}")
    print("profiles:")
    for p in PROFILES.values():
        length = f"{p.steps} steps" if p.steps else f"{p.epochs} epochs"
        print(f"  {p.name:6s} scale {p.input_scale}, crop {p.crop[0]}x{p.crop[1]}, width {p.width}, "
              f"batch {p.batch_size}, {length}, lr {p.lr:g} ({p.lr_schedule}): {p.description}")


def default_data(workspace: Path | None, objects: tuple[str, ...]) -> Path:
    """The dataset to train on when ``--data`` is not given.

    ``pvbench render`` writes ``<workspace>/datasets/<obj1>-<obj2>-occ<x>``: the
    only folder there, or the only one whose name has every object. ``workspace``
    None: :func:`pvbench.workspace.root`.
    """
    from pvbench.workspace import datasets_dir

    root = datasets_dir(workspace)
    found = sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if not found:
        raise PvbenchError(f"no --data given and {root} holds no dataset; run pvbench render or pass --data DIR")
    if len(found) == 1:
        return found[0]
    match = [p for p in found if all(o in p.name.split("-") for o in objects)]
    if len(match) == 1:
        return match[0]
    names = ", ".join(p.name for p in (match or found))
    raise PvbenchError(f"no --data given and {root} holds several datasets for {','.join(objects)} ({names}); "
                       "choose one with --data")


def _launch_ddp(args: argparse.Namespace) -> int:
    """Run this command again in ``--ddp`` processes under PyTorch's launcher (``torchrun --standalone``)."""
    import subprocess

    if args.ddp < 1:
        raise PvbenchError(f"--ddp must be a positive number of processes, got {args.ddp}")
    if int(os.environ.get("WORLD_SIZE", "1") or 1) > 1:
        raise PvbenchError("--ddp inside a torchrun process group: launch `pvbench train` under torchrun without --ddp, "
                           "or --ddp without torchrun")
    argv = list(getattr(args, "_argv", None) or sys.argv[1:])
    rest, skip = [], False
    for a in argv:  # drop --ddp N / --ddp=N
        if skip:
            skip = False
            continue
        if a == "--ddp":
            skip = True
            continue
        if a.startswith("--ddp="):
            continue
        rest.append(a)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={args.ddp}",
           "-m", "pvbench.cli", *rest]
    env = dict(os.environ)
    if "OMP_NUM_THREADS" not in env:  # the cores shared out between the processes
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // args.ddp))
    return subprocess.run(cmd, env=env).returncode


def run(args: argparse.Namespace) -> int:
    if args.list:
        _print_list()
        return 0
    if args.ddp is not None:
        return _launch_ddp(args)
    from pvbench.pvnet.train import TrainOptions, train

    objects = tuple(o.strip() for o in args.objects.split(",") if o.strip())
    if not objects:
        raise PvbenchError("--objects: give at least one object name, e.g. --objects duck")
    if args.amodal_branch and args.amodal is False:
        raise PvbenchError("--amodal-branch predicts the amodal mask: it excludes --no-amodal")
    overrides = {
        "epochs": args.epochs, "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
        "width": args.width, "input_scale": args.input_scale, "crop": args.crop,
        "lr_schedule": args.lr_schedule, "amp": args.amp,
        "object_crop": args.object_crop, "object_fraction": args.object_fraction, "ema_decay": args.ema, "vector_beta": args.vector_beta,
        "proxy_weight": args.proxy_weight, "amodal": True if args.amodal_branch else args.amodal,
        "amodal_branch": args.amodal_branch, "crop_scale_range": _crop_jitter(args.crop_jitter),
        "background_crops": args.background_crops, "colour_prob": args.colour_aug,
        "encoder": None if args.encoder is None else ("" if args.encoder == "none" else args.encoder),
    }
    if args.object_crop and args.crop is None:
        overrides["crop"] = (args.object_crop, args.object_crop)
    for name in ("epochs", "steps", "batch_size", "workers", "checkpoint_every"):
        value = getattr(args, name)
        if value is not None and value < (0 if name in ("workers", "checkpoint_every") else 1):
            raise PvbenchError(f"--{name.replace('_', '-')} must be {'>= 0' if name in ('workers', 'checkpoint_every') else 'positive'}, got {value}")
    data = args.data if args.data is not None else default_data(None, objects)
    opts = TrainOptions(
        variant=args.variant, objects=objects, data=data, split=args.split, profile=args.profile,
        overrides={k: v for k, v in overrides.items() if v is not None}, out=args.out,
        resume=args.resume, overwrite=args.overwrite, device=args.device, deterministic=args.deterministic,
        seed=args.seed, strategy=args.strategy, init_from=args.init_from, backbone_weights=args.backbone_weights,
        num_keypoints=args.num_keypoints, num_workers=args.workers, checkpoint_every=args.checkpoint_every,
        augment=not args.no_augment, progress=False if args.no_progress else None,
    )
    # SIGTERM (`kill`, a batch scheduler's pre-emption) stops a run: the loop finishes its update,
    # saves the state and stops, so the run continues with --resume (before the loop runs: at once)
    def _terminate(signum, frame):
        from pvbench.pvnet.loop import request_stop

        if not request_stop():
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        result = train(opts)
    except KeyboardInterrupt:
        print("pvbench train: interrupted; continue with the same options and --resume", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    if result.rank != 0:  # data-parallel: rank 0 reports
        return 0
    first, last = result.initial_losses.get("total"), result.final_losses.get("total")
    if result.start_step >= result.total_steps:
        print(f"{result.out_dir}: already trained ({result.total_steps} steps); nothing to do")
        return 0
    print(
        f"trained {args.variant} on {','.join(objects)} for steps {result.start_step + 1}-{result.steps} "
        f"of {result.total_steps} on {result.device} in {result.wall_s:.1f} s ({result.images_per_s:.1f} images/s); "
        f"loss {first:.3f} -> {last:.3f}"
    )
    print(f"model: {result.out_dir}{os.sep}  (checkpoint.pt, train_log.jsonl, model.json)")
    return 0
