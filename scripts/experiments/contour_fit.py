"""Probe: the contour fit's settings, and the mask's area as the alternative, on one model's targets.

Each configuration is a comma-separated list of ``ContourConfig`` fields
(``tau=1.5,outside_weight=0``; empty: the defaults); ``area`` instead sets the
depth so that the silhouette at PnP's rotation covers as many image pixels as
the predicted mask (two rounds). Prints, per protocol and configuration, ADD(-S),
2D projection, the median signed and absolute depth errors, the share of targets
whose estimated translation passes ADD(-S) with the true rotation ("t alone"),
and how often the fit was accepted. PnP's own poses come first.

usage: .venv/bin/python scripts/experiments/contour_fit.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT 'CONF;CONF;...'
   e.g. .venv/bin/python scripts/experiments/contour_fit.py workspace/exp/models/pvnet-duck-cpu \\
            workspace/exp/protocols duck lm,lmo 60 ';outside_weight=0;tau=1.5;area'
"""
import dataclasses
import sys

import numpy as np
import torch

from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.geometry.raster import rasterize_silhouette
from pvbench.pvnet.contour import ContourConfig
from pvbench.pvnet.predict import Predictor

torch.set_num_threads(2)
model, root, obj, protocols, count, spec = sys.argv[1:7]
ints = {f.name for f in dataclasses.fields(ContourConfig) if f.type in ("int", int)}
confs = {}
for text in spec.split(";"):
    if text.strip() == "area":
        confs["area"] = None
        continue
    kw = dict(kv.split("=") for kv in text.split(",") if kv)
    confs[text or "default"] = ContourConfig(**{k: int(v) if k in ints else float(v) for k, v in kw.items()})
predictor = Predictor(model, device="cpu", refine="contour")


def area_depth(pred, lab, mesh) -> np.ndarray:
    """PnP's translation scaled along its line of sight until the silhouette's area is the mask's."""
    t = pred.t_pnp.copy()
    T = np.eye(4)
    T[:3, :3] = pred.R
    for _ in range(2):
        T[:3, 3] = t
        sil = rasterize_silhouette(lab.camera.K, T, mesh.vertices, mesh.faces, lab.camera.width, lab.camera.height)
        t = t * np.sqrt(sil.sum() / max(int(pred.mask.sum()), 1))
    return t


for proto in protocols.split(","):
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    out = {name: [] for name in ["PnP", *confs]}
    accepted = {name: [] for name in confs}
    n = 0
    for lab in ds.labels:
        sample = ds.load(lab, depth=False)
        for t in lab.targets:
            if n >= int(count) or t.obj_id != predictor.meta.objects[0].id:
                continue
            n += 1
            info, mesh = ds.models.info(t.obj_id), ds.models.mesh(t.obj_id)
            pts = model_points(np.asarray(mesh.vertices))
            for name, cfg in confs.items():
                if cfg is not None:
                    predictor.contour = cfg
                pred = {q.obj_id: q for q in predictor.predict(sample.rgb, lab.camera)}[t.obj_id]
                if pred.R is None:
                    continue
                if not out["PnP"] or len(out["PnP"]) < n:
                    out["PnP"].append(score(pred.R, pred.t_pnp, t.T_m2c, lab.camera.K, pts, info.diameter,
                                            info.symmetric) | {"tol": 0.1 * info.diameter})
                t_est = area_depth(pred, lab, mesh) if cfg is None else pred.t
                out[name].append(score(pred.R, t_est, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
                                 | {"tol": 0.1 * info.diameter})
                accepted[name].append(cfg is None or pred.refinement["accepted"])
    print(f"== {proto}: {n} targets")
    for name, rows in out.items():
        d = np.array([r["depth_err_rel"] for r in rows])
        add = 100 * np.mean([r["add_pass"] for r in rows])
        proj = 100 * np.mean([r["proj_pass"] for r in rows])
        alone = 100 * np.mean([r["addss_true_r_m"] < r["tol"] for r in rows])
        acc = f", accepted {100 * np.mean(accepted[name]):.0f}%" if name in accepted and name != "area" else ""
        print(f"{name:32s} ADD(-S) {add:5.1f}%  2D {proj:5.1f}%  depth {100 * np.median(d):+.2f}% "
              f"(abs {100 * np.median(np.abs(d)):.2f}%)  t alone {alone:5.1f}%{acc}")
