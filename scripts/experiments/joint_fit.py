"""Probe: the joint fit (rotation and translation from the keypoints and the mask's outline) against PnP and
the contour fit, on one model's targets.

Each configuration is ``contour`` (the translation fit alone) or ``joint`` followed by comma-separated
``JointConfig`` fields (``joint:contour_weight=4,rounds=3``). Prints, per protocol and configuration,
ADD(-S), 2D projection, the median rotation error, the share of targets whose estimated rotation passes
ADD(-S) with the true translation ("R alone") and whose translation passes with the true rotation ("t alone"),
how often the fit was kept, and its median time. PnP's own poses come first.

usage: .venv/bin/python scripts/experiments/joint_fit.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT 'CONF;CONF;...'
   e.g. .venv/bin/python scripts/experiments/joint_fit.py workspace/exp/models/pvnet-duck-cpu \\
            workspace/exp/protocols duck lm,lmo 60 'contour;joint;joint:contour_weight=4'
"""
import collections
import dataclasses
import re
import sys

import numpy as np
import torch

from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.joint import JointConfig
from pvbench.pvnet.predict import Predictor

torch.set_num_threads(2)
model, root, obj, protocols, count, spec = sys.argv[1:7]
ints = {f.name for f in dataclasses.fields(JointConfig) if f.type in ("int", int)}
confs = {}
for text in spec.split(";"):
    kind, _, args = text.partition(":")
    kw = dict(kv.split("=") for kv in args.split(",") if kv)
    confs[text] = (kind, JointConfig(**{k: int(v) if k in ints else float(v) for k, v in kw.items()}))
predictors = {"contour": Predictor(model, device="cpu", refine="contour")}
if any(kind == "joint" for kind, _ in confs.values()):
    predictors["joint"] = Predictor(model, device="cpu", refine="joint")

for proto in protocols.split(","):
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    out = {name: [] for name in ["PnP", *confs]}
    kept = {name: [] for name in confs}
    ms = {name: [] for name in confs}
    why = {name: collections.Counter() for name in confs}
    n = 0
    for lab in ds.labels:
        sample = ds.load(lab, depth=False)
        for t in lab.targets:
            if n >= int(count) or t.obj_id != predictors["contour"].meta.objects[0].id:
                continue
            n += 1
            info, mesh = ds.models.info(t.obj_id), ds.models.mesh(t.obj_id)
            pts = model_points(np.asarray(mesh.vertices))
            tol = {"tol": 0.1 * info.diameter}
            for name, (kind, cfg) in confs.items():
                predictor = predictors[kind]
                predictor.joint = cfg
                pred = {q.obj_id: q for q in predictor.predict(sample.rgb, lab.camera)}[t.obj_id]
                if pred.R is None:
                    continue
                if len(out["PnP"]) < n:
                    out["PnP"].append(score(pred.R_pnp, pred.t_pnp, t.T_m2c, lab.camera.K, pts, info.diameter,
                                            info.symmetric) | tol)
                out[name].append(score(pred.R, pred.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric) | tol)
                kept[name].append(pred.refinement["accepted"])
                if not pred.refinement["accepted"]:
                    why[name][re.sub(r"[0-9.]+", "N", pred.refinement["reason"])[:70]] += 1
                ms[name].append(pred.timings_ms["refine"])
    print(f"== {proto}: {n} targets")
    for name, rows in out.items():
        add = 100 * np.mean([r["add_pass"] for r in rows])
        proj = 100 * np.mean([r["proj_pass"] for r in rows])
        rot = np.median([r["re_deg"] for r in rows])
        r_alone = 100 * np.mean([r["addss_true_t_m"] < r["tol"] for r in rows])
        t_alone = 100 * np.mean([r["addss_true_r_m"] < r["tol"] for r in rows])
        extra = f"  kept {100 * np.mean(kept[name]):3.0f}%  {np.median(ms[name]):4.0f} ms" if name in kept else ""
        print(f"{name:36s} ADD(-S) {add:5.1f}%  2D {proj:5.1f}%  rot {rot:5.2f} deg  R alone {r_alone:5.1f}%  "
              f"t alone {t_alone:5.1f}%{extra}")
    for name, counts in why.items():
        for reason, k in counts.most_common(3):
            print(f"    {name}: {k} not kept: {reason}")
