"""Probe (an upper bound): would an amodal mask, the object's whole silhouette hidden parts included, let the
rotation search choose right?

The search's choice compares each candidate's silhouette with the network's *visible* mask, and lets
silhouette outside it pass as possible occlusion, so under occlusion a wrong pose whose silhouette covers the
visible part scores as well as the right one. A network could also predict the amodal mask (the datasets
hold it: BOP's ``mask``). Before building that, this probe scores each candidate of ``Predictor(refine=
"search")`` against the *true* masks of the image (the best such a head could do):

* ``iou_full``: IoU of the candidate's silhouette with the true amodal mask;
* ``iou_visib``: IoU with the true visible mask (for comparison: what a perfect visible mask gives);
* for a network trained with ``--amodal`` (its search run on the visible mask, ``choice_mask="visible"``):
  ``iou_pred``, the IoU with the network's own amodal mask, and ``pred_miss`` / ``pred_extra``, the search's
  two mask terms against it (the choice ``pred_miss + pred_extra + 0.01 log(1 + keypoints)``: the amodal
  mask in the choice only, the fits on the visible outline).

It prints, per protocol, the 2D-projection / ADD(-S) rates of the poses chosen by the search's own score, by
``iou_full`` and by ``iou_visib``, and, of the targets with both a passing and a failing candidate, how many
each ranks a passing one first.

usage: .venv/bin/python scripts/experiments/search_amodal.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT OUT.json
"""
import json
import sys

import numpy as np
import torch

from pvbench.geometry.raster import rasterize_silhouette
from pvbench.geometry.transforms import make_transform
from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.search import SearchConfig
from search_probe import capture_amodal, search_targets

torch.set_num_threads(2)
model, root, obj, protocols, count, out = sys.argv[1:7]


def iou(a, b):
    return float((a & b).sum()) / max(int((a | b).sum()), 1)


seen = {}
capture_amodal(seen)


def true_masks(c, R, t, sample, lab, ti, pred, mesh):
    cam = lab.camera
    S = rasterize_silhouette(cam.K, make_transform(R, t), mesh.vertices, mesh.faces, cam.width, cam.height)
    out = {"iou_full": iou(S, sample.masks[ti]), "iou_visib": iou(S, sample.masks_visib[ti])}
    A = seen.get("amodal")
    if A is not None:
        out |= {"iou_pred": iou(S, A), "pred_miss": float((A & ~S).sum()) / max(int(A.sum()), 1),
                "pred_extra": float((S & ~A).sum()) / max(int(S.sum()), 1)}
    return out


predictor = Predictor(model, device="cpu", refine="search", choice_mask="visible")
targets = search_targets(predictor, root, obj, protocols, count, extra=true_masks, setup=lambda ds, mesh: mesh)
json.dump(targets, open(out, "w"))

d = SearchConfig()
rules = {
    "search's own score": lambda c: c["miss"] + d.extra_weight * c["extra"] + d.keypoint_weight * np.log1p(c["keypoints"]),
    "true amodal mask IoU": lambda c: -c["iou_full"],
    "true visible mask IoU": lambda c: -c["iou_visib"],
}
if targets and targets[0]["candidates"] and "iou_pred" in targets[0]["candidates"][0]:
    rules |= {"predicted amodal IoU": lambda c: -c["iou_pred"],
              "search's score, amodal": lambda c: c["pred_miss"] + c["pred_extra"] + d.keypoint_weight * np.log1p(c["keypoints"])}
for proto in protocols.split(","):
    ts = [t for t in targets if t["protocol"] == proto]
    mixed = [t for t in ts if any(c["proj_pass"] for c in t["candidates"])
             and not all(c["proj_pass"] for c in t["candidates"])]
    print(f"{proto}: {len(ts)} targets, a candidate passing for "
          f"{100 * np.mean([any(c['proj_pass'] for c in t['candidates']) for t in ts]):.1f}%; "
          f"{len(mixed)} with passing and failing candidates")
    for name, key in rules.items():
        picks = [min(t["candidates"], key=key) for t in ts if t["candidates"]]
        first = sum(min(t["candidates"], key=key)["proj_pass"] for t in mixed)
        print(f"  {name:>22}: {100 * sum(p['proj_pass'] for p in picks) / len(ts):5.1f} / "
              f"{100 * sum(p['add_pass'] for p in picks) / len(ts):5.1f}   passing first in {first} of {len(mixed)}")
