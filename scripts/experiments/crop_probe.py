"""Probe: object-normalised crops for training and a two-stage inference (docs/results.md).

usage (from the repository root, after rendering the sets named in main()):
  .venv/bin/python scripts/experiments/crop_probe.py NAME [key=value ...]
  keys: crop=96 obj=0.55 steps=3000 batch=16 lr=2e-3 width=0.5 ema=0 jit=0.8:1.25 s1=0.5 threads=2

  pvbench render --objects duck --occlusion 0:0.6 --split train --count 1600 --out workspace/exp/duck-train --workers 2
  pvbench render --objects duck --occlusion 0 --one-per-image --seed 1009 --split test --count 40 --out workspace/exp/duck-lm
  pvbench render --objects duck --occlusion 0.2:0.7 --occluders objects --one-per-image --seed 2009 --split test \
      --count 40 --out workspace/exp/duck-lmo
"""
import json, math, sys, time
from pathlib import Path

import cv2
import numpy as np
import torch


ARGS = dict(a.split("=", 1) for a in sys.argv[2:])
NAME = sys.argv[1]
C = int(ARGS.get("crop", 96)); OBJ = float(ARGS.get("obj", 0.55)); STEPS = int(ARGS.get("steps", 3000))
BATCH = int(ARGS.get("batch", 16)); LR = float(ARGS.get("lr", 2e-3)); WIDTH = float(ARGS.get("width", 0.5))
EMA = float(ARGS.get("ema", 0)); JIT = tuple(float(v) for v in ARGS.get("jit", "0.8:1.25").split(":"))
STAGE1_SCALE = float(ARGS.get("s1", 0.5)); THREADS = int(ARGS.get("threads", 2)); VARIANT = ARGS.get("variant", "pvnet")

from pvbench.benchmark import metrics
from pvbench.dataset.reader import BopDataset
from pvbench.pvnet.data import IMAGENET_MEAN, IMAGENET_STD, batch_vector_field
from pvbench.pvnet.losses import seg_loss, vector_loss
from pvbench.pvnet.pnp import solve_pnp
from pvbench.pvnet.registry import create_model
from pvbench.pvnet.voting import VotingConfig, vote_keypoints

torch.set_num_threads(THREADS)
OUT = Path("workspace/exp/runs") / NAME
OUT.mkdir(parents=True, exist_ok=True)
MEAN = np.array(IMAGENET_MEAN, np.float32) * 255
STD = np.array(IMAGENET_STD, np.float32) * 255


def crop_affine(centre, size, scale_mult, angle, shift):
    """2x3 map full-res px -> crop px: the object's keypoint extent -> OBJ*C*scale_mult."""
    s = OBJ * C * scale_mult / max(size, 1.0)
    a = math.radians(angle)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) * s
    t = np.array([(C - 1) / 2, (C - 1) / 2]) + shift - R @ centre
    return np.concatenate([R, t[:, None]], axis=1), s


def warp(rgb, m, s):
    # pre-shrink with INTER_AREA so the warp does not alias
    if s < 0.8:
        f = s
        small = cv2.resize(rgb, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        # full px x -> small px (x + 0.5) f - 0.5
        pre = np.array([[f, 0, 0.5 * f - 0.5], [0, f, 0.5 * f - 0.5]])
        pre3 = np.vstack([pre, [0, 0, 1]])
        m2 = m @ np.linalg.inv(pre3)
        return cv2.warpAffine(small, m2, (C, C), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(MEAN.tolist()))
    return cv2.warpAffine(rgb, m, (C, C), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(MEAN.tolist()))


def extent(kp):
    return float(max(np.ptp(kp[1:, 0]), np.ptp(kp[1:, 1])))


class Train:
    def __init__(self, root):
        ds = BopDataset(root, "train")
        self.items = []
        for lab in ds.labels:
            for g, t in enumerate(lab.targets):
                if t.obj_id == 9 and t.px_count_visib >= 200:
                    s = ds.load(lab, depth=False)
                    kp = ds.keypoints_2d(lab, g, 8)
                    self.items.append((s.rgb, s.masks_visib[g].astype(np.uint8), kp))
        print("train items", len(self.items), flush=True)

    def sample(self, rng):
        rgb, mask, kp = self.items[rng.integers(len(self.items))]
        size = extent(kp)
        m, s = crop_affine(kp[0], size, rng.uniform(*JIT), rng.uniform(-30, 30), rng.uniform(-0.15 * C, 0.15 * C, 2))
        img = warp(rgb, m, s).astype(np.float32)
        lab = cv2.warpAffine(mask, m, (C, C), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        k2 = kp @ m[:, :2].T + m[:, 2]
        if rng.random() < 0.5:
            img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.0)))
        mu = img.mean()
        img = np.clip(((img - mu) * rng.uniform(0.9, 1.1) + mu) * rng.uniform(0.9, 1.1), 0, 255)
        return (img - MEAN) / STD, lab, k2

    def batch(self, rng, n):
        xs, ms, ks = zip(*(self.sample(rng) for _ in range(n)))
        x = torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
        return x, torch.from_numpy(np.stack(ms)).bool(), torch.from_numpy(np.stack(ks)).float()


def run_net(net, img):
    x = torch.from_numpy(((img.astype(np.float32) - MEAN) / STD)).permute(2, 0, 1)[None].contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        out = net(x)
    return {k: v[0].float() for k, v in out.items()}


