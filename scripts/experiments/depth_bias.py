"""Probe: where the depth bias under occlusion comes from: the crop's placement, or the voting?

``crops``: the model with 1 to 4 crop passes placed as the predictor places
them, and with the first crop placed by the true pose (``prior``), at the true
scale and at 0.93 / 1.07 of it (the true pose moved along its line of sight).
``voting``: the same network with seven voting configurations. ``scale``:
the second-stage crops at other sizes and object fractions than the model's
training crop (the network is fully convolutional; training jitters the
object's scale x0.7-1.4, so fractions 0.42-0.84 of the crop are in its
training range), to test whether a larger object in the crop sets the depth
more precisely. ``first``: the whole-image pass's crop placed by all its
object pixels, by the mask's largest region, by its most consistently
voting region, or by the crop that votes most consistently of those four
regions' crops (``first_pass_mask``), with 2 crops. Prints, per
protocol and configuration, ADD(-S), 2D projection, the median keypoint error
and the median signed and absolute depth errors.

usage: .venv/bin/python scripts/experiments/depth_bias.py crops|voting|scale|first MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS [ONLY]
   e.g. .venv/bin/python scripts/experiments/depth_bias.py crops workspace/cpu-benchmark/models/pvnet-duck-cpu \\
            workspace/cpu-benchmark/protocols duck lmo,lm
ONLY: run only the configurations whose names contain one of these comma-separated words.
"""
import dataclasses
import sys

import numpy as np
import torch

from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.crops import CropSpec
from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.voting import VotingConfig

torch.set_num_threads(1)
what, model, root, obj, protocols = sys.argv[1:6]
d = VotingConfig()
# name -> (Predictor keyword arguments, prior scale: None for no prior, else the true pose's scale)
if what == "crops":
    confs = {"default (2 crops)": ({}, None), "1 crop": ({"second_passes": 1}, None),
             "3 crops": ({"second_passes": 3}, None), "4 crops": ({"second_passes": 4}, None),
             "GT-placed, 1 crop": ({"second_passes": 1}, 1.0), "GT-placed, 2 crops": ({}, 1.0),
             "GT centre, scale x0.93, 1 crop": ({"second_passes": 1}, 0.93),
             "GT centre, scale x1.07, 1 crop": ({"second_passes": 1}, 1.07)}
elif what == "voting":
    confs = {name: ({"voting": dataclasses.replace(d, **kw)}, None) for name, kw in (
        ("default", {}), ("refine 0", {"refine_iterations": 0}), ("power 0", {"refine_distance_power": 0.0}),
        ("power 3", {"refine_distance_power": 3.0}), ("power 4", {"refine_distance_power": 4.0}),
        ("inlier .995", {"inlier_threshold": 0.995}), ("inlier .98", {"inlier_threshold": 0.98}))}
elif what == "scale":
    confs = {f"crop {size}, object {fraction}": ({}, None, CropSpec(size, fraction))
             for size, fraction in ((96, 0.6), (96, 0.7), (96, 0.8), (128, 0.6), (128, 0.7), (160, 0.6))}
elif what == "first":
    confs = {f"first pass {mask}": ({"first_pass_mask": mask}, None) for mask in ("all", "largest", "voted", "verified")}
else:
    sys.exit(f"unknown probe {what!r}: crops, voting, scale or first")
# every entry: (Predictor keyword arguments, prior scale, crop spec or None for the model's own)
confs = {name: conf if len(conf) == 3 else (*conf, None) for name, conf in confs.items()}
if len(sys.argv) > 6:
    confs = {name: conf for name, conf in confs.items() if any(w in name for w in sys.argv[6].split(","))}
for proto in protocols.split(","):
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    samples = [(lab, ds.load(lab, depth=False)) for lab in ds.labels]
    for name, (kwargs, gt_scale, crop) in confs.items():
        p = Predictor(model, device="cpu", **kwargs)
        if crop is not None:
            p.crop = crop
        out = []
        for lab, s in samples:
            for gt_id, t in enumerate(lab.targets):
                info = ds.models.info(t.obj_id)
                pts = model_points(np.asarray(ds.models.mesh(t.obj_id).vertices, np.float64))
                prior = None
                if gt_scale is not None:  # the true pose moved along its line of sight: the crop's scale x gt_scale
                    T = t.T_m2c.copy()
                    T[:3, 3] = T[:3, 3] / gt_scale
                    prior = {t.obj_id: T}
                pred = {q.obj_id: q for q in p.predict(s.rgb, lab.camera, prior=prior)}[t.obj_id]
                sc = score(pred.R, pred.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
                err = np.linalg.norm(pred.keypoints - ds.keypoints_2d(lab, gt_id, len(pred.keypoints) - 1), axis=1)
                sc["kp"] = float(np.nanmean(err)) if np.isfinite(err).any() else np.nan
                out.append(sc)
        dd = np.array([x["depth_err_rel"] for x in out])
        print(f"{proto} {name:32s} ADD {100 * np.mean([x['add_pass'] for x in out]):5.1f}  "
              f"2D {100 * np.mean([x['proj_pass'] for x in out]):5.1f}  kp {np.nanmedian([x['kp'] for x in out]):.2f}  "
              f"depth med {100 * np.nanmedian(dd):+.2f}%  |depth| {100 * np.nanmedian(np.abs(dd)):.2f}%", flush=True)
