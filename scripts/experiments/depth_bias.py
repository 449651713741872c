"""Probe: is the depth bias under occlusion the crop's placement or the network?

For each protocol, scores the model with 1 to 4 crop passes placed as the
predictor places them, and with the first crop placed by the true pose
(``prior``), at the true scale and at 0.93 / 1.07 of it (the true pose moved
along its line of sight). Prints ADD(-S), 2D projection and the median signed
and absolute depth errors per configuration.

usage: .venv/bin/python scripts/experiments/depth_bias.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS
   e.g. .venv/bin/python scripts/experiments/depth_bias.py workspace/cpu-benchmark/models/pvnet-duck-cpu \
            workspace/cpu-benchmark/protocols duck lmo,lm
"""
import sys
import numpy as np
import torch
from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.predict import Predictor
torch.set_num_threads(1)
model, root, obj = sys.argv[1], sys.argv[2], sys.argv[3]
confs = {"default (2 crops)": (2, None), "1 crop": (1, None), "3 crops": (3, None), "4 crops": (4, None),
         "GT-placed, 1 crop": (1, 1.0), "GT-placed, 2 crops": (2, 1.0),
         "GT centre, scale x0.93, 1 crop": (1, 0.93), "GT centre, scale x1.07, 1 crop": (1, 1.07)}
for proto in sys.argv[4].split(","):
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    samples = [(lab, ds.load(lab, depth=False)) for lab in ds.labels]
    for name, (n, gt) in confs.items():
        p = Predictor(model, device="cpu", second_passes=n)
        out = []
        for lab, s in samples:
            for gt_id, t in enumerate(lab.targets):
                info = ds.models.info(t.obj_id)
                pts = model_points(np.asarray(ds.models.mesh(t.obj_id).vertices, np.float64))
                prior = None
                if gt is not None:
                    T = t.T_m2c.copy(); T[:3, 3] = T[:3, 3] / gt  # farther/closer along the ray: crop scale x gt
                    prior = {t.obj_id: T}
                pred = {q.obj_id: q for q in p.predict(s.rgb, lab.camera, prior=prior)}[t.obj_id]
                out.append(score(pred.R, pred.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric))
        d = np.array([x["depth_err_rel"] for x in out])
        print(f"{proto} {name:32s} ADD {100*np.mean([x['add_pass'] for x in out]):5.1f}  2D {100*np.mean([x['proj_pass'] for x in out]):5.1f}  "
              f"depth med {100*np.nanmedian(d):+.2f}%  |depth| {100*np.nanmedian(np.abs(d)):.2f}%", flush=True)
