"""A cheaper whole-image pass: accuracy and speed of two-stage prediction against the first pass's input scale.

The first pass only places the crops (its object's centre and size); the
crops run at the training scale whatever it is. For each scale (the model's
own first, then the given ones) this scores every target of each protocol as
``pvbench evaluate`` does (ADD(-S) < 0.1 d, 2D projection < 5 px, the median
keypoint error in image pixels) and times ``Predictor.predict`` per image
(median ms, torch fp32, 2 threads, nothing else running).

usage: .venv/bin/python scripts/experiments/first_pass_scale.py MODEL_DIR PROTOCOLS_DIR OBJECT SCALE [SCALE ...]
   e.g. .venv/bin/python scripts/experiments/first_pass_scale.py workspace/cpu-benchmark/models/pvnet-duck-cpu \
            workspace/cpu-benchmark/protocols duck 0.5 0.36 0.25
"""
import sys
import time

import numpy as np
import torch

from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.predict import Predictor

torch.set_num_threads(2)
model, root, obj = sys.argv[1], sys.argv[2], sys.argv[3]
scales = [None] + [float(s) for s in sys.argv[4:]]
sets = {}
for proto in ("lm", "lmo"):
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    sets[proto] = (ds, [(lab, ds.load(lab, depth=False)) for lab in ds.labels])
for scale in scales:
    p = Predictor(model, device="cpu", first_pass_scale=scale)
    row = [f"{p.first_input.input_scale:.3f}" + (" (model's)" if scale is None else "")]
    times = []
    for proto, (ds, samples) in sets.items():
        add, proj, kp = [], [], []
        for lab, s in samples:
            for gt_id, t in enumerate(lab.targets):
                info = ds.models.info(t.obj_id)
                pts = model_points(np.asarray(ds.models.mesh(t.obj_id).vertices, np.float64))
                t0 = time.perf_counter()
                pred = {q.obj_id: q for q in p.predict(s.rgb, lab.camera)}[t.obj_id]
                times.append(1000 * (time.perf_counter() - t0))
                sc = score(pred.R, pred.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
                add.append(sc["add_pass"])
                proj.append(sc["proj_pass"])
                kp.append(np.nanmean(np.linalg.norm(pred.keypoints - ds.keypoints_2d(lab, gt_id, len(pred.keypoints) - 1), axis=1)))
        row.append(f"{proto}: ADD {100 * np.mean(add):5.1f}  2D {100 * np.mean(proj):5.1f}  kp {np.nanmedian(kp):5.2f} px (n={len(add)})")
    row.append(f"{np.median(times):6.1f} ms/image")
    print(" | ".join(row), flush=True)