def votes_of(out, gen_seed=0):
    mask = out["seg"][1] > out["seg"][0]
    gen = torch.Generator().manual_seed(gen_seed)
    return vote_keypoints(mask, out["vertex"], None, VotingConfig(), gen), mask


def to_full(pts, m):
    inv = cv2.invertAffineTransform(m)
    return pts @ inv[:, :2].T + inv[:, 2]


def evaluate(net, root, tag, two_stage):
    ds = BopDataset(root, "test")
    from pvbench.benchmark.evaluate import model_points
    mesh_pts = model_points(ds.models.mesh(9).vertices)
    kp3 = ds.models.keypoints(9, 8)
    diam = ds.models.info(9).diameter
    res = []
    for lab in ds.labels:
        t = lab.targets[0]
        s_ = ds.load(lab, depth=False)
        kp_gt = ds.keypoints_2d(lab, 0, 8)
        if two_stage:
            # stage 1: the whole image at STAGE1_SCALE, crop-free
            h, w = s_.rgb.shape[:2]
            small = cv2.resize(s_.rgb, (int(round(w * STAGE1_SCALE)), int(round(h * STAGE1_SCALE))), interpolation=cv2.INTER_AREA)
            ph, pw = (-small.shape[0]) % 8, (-small.shape[1]) % 8
            small = cv2.copyMakeBorder(small, 0, ph, 0, pw, cv2.BORDER_CONSTANT, value=MEAN.tolist())
            o1 = run_net(net, small)
            v1, _ = votes_of(o1)
            k1 = (v1.mean.numpy() + 0.5) / STAGE1_SCALE - 0.5
            if not np.all(np.isfinite(k1[v1.valid.numpy()])) or v1.valid.sum() < 5:
                res.append(dict(ok=False, kp=np.inf, proj=np.inf, add=np.inf)); continue
            ok1 = v1.valid.numpy()
            centre, size = k1[0] if ok1[0] else k1[ok1].mean(0), extent(np.vstack([k1[:1], k1[ok1]]))
        else:
            centre, size = kp_gt[0], extent(kp_gt)
        m, s = crop_affine(centre, size, 1.0, 0.0, np.zeros(2))
        out = run_net(net, warp(s_.rgb, m, s))
        v, mask = votes_of(out)
        kps = to_full(v.mean.numpy().astype(np.float64), m)
        cov = v.cov.numpy().astype(np.float64) / s ** 2
        pose = solve_pnp(kp3, kps, lab.camera.K, cov=cov, valid=v.valid.numpy())
        kerr = float(np.nanmean(np.linalg.norm(kps - kp_gt, axis=1)))
        R_g, t_g = t.T_m2c[:3, :3], t.T_m2c[:3, 3]
        if pose.R is not None:
            P = mesh_pts
            pe = metrics.proj(pose.R, pose.t, R_g, t_g, lab.camera.K, P)
            ae = metrics.add(pose.R, pose.t, R_g, t_g, P)
        else:
            pe = ae = np.inf
        res.append(dict(ok=bool(pose.ok), kp=kerr, proj=pe, add=ae))
    kp = np.array([r["kp"] for r in res]); pr = np.array([r["proj"] for r in res]); ad = np.array([r["add"] for r in res])
    summ = dict(tag=tag, n=len(res), kp_med=float(np.median(kp)), proj5=float((pr < 5).mean() * 100), add10=float((ad < 0.1 * diam).mean() * 100),
                pose_ok=float(np.mean([r["ok"] for r in res]) * 100))
    print(json.dumps(summ), flush=True)
    return summ


def main():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    data = Train("workspace/exp/duck-train")
    net = create_model(VARIANT, width=WIDTH, num_keypoints=9).to(memory_format=torch.channels_last)
    ema = None
    if EMA > 0:
        ema = torch.optim.swa_utils.AveragedModel(net, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(EMA), use_buffers=True)
    opt = torch.optim.Adam(net.parameters(), lr=LR)
    t0 = time.time(); log = []
    for step in range(STEPS):
        lr = LR * 0.5 * (1 + math.cos(math.pi * step / STEPS))
        for g in opt.param_groups:
            g["lr"] = lr
        x, mask, kp = data.batch(rng, BATCH)
        vert = batch_vector_field(mask, kp, 1)
        net.train()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(x)
        out = {k: v.float() for k, v in out.items()}
        lv = vector_loss(out["vertex"], vert, mask) / 18
        ls = seg_loss(out["seg"], mask)
        loss = lv + ls
        opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
        if ema is not None:
            ema.update_parameters(net)
        log.append((float(lv.detach()) * 18, float(ls.detach())))
        if (step + 1) % 200 == 0:
            a = np.mean(log[-200:], axis=0)
            print(f"step {step+1} vec {a[0]:.3f} seg {a[1]:.4f} {(step+1)*BATCH/(time.time()-t0):.0f} img/s", flush=True)
    train_s = time.time() - t0
    model = ema.module if ema is not None else net
    model.eval()
    torch.save(model.state_dict(), OUT / "model.pt")
    summ = dict(name=NAME, args=ARGS, train_s=train_s, vec_final=float(np.mean(log[-100:], axis=0)[0]))
    for root, tag in (("workspace/exp/duck-lm", "lm"), ("workspace/exp/duck-lmo", "lmo")):
        summ[tag + "-gtcrop"] = evaluate(model, root, tag + "-gtcrop", False)
        summ[tag + "-2stage"] = evaluate(model, root, tag + "-2stage", True)
    (OUT / "summary.json").write_text(json.dumps(summ, indent=1))


if __name__ == "__main__":
    main()
