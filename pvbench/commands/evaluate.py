"""``pvbench evaluate``: score every trained model on every protocol it applies to.

With no argument: every model under ``$PVBENCH_WORKSPACE/models/`` on every
registered protocol that contains its object, plus the oracle; missing test
sets are rendered first (``$PVBENCH_WORKSPACE/protocols/<protocol>/<object>``,
the same images every time). Rows go to ``$PVBENCH_WORKSPACE/results/results.csv``
(rows of models, objects and protocols evaluated again are replaced, others
kept). ``--variants``, ``--objects``, ``--protocols`` narrow the run;
``--bop-dir DIR`` adds a real LINEMOD / LM-O dataset in BOP format as a protocol.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variants", help="variants to evaluate, comma-separated (default: all trained)")
    parser.add_argument("--objects", help="objects to evaluate (default: all trained)")
    parser.add_argument("--protocols", help="protocols, comma-separated (default: all that apply)")
    parser.add_argument("--count", type=int, help="test images per object and protocol (default: the protocol's)")
    parser.add_argument("--bop-dir", type=Path, help="a real BOP dataset (LINEMOD / LM-O) to evaluate on as well")
    parser.add_argument("--bop-split", default="test", help="its split (test)")
    parser.add_argument("--out", type=Path, help="results folder (default: $PVBENCH_WORKSPACE/results)")
    parser.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--no-oracle", action="store_true", help="skip the ground-truth-field oracle")
    parser.add_argument("--overlays", type=int, default=4, help="qualitative overlays to save per method and protocol (4)")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes for missing test sets")
    parser.add_argument("--backend", default="auto", help="rendering backend for missing test sets")
    parser.add_argument("--rerender", action="store_true",
                        help="render again protocol test sets made with other settings (an older pvbench)")


def _render_protocol_set(protocol, obj_name: str, obj_id: int, count: int, ws: Path, args) -> Path:
    from pvbench.occluders.occlusion import parse_occlusion
    from pvbench.render.config import RenderConfig
    from pvbench.errors import PvbenchError
    from pvbench.render.generate import ConfigMismatch, RenderJob
    from pvbench.render.generate import run as run_render

    kw = dict(protocol.render_kwargs(obj_name, obj_id))
    kw["occlusion"] = parse_occlusion(kw.get("occlusion", "0"))
    for key in ("occluder_kinds",):
        if key in kw:
            kw[key] = tuple(kw[key])
    out = protocol.dataset_dir(ws, obj_name)
    try:
        run_render(RenderJob(RenderConfig(**kw), out, {"test": count}, args.workers, args.backend,
                             overwrite=args.rerender))
    except ConfigMismatch as exc:
        raise PvbenchError(
            f"protocol '{protocol.name}': the test set of {obj_name} in {out} was rendered with other settings "
            f"({exc.differences}), by an older pvbench or another backend; pass --rerender to render it again "
            "(results scored on the old set are not comparable with new ones)"
        ) from None
    return out


def _scene_available(scene: str) -> bool:
    from pvbench.render.scenes import SCENES

    return scene in SCENES


def run(args: argparse.Namespace) -> int:
    import pandas as pd

    from pvbench.benchmark.evaluate import evaluate
    from pvbench.benchmark.protocols import bop_protocol, parse_protocols
    from pvbench.benchmark.results import COLUMNS, read_results, write_results
    from pvbench.commands.render import workspace
    from pvbench.dataset.reader import BopDataset
    from pvbench.errors import PvbenchError
    from pvbench.objects import LINEMOD_IDS
    from pvbench.pvnet.checkpoint import discover_models, load_checkpoint
    from pvbench.pvnet.predict import Predictor
    from pvbench.pvnet.registry import list_variants

    ws = workspace()
    if args.count is not None and args.count < 1:
        raise PvbenchError(f"--count must be >= 1, got {args.count}")
    folders = discover_models(ws)
    if not folders:
        raise PvbenchError(
            f"no trained model in {ws / 'models'}; train one first, e.g. "
            "`pvbench train --variant pvnet --objects duck --data DIR` (see `pvbench train --help`)"
        )
    variants = None
    if args.variants:
        variants = [v.strip() for v in args.variants.split(",") if v.strip()]
        unknown = [v for v in variants if v not in list_variants()]
        if unknown:
            raise PvbenchError(f"unknown variant {', '.join(unknown)}; known variants: {', '.join(list_variants())}")
    models = []
    for folder in folders:
        meta = load_checkpoint(folder).meta
        if variants and meta.variant not in variants:
            continue
        models.append((folder, meta))
    trained = sorted({o.name for _, m in models for o in m.objects})
    objects = trained
    if args.objects:
        objects = [o.strip().lower() for o in args.objects.split(",") if o.strip()]
        missing = [o for o in objects if o not in trained]
        if missing:
            raise PvbenchError(f"no trained model for {', '.join(missing)}; trained objects: {', '.join(trained) or 'none'}")
    if not models:
        raise PvbenchError(f"no trained model of variant {', '.join(variants)} in {ws / 'models'}")
    protocols = parse_protocols(args.protocols)
    if args.bop_dir:
        protocols.append(bop_protocol(args.bop_dir, args.bop_split))
    explicit = bool(args.protocols) and bool(args.objects)
    out = args.out or ws / "results"
    all_rows, done_keys, skipped = [], set(), []
    for protocol in protocols:
        if protocol.render.get("scene", "object") != "object" and not _scene_available(protocol.render["scene"]):
            skipped.append(f"{protocol.name} (the {protocol.render['scene']} scene is not available)")
            continue
        if protocol.is_real:
            ds = BopDataset(protocol.bop_dir, protocol.bop_split)
            present = {ds.models.info(i).name: i for i in ds.object_ids()}
        for obj in objects:
            obj_id = LINEMOD_IDS.get(obj) or next(o.id for _, m in models for o in m.objects if o.name == obj)
            if protocol.is_real:
                if obj not in present:
                    if explicit:
                        raise PvbenchError(f"{protocol.bop_dir} has no {obj}; it contains: {', '.join(sorted(present))}")
                    skipped.append(f"{protocol.name}/{obj} (not in the dataset)")
                    continue
                data = ds
            else:
                if obj not in protocol.objects:
                    if explicit:
                        protocol.render_kwargs(obj, obj_id)  # raises with the list of the protocol's objects
                    skipped.append(f"{protocol.name}/{obj} (not in the protocol)")
                    continue
                count = args.count or protocol.count
                data = BopDataset(_render_protocol_set(protocol, obj, obj_id, count, ws, args), "test")
            predictors = [
                (meta.variant, folder.name, Predictor(folder, device=args.device))
                for folder, meta in models if obj in meta.object_names()
            ]
            rows = evaluate(data, obj_id, protocol.name, predictors, oracle=not args.no_oracle,
                            count=args.count, overlay_dir=out / "overlays", overlays=args.overlays)
            all_rows.extend(rows)
            done_keys |= {(r["protocol"], r["model"], r["object"]) for r in rows}
    if not all_rows:
        raise PvbenchError("nothing was evaluated: " + ("; ".join(skipped) or "no protocol applies to the trained objects"))
    df = pd.DataFrame(all_rows)
    path = out / "results.csv"
    if path.is_file():
        try:
            old = read_results(path)
            keep = ~old.apply(lambda r: (r["protocol"], r["model"], r["object"]) in done_keys, axis=1)
            df = pd.concat([old[keep][list(COLUMNS)], df[list(COLUMNS)]], ignore_index=True)
        except PvbenchError as exc:
            print(f"note: replacing {path}: {exc}")
    write_results(path, df)
    new = pd.DataFrame(all_rows)
    print(f"\n{'protocol':16s} {'method':22s} {'targets':>7s} {'ADD(-S)%':>8s} {'2D%':>6s} {'img/s':>6s} {'outside net':>11s}")
    for (protocol, model), g in new.groupby(["protocol", "model"], sort=True):
        per_image = g.drop_duplicates(["object", "scene_id", "im_id"])
        total = per_image[["net_ms", "vote_ms", "pnp_ms", "other_ms"]].sum(axis=1).mean()
        outside = 1 - per_image["net_ms"].mean() / total if total > 0 else float("nan")
        print(f"{protocol:16s} {model:22s} {len(g):7d} {100 * g['add_pass'].mean():8.1f} {100 * g['proj_pass'].mean():6.1f} "
              f"{1000 / total:6.1f} {100 * outside:10.0f}%")
    for s in skipped:
        print(f"skipped: {s}")
    print(f"\n{len(new)} rows -> {path}; run `pvbench tables` for the tables")
    return 0
