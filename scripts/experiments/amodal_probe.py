"""Probe: a network trained with ``--amodal``, its rotation search choosing by the amodal mask against by the
visible one (``Predictor(choice_mask=...)``), on the same network outputs and targets.

For each protocol folder ``PROTOCOLS_DIR/PROTOCOL/OBJECT`` and each mask in MASKS (default
``visible,amodal``), runs ``Predictor(refine="search", choice_mask=MASK)`` on the first COUNT targets and
prints 2D projection / ADD(-S) % of PnP's poses, the joint fit's and the search's, the median depth error of
the search's poses (estimated over true depth - 1), the median IoU of the predicted amodal mask with the true
one (from the visible mask's run: the same network outputs), and, for two masks, the paired count of targets
the second gains and loses on the search's 2D projection. Writes every target's verdicts to OUT.json.

usage: .venv/bin/python scripts/experiments/amodal_probe.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT OUT.json [MASKS]
"""
import json
import sys

import numpy as np
import torch

from pvbench.benchmark.evaluate import score
from pvbench.pvnet.predict import Predictor
from search_probe import capture_amodal, each_target

torch.set_num_threads(2)
model, root, obj, protocols, count, out = sys.argv[1:7]
masks = sys.argv[7].split(",") if len(sys.argv) > 7 else ["visible", "amodal"]
seen = {}
capture_amodal(seen)
predictors = {m: Predictor(model, device="cpu", refine="search", choice_mask=m) for m in masks}
obj_id = predictors[masks[0]].meta.objects[0].id
rows = []
for proto, ds, info, pts, lab, ti, t, sample in each_target(root, obj, obj_id, protocols, count):
    row = {"protocol": proto, "im_id": int(lab.im_id), "occlusion": 1.0 - float(t.visib_fract)}
    for m, predictor in predictors.items():
        seen.clear()
        pred = {q.obj_id: q for q in predictor.predict(sample.rgb, lab.camera)}[obj_id]
        ref = pred.refinement or {}
        joint = ref.get("joint") or {}
        poses = {"pnp": (pred.R_pnp, pred.t_pnp), "search": (pred.R, pred.t),
                 "joint": (np.array(joint["R"]), np.array(joint["t"])) if joint.get("R") else (None, None)}
        for stage, (R, tt) in poses.items():
            s = score(R, tt, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
            row[f"{m}:{stage}"] = {"proj": bool(s["proj_pass"]), "add": bool(s["add_pass"]),
                                   "depth": float(s["depth_err_rel"])}
        if "amodal" in seen:
            full = sample.masks[ti]
            row["amodal_iou"] = float((seen["amodal"] & full).sum() / max((seen["amodal"] | full).sum(), 1))
    rows.append(row)
json.dump(rows, open(out, "w"))

for proto in protocols.split(","):
    rs = [r for r in rows if r["protocol"] == proto]
    print(f"{proto} ({len(rs)} targets; predicted amodal mask's IoU with the true one, median "
          f"{np.median([r.get('amodal_iou', np.nan) for r in rs]):.3f})")
    for m in masks:
        cells = []
        for stage in ("pnp", "joint", "search"):
            v = [r[f"{m}:{stage}"] for r in rs]
            cells.append(f"{stage} {100 * np.mean([x['proj'] for x in v]):5.1f} / {100 * np.mean([x['add'] for x in v]):5.1f}")
        depth = np.nanmedian([r[f"{m}:search"]["depth"] for r in rs])
        print(f"  choice_mask {m:>8}: " + "   ".join(cells) + f"   search depth error {100 * depth:+.1f}%")
    if len(masks) == 2:
        a, b = masks
        gained = sum(r[f"{b}:search"]["proj"] and not r[f"{a}:search"]["proj"] for r in rs)
        lost = sum(r[f"{a}:search"]["proj"] and not r[f"{b}:search"]["proj"] for r in rs)
        print(f"  {b} against {a}, the search's 2D projection: +{gained}/-{lost}")
