"""Probe: where the voted keypoints' errors point, and PnP that trusts keypoints outside the mask less.

Per protocol: each keypoint's error split into its radial part (along the
direction from the true visible mask's centroid to the true keypoint; negative:
pulled towards the visible pixels) and its tangential part, for keypoints
inside and outside the true visible mask; then the same votes solved again
with the keypoints outside the predicted mask left out (when five remain), with
their covariances inflated 4x and 16x, and with those outside the true mask
left out.

usage: .venv/bin/python scripts/experiments/keypoint_bias.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS
"""
import sys
import numpy as np
import torch
from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.pnp import solve_pnp
torch.set_num_threads(1)
model, root, obj = sys.argv[1], sys.argv[2], sys.argv[3]
protos = sys.argv[4].split(",")
p = Predictor(model, device="cpu")
for proto in protos:
    ds = BopDataset(f"{root}/{proto}/{obj}", "test")
    rad_in, rad_out, tan_in, tan_out, scales = [], [], [], [], []
    res = {k: [] for k in ("base", "drop_out", "inflate4", "inflate16", "gtmask_drop")}
    nout = []
    for lab in ds.labels:
        s = ds.load(lab, depth=False)
        for gt_id, t in enumerate(lab.targets):
            info = ds.models.info(t.obj_id)
            pts = model_points(np.asarray(ds.models.mesh(t.obj_id).vertices, np.float64))
            pred = {q.obj_id: q for q in p.predict(s.rgb, lab.camera)}[t.obj_id]
            gt2d = ds.keypoints_2d(lab, gt_id, len(pred.keypoints) - 1)
            vis = s.masks_visib[gt_id]
            ys, xs = np.nonzero(vis)
            c = np.array([xs.mean(), ys.mean()])
            pm = pred.mask
            def inside(m, q):
                x, y = int(round(q[0])), int(round(q[1]))
                return 0 <= x < m.shape[1] and 0 <= y < m.shape[0] and bool(m[y, x])
            kin_gt = np.array([inside(vis, q) for q in gt2d])
            kin_pred = np.array([inside(pm, q) if np.all(np.isfinite(q)) else False for q in pred.keypoints])
            nout.append((~kin_pred).sum())
            e = pred.keypoints - gt2d
            for k in range(len(gt2d)):
                d = gt2d[k] - c
                n = np.linalg.norm(d)
                if n < 1 or not np.all(np.isfinite(e[k])):
                    continue
                u = d / n
                r, tg = float(e[k] @ u), float(abs(e[k] @ np.array([-u[1], u[0]])))
                (rad_in if kin_gt[k] else rad_out).append(r)
                (tan_in if kin_gt[k] else tan_out).append(tg)
            cen = gt2d[0]
            a, b = pred.keypoints[1:] - cen, gt2d[1:] - cen
            ok = np.all(np.isfinite(a), axis=1)
            if ok.any() and np.isfinite(cen).all():
                scales.append(float((a[ok] * b[ok]).sum() / (b[ok] ** 2).sum()))
            kp3d = p.keypoints_3d[t.obj_id]
            def solve(cov, valid):
                pose = solve_pnp(kp3d, pred.keypoints, lab.camera.K, cov=cov, valid=valid, method="uncertainty", config=p.pnp)
                return score(pose.R, pose.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
            valid = np.all(np.isfinite(pred.keypoints), axis=1)
            res["base"].append(score(pred.R, pred.t, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric))
            v2 = valid & kin_pred
            res["drop_out"].append(solve(pred.covariances, v2 if v2.sum() >= 5 else valid))
            for f in (4, 16):
                cv = pred.covariances.copy()
                cv[~kin_pred] *= f
                res[f"inflate{f}"].append(solve(cv, valid))
            v3 = valid & kin_gt
            res["gtmask_drop"].append(solve(pred.covariances, v3 if v3.sum() >= 5 else valid))
    print(f"== {proto}: targets {len(res['base'])}; keypoints outside the predicted mask per target: mean {np.mean(nout):.2f}")
    print(f"radial error px (+ outward): inside median {np.median(rad_in):+.2f} (n={len(rad_in)}), outside median {np.median(rad_out):+.2f} (n={len(rad_out)})")
    print(f"tangential |error| px: inside {np.median(tan_in):.2f}, outside {np.median(tan_out):.2f}")
    print(f"constellation scale about the centre: median {np.median(scales):.4f}")
    for k, v in res.items():
        print(f"  {k:12s} ADD {100*np.mean([x['add_pass'] for x in v]):5.1f}  2D {100*np.mean([x['proj_pass'] for x in v]):5.1f}  "
              f"depth med {100*np.nanmedian([x['depth_err_rel'] for x in v]):+.2f}%  |depth| {100*np.nanmedian(np.abs([x['depth_err_rel'] for x in v])):.2f}%")
