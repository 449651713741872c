"""Probe: the depth bias against the voting's settings (the same network, seven voting configurations).

usage: .venv/bin/python scripts/experiments/depth_bias_voting.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS
   e.g. .venv/bin/python scripts/experiments/depth_bias_voting.py workspace/cpu-benchmark/models/pvnet-duck-cpu \
            workspace/cpu-benchmark/protocols duck lmo,lm
"""
import dataclasses
import sys
import numpy as np
import torch
from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.voting import VotingConfig
torch.set_num_threads(1)
model, root, obj = sys.argv[1], sys.argv[2], sys.argv[3]
d = VotingConfig()
confs = {"default": d, "refine 0": dataclasses.replace(d, refine_iterations=0),
         "power 0": dataclasses.replace(d, refine_distance_power=0.0), "power 3": dataclasses.replace(d, refine_distance_power=3.0),
         "power 4": dataclasses.replace(d, refine_distance_power=4.0),
         "inlier .995": dataclasses.replace(d, inlier_threshold=0.995), "inlier .98": dataclasses.replace(d, inlier_threshold=0.98)}
for proto in sys.argv[4].split(","):
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    samples = [(lab, ds.load(lab, depth=False)) for lab in ds.labels]
    for name, vc in confs.items():
        p = Predictor(model, device="cpu", voting=vc)
        out = []
        for lab, s in samples:
            for gt_id, t in enumerate(lab.targets):
                info = ds.models.info(t.obj_id)
                pts = model_points(np.asarray(ds.models.mesh(t.obj_id).vertices, np.float64))
                pred = {q.obj_id: q for q in p.predict(s.rgb, lab.camera)}[t.obj_id]
                sc = score(pred.R, pred.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
                sc["kp"] = np.nanmean(np.linalg.norm(pred.keypoints - ds.keypoints_2d(lab, gt_id, len(pred.keypoints) - 1), axis=1))
                out.append(sc)
        dd = np.array([x["depth_err_rel"] for x in out])
        print(f"{proto} {name:12s} ADD {100*np.mean([x['add_pass'] for x in out]):5.1f}  2D {100*np.mean([x['proj_pass'] for x in out]):5.1f}  "
              f"kp {np.nanmedian([x['kp'] for x in out]):.2f}  depth med {100*np.nanmedian(dd):+.2f}%  |depth| {100*np.nanmedian(np.abs(dd)):.2f}%", flush=True)
