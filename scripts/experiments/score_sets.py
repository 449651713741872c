"""Score a trained model on small rendered test sets: 2D projection, ADD(-S), keypoint error (recipe ablations).

usage: .venv/bin/python scripts/experiments/score_sets.py MODEL_DIR SET_DIR [SET_DIR ...] [--pipeline auto|full|two-stage]

Each SET_DIR is a `pvbench render --one-per-image --split test` folder of the model's object.
Prints one JSON line per set: median keypoint error (px, image pixels), % passing
2D projection (< 5 px), ADD(-S) (< 0.1 d), the share with a pose, and seconds per image.
"""
import argparse
import json
import time

import numpy as np

from pvbench.benchmark import metrics
from pvbench.benchmark.evaluate import model_points
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.predict import Predictor


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("sets", nargs="+")
    ap.add_argument("--pipeline", default="auto")
    ap.add_argument("--filter", default=None)
    ap.add_argument("--gt-crop", action="store_true", help="place the second pass's crop from the ground truth (its ceiling)")
    ap.add_argument("--passes", type=int, default=2, help="crop passes (each re-centred on the previous pose; 2: the default)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--split", default="test", help="split of the sets (train: a training set, to measure over-fitting)")
    ap.add_argument("--min-visib", type=float, default=0.0, help="only targets at least this visible")
    ap.add_argument("--max-images", type=int, default=0)
    a = ap.parse_args()
    if a.threads:
        import torch
        torch.set_num_threads(a.threads)
    pred = Predictor(a.model, device="cpu", pipeline=a.pipeline, pixel_filter=a.filter, second_passes=a.passes)
    import pvbench.pvnet.predict as P
    truth = {}
    if a.gt_crop:
        from pvbench.pvnet.crops import projected_diameter

        def placement(mask, valid, keypoints, pose, camera, diameter, scale, to_original=None):
            lab, kp = truth["lab"], truth["kp"]
            return kp[0], projected_diameter(camera.K, diameter, lab.targets[0].T_m2c[2, 3])
        P._crop_placement = placement
    for root in a.sets:
        ds = BopDataset(root, a.split)
        kerr, proj, add, found, secs = [], [], [], [], []
        labels = [lab for lab in ds.labels if lab.targets[0].visib_fract >= a.min_visib]
        for lab in labels[: a.max_images or None]:
            t = lab.targets[0]
            diam = ds.models.info(t.obj_id).diameter
            pts = model_points(ds.models.mesh(t.obj_id).vertices)
            sym = ds.models.info(t.obj_id).symmetric
            s = ds.load(lab, depth=False)
            truth["lab"], truth["kp"] = lab, ds.keypoints_2d(lab, 0, pred.meta.num_keypoints - 1)
            t0 = time.perf_counter()
            p = pred.predict(s.rgb, lab.camera)[0]
            secs.append(time.perf_counter() - t0)
            gt = ds.keypoints_2d(lab, 0, pred.meta.num_keypoints - 1)
            kerr.append(float(np.nanmean(np.linalg.norm(p.keypoints - gt, axis=1))) if np.isfinite(p.keypoints).any() else np.inf)
            R_g, t_g = t.T_m2c[:3, :3], t.T_m2c[:3, 3]
            if p.has_pose:
                proj.append(metrics.proj(p.R, p.t, R_g, t_g, lab.camera.K, pts))
                add.append((metrics.adi if sym else metrics.add)(p.R, p.t, R_g, t_g, pts) / diam)
            else:
                proj.append(np.inf); add.append(np.inf)
            found.append(p.has_pose)
        print(json.dumps({"set": root, "pipeline": pred.pipeline + (" (crop from the truth)" if a.gt_crop else ""),
                          "passes": a.passes, "n": len(kerr), "kp_med_px": round(float(np.median(kerr)), 2),
                          "proj5_pct": round(100 * float(np.mean(np.array(proj) < 5)), 1),
                          "add10_pct": round(100 * float(np.mean(np.array(add) < 0.1)), 1),
                          "pose_pct": round(100 * float(np.mean(found)), 1), "s_per_image": round(float(np.median(secs)), 3)}), flush=True)


if __name__ == "__main__":
    main()
