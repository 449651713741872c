"""``pvbench evaluate``: score every trained model on every protocol it applies to.

With no argument: every model under ``$PVBENCH_WORKSPACE/models/`` on every
registered protocol that contains its object, plus the oracle; missing test
sets are rendered first (``$PVBENCH_WORKSPACE/protocols/<protocol>/<object>``,
the same images every time). Rows go to ``$PVBENCH_WORKSPACE/results/results.csv``
(rows of models, objects and protocols evaluated again are replaced, others
kept), and each method's poses to ``results/bop19/METHOD_DATASET-SPLIT.csv``
(BOP19 format). ``--variants``, ``--objects``, ``--models``, ``--protocols`` narrow the run;
``--bop-dir DIR`` evaluates a real LINEMOD / LM-O dataset in BOP format
instead (with the protocols ``--protocols`` names, if any). Each model is
also scored with the plain pixel filter where its variant filters pixels
(``--also-filters``), and ``--filter`` replaces the variant's filter.
``--resume`` continues an interrupted run: the units (a model or the oracle on
one protocol and object) it finished wait in ``results/partial/``.
See :func:`pvbench.benchmark.run.evaluate_protocols`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pvbench.errors import PvbenchError


def _names(text: str | None) -> list[str] | None:
    """``"a, b"`` -> ``["a", "b"]``; None or empty -> None."""
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    return names or None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variants", help="variants to evaluate, comma-separated (default: all trained)")
    parser.add_argument("--objects", help="objects to evaluate (default: all trained)")
    parser.add_argument("--models", metavar="NAMES",
                        help="model folders under $PVBENCH_WORKSPACE/models to evaluate, comma-separated "
                             "(default: all); rows of the others in the results file are kept")
    parser.add_argument("--protocols",
                        help="protocols, comma-separated (default: all that apply; with --bop-dir: none besides it)")
    parser.add_argument("--count", type=int, help="test images per object and protocol (default: the protocol's)")
    parser.add_argument("--bop-dir", type=Path, help="a real BOP dataset (LINEMOD / LM-O) to evaluate on")
    parser.add_argument("--bop-split", default="test", help="its split (test)")
    parser.add_argument("--bop-reference", metavar="{LINEMOD,LM-O,none}",
                        help="the papers' dataset whose reported numbers its tables show (default: LM-O when "
                             "its images annotate several objects, else LINEMOD)")
    parser.add_argument("--out", type=Path, help="results folder (default: $PVBENCH_WORKSPACE/results)")
    parser.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--no-oracle", action="store_true", help="skip the ground-truth-field oracle")
    parser.add_argument("--overlays", type=int, default=4, help="qualitative overlays to save per model and protocol (4)")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes for missing test sets; with "
                        "--executor ray and no --ray-address, the CPUs of the local Ray instance")
    parser.add_argument("--executor", default="local", choices=["local", "ray"],
                        help="local (default), or ray: each model and the oracle on each protocol as a Ray task "
                             "(the ray extra); the same results file")
    parser.add_argument("--ray-address", metavar="ADDR",
                        help="join this Ray cluster (HOST:PORT, ray://HOST:PORT, auto); default: a local instance")
    parser.add_argument("--backend", default="auto", help="rendering backend for missing test sets")
    parser.add_argument("--rerender", action="store_true",
                        help="render again protocol test sets that were rendered with other settings")
    parser.add_argument("--pipeline", default="auto", choices=("auto", "two-stage", "full"),
                        help="auto: two stages for models trained on object-centric crops, else the whole image; "
                             "full: one whole-image pass (labelled ':full')")
    parser.add_argument("--first-pass-mask", default="all", choices=("all", "largest", "voted", "verified"),
                        help="two-stage models: which object pixels of the whole-image pass place the crop: all "
                             "(default), the mask's largest region, its most consistently voting region, or the "
                             "crop that votes most consistently of its 4 largest regions' (rows labelled "
                             "':first-MODE')")
    parser.add_argument("--choice-mask", default="auto", choices=("auto", "visible", "amodal"),
                        help="the mask --refine search chooses its pose by: auto (default: the network's amodal mask "
                             "where it predicts one, pvbench train --amodal, else its visible mask), visible or "
                             "amodal; the fits follow the visible mask's outline")
    parser.add_argument("--refine", default="none", choices=("none", "contour", "joint", "search"),
                        help="contour: two-stage models' translations fitted to the outline of their predicted "
                             "mask after PnP; joint: rotation and translation fitted to the voted keypoints and "
                             "that outline together; search: the joint fit, then joint fits from other rotations, "
                             "the pose kept whose silhouette agrees best with the predicted mask (rows labelled "
                             "':contour' / ':joint' / ':search', each refinement's earlier stages scored too; PnP's "
                             "own poses are the rows without a suffix); default none")
    parser.add_argument("--filter", dest="pixel_filter", metavar="FILTER",
                        help="vote every model with this pixel filter (plain, pvnet-vc, cos-pvnet) instead of "
                             "its variant's own; rows labelled variant/FILTER")
    parser.add_argument("--also-filters", default="plain", metavar="FILTERS",
                        help="ablation rows: also score each model with these filters where they differ from "
                             "its own (default: plain, e.g. pvnet-vc/plain; 'none' for no ablation rows)")
    parser.add_argument("--resume", action="store_true",
                        help="take the rows of every unit (one model or the oracle on one protocol and object) "
                             "that an interrupted run of the same command finished, instead of scoring it again; "
                             "each finished unit waits in RESULTS/partial/ until a run writes the results file")


def run(args: argparse.Namespace) -> int:
    from pvbench.benchmark.run import evaluate_protocols, parse_reference

    if args.ray_address and args.executor != "ray":
        raise PvbenchError("--ray-address applies to --executor ray")
    summary = evaluate_protocols(
        variants=_names(args.variants), objects=_names(args.objects), protocols=_names(args.protocols),
        count=args.count, model_names=_names(args.models), bop_dir=args.bop_dir, bop_split=args.bop_split,
        bop_reference=parse_reference(args.bop_reference), out=args.out, device=args.device,
        oracle=not args.no_oracle, overlays=args.overlays, workers=args.workers, backend=args.backend,
        rerender=args.rerender, pixel_filter=args.pixel_filter, pipeline=args.pipeline,
        first_pass_mask=args.first_pass_mask, refine=args.refine, choice_mask=args.choice_mask,
        also_filters=() if args.also_filters.strip().lower() == "none" else _names(args.also_filters) or (),
        executor=args.executor, ray_address=args.ray_address, resume=args.resume,
    )
    print(summary.report())
    return 0
