"""``pvbench predict --checkpoint C IMAGE...``: poses as JSON, optionally overlays.

An image inside a BOP dataset (``.../<split>/<scene>/rgb/<im>.png``) takes its K
from the dataset and its overlay shows the ground truth in green next to the
prediction in blue; any other image needs ``--camera fx,fy,cx,cy`` unless it
is 640x480 (then LINEMOD's camera is assumed).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pvbench.errors import PvbenchError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    parser.add_argument("--checkpoint", type=Path, required=True,
                        help="checkpoint.pt or its model folder; with --runtime onnx, a file of pvbench export")
    parser.add_argument("--runtime", default="torch", choices=("torch", "onnx"),
                        help="torch (a checkpoint) or onnx (onnxruntime on an exported .onnx file)")
    parser.add_argument("--threads", type=int, help="onnxruntime threads (default: one per core)")
    parser.add_argument("--camera", help="intrinsics fx,fy,cx,cy (default: from the dataset, or LINEMOD's at 640x480)")
    parser.add_argument("--overlay", type=Path, metavar="DIR", help="write <image>_overlay.png files here")
    parser.add_argument("--json", type=Path, help="write the predictions to this file (default: stdout)")
    parser.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--pnp", default="uncertainty", choices=["uncertainty", "plain"], help="PnP method")
    parser.add_argument("--seed", type=int, default=0, help="voting seed")
    parser.add_argument("--filter", dest="pixel_filter", metavar="FILTER",
                        help="vote with this pixel filter (plain, pvnet-vc, cos-pvnet) instead of the variant's own")
    parser.add_argument("--pipeline", default="auto", choices=("auto", "two-stage", "full"),
                        help="auto: two stages for a model trained on object-centric crops, else the whole image")
    parser.add_argument("--first-pass-mask", default="all", choices=("all", "largest", "voted", "verified"),
                        help="two-stage models: which object pixels of the whole-image pass place the crop "
                             "(pvbench evaluate --help)")
    parser.add_argument("--choice-mask", default="auto", choices=("auto", "visible", "amodal"),
                        help="the mask --refine search chooses its pose by: auto (default: the network's amodal mask "
                             "where it predicts one, pvbench train --amodal, else its visible mask), visible or "
                             "amodal; the fits follow the visible mask's outline")
    parser.add_argument("--refine", default="none", choices=("none", "contour", "joint", "search"),
                        help="contour: a two-stage model's translation fitted to the outline of its predicted mask "
                             "after PnP; joint: rotation and translation fitted to the voted keypoints and that "
                             "outline together; search: the joint fit, then joint fits from other rotations, the "
                             "pose kept whose silhouette agrees best with the predicted mask (the JSON keeps PnP's "
                             "pose as R_pnp / t_pnp_m, and what the fit did as refinement)")


def _dataset_context(image: Path):
    """``(BopDataset, ImageLabel)`` when ``image`` lies in a BOP dataset, else None."""
    from pvbench.dataset.reader import BopDataset

    parts = image.resolve().parts
    if len(parts) < 5 or parts[-2] not in ("rgb", "gray"):
        return None
    scene_dir = image.resolve().parent.parent
    split_dir = scene_dir.parent
    root = split_dir.parent
    if not (scene_dir / "scene_gt.json").is_file():
        return None
    try:
        ds = BopDataset(root, split_dir.name)
    except PvbenchError:
        return None
    for lab in ds.labels:
        if lab.rgb_path is not None and lab.rgb_path.resolve() == image.resolve():
            return ds, lab
    return None


def run(args: argparse.Namespace) -> int:
    import cv2

    from pvbench.dataset.atomic import atomic_write_bytes, atomic_write_text
    from pvbench.dataset.images import read_rgb
    from pvbench.draw import BLUE, GREEN, draw_box, draw_points
    from pvbench.geometry.camera import LINEMOD_CAMERA, parse_intrinsics
    from pvbench.pvnet.predict import Predictor

    predictor = Predictor(args.checkpoint, device=args.device, method=args.pnp, seed=args.seed,
                          pixel_filter=args.pixel_filter, pipeline=args.pipeline, runtime=args.runtime,
                          threads=args.threads, first_pass_mask=args.first_pass_mask, refine=args.refine,
                          choice_mask=args.choice_mask)
    results = []
    for image in args.images:
        rgb = read_rgb(image)
        h, w = rgb.shape[:2]
        ctx = _dataset_context(image)
        if args.camera:
            camera = parse_intrinsics(args.camera, w, h)
        elif ctx is not None:
            camera = ctx[1].camera
        elif (w, h) == (640, 480):
            camera = LINEMOD_CAMERA
        else:
            raise PvbenchError(f"{image}: a {w}x{h} image outside a dataset needs --camera fx,fy,cx,cy")
        preds = predictor.predict(rgb, camera)
        entry = {"image": str(image), "camera_K": camera.K.tolist(), "variant": predictor.variant, "pixel_filter": predictor.filter.name, "pipeline": predictor.pipeline, "runtime": predictor.runtime, "objects": [p.as_dict() for p in preds]}
        results.append(entry)
        if args.overlay:
            img = rgb.copy()
            for p in preds:
                corners = predictor.corners[p.obj_id]
                if ctx is not None:
                    for t in ctx[1].targets:
                        if t.obj_id == p.obj_id:
                            draw_box(img, camera.K, t.T_m2c, corners, GREEN)
                if p.has_pose:
                    draw_box(img, camera.K, p.T_m2c, corners, BLUE)
                draw_points(img, p.keypoints, BLUE, radius=2)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            out = args.overlay / f"{image.stem}_overlay.png"
            atomic_write_bytes(out, buf.tobytes())
            entry["overlay"] = str(out)
    text = json.dumps(results, indent=2, allow_nan=True).replace("NaN", "null")
    if args.json:
        atomic_write_text(args.json, text + "\n")
        for e in results:
            found = sum(o["pose_found"] for o in e["objects"])
            print(f"{e['image']}: {found}/{len(e['objects'])} poses")
        print(f"wrote {args.json}")
    else:
        print(text)
    return 0
