"""Probe: does the image's colour tell the rotation search's candidates apart where the mask cannot?

The search's choice (``pvbench.pvnet.search``) scores each candidate pose by the predicted mask alone. Under
occlusion the passing and the chosen candidates often differ by a few thousandths of that score. This probe
runs ``Predictor(refine="search")`` once per target, keeps every compared pose with its mask-score parts,
and adds appearance terms computed in the image: the model's vertex colours splatted at the candidate pose
(surface points, nearest point per pixel) and compared with the image over the predicted mask's pixels that
the candidate covers:

* ``chroma``: mean absolute difference of chromaticity (r, g) = (R, G) / (R + G + B), pixels whose model and
  image colour are both brighter than 10% (shading-invariant under white light);
* ``grey``: 1 - the correlation of grey levels (model against image) over the same pixels (where the dark
  and bright parts of the object fall);
* ``covered``: the number of compared pixels.

Then, for a grid of appearance weights added to the default choice score, prints the 2D-projection and
ADD(-S) rates of the chosen poses, as ``search_weights.py`` does for the mask weights, and writes the
candidates to OUT.json (re-read instead of re-run when OUT.json exists).

usage: .venv/bin/python scripts/experiments/search_appearance.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT OUT.json
"""
import json
import os
import sys

import numpy as np

model, root, obj, protocols, count, out = sys.argv[1:7]


def colour_points(vertices, faces, colors, n, seed=0):
    """(n, 3) points over the surface (area-weighted) and their interpolated vertex colours (0-1)."""
    from pvbench.pvnet.joint import surface_samples

    V, F, C = np.asarray(vertices, np.float64), np.asarray(faces, np.int64), np.asarray(colors, np.float64) / 255
    pick, u, v = surface_samples(V, F, n, seed)
    w = np.stack([1 - u - v, u, v], 1)
    P = np.einsum("nk,nkd->nd", w, V[F[pick]])
    col = np.einsum("nk,nkd->nd", w, C[F[pick]])
    return P, col


def splat_colours(K, R, t, P, col, width, height):
    """(h, w, 3) colour of the nearest point per pixel, NaN where no point lands."""
    X = P @ R.T + t
    front = X[:, 2] > 1e-6
    X, c = X[front], col[front]
    uv = np.rint((X @ K.T)[:, :2] / X[:, 2:3]).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    uv, z, c = uv[ok], X[ok, 2], c[ok]
    pix = uv[:, 1] * width + uv[:, 0]
    order = np.lexsort((z, pix))                     # by pixel, nearest first
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
    img = np.full((height * width, 3), np.nan)
    img[pix[first]] = c[first]
    return img.reshape(height, width, 3)


def appearance(rgb, mask, K, R, t, P, col):
    h, w = mask.shape
    model_c = splat_colours(K, R, t, P, col, w, h)
    use = mask & np.isfinite(model_c[..., 0])
    if use.sum() < 20:
        return float("nan"), float("nan"), int(use.sum())
    a, b = model_c[use], rgb[use].astype(np.float64) / 255
    bright = (a.sum(1) > 0.3) & (b.sum(1) > 0.3)
    chroma = float("nan")
    if bright.sum():
        chroma = float(np.abs(a[bright, :2] / a[bright].sum(1, keepdims=True)
                              - b[bright, :2] / b[bright].sum(1, keepdims=True)).sum(1).mean())
    ga, gb = a.mean(1), b.mean(1)
    grey = float(1 - np.corrcoef(ga, gb)[0, 1]) if ga.std() > 1e-6 and gb.std() > 1e-6 else 1.0
    return chroma, grey, int(use.sum())


if os.path.exists(out):
    targets = json.load(open(out))
else:
    import torch

    from pvbench.pvnet.predict import Predictor
    from search_probe import search_targets

    def colours(c, R, tt, sample, lab, ti, pred, context):
        P, col = context
        true_mask = sample.masks_visib[ti] if sample.masks_visib else None
        chroma, grey, covered = appearance(sample.rgb, pred.mask, lab.camera.K, R, tt, P, col)
        tc = appearance(sample.rgb, true_mask, lab.camera.K, R, tt, P, col) if true_mask is not None \
            else (float("nan"),) * 3
        return {"chroma": chroma, "grey": grey, "covered": covered, "chroma_true_mask": tc[0], "grey_true_mask": tc[1]}

    torch.set_num_threads(2)
    predictor = Predictor(model, device="cpu", refine="search")
    targets = search_targets(predictor, root, obj, protocols, count, extra=colours,
                             setup=lambda ds, mesh: colour_points(mesh.vertices, mesh.faces, mesh.colors, 60000))
    json.dump(targets, open(out, "w"))


def pick(cands, a, b, c, d, suffix=""):
    def s(x):
        extra = (c * x["chroma" + suffix] if c else 0.0) + (d * x["grey" + suffix] if d else 0.0)
        return x["miss"] + a * x["extra"] + b * np.log1p(x["keypoints"]) + (extra if np.isfinite(extra) else 9.0)
    return min(cands, key=s)


print(f"{'chroma_w':>9} {'grey_w':>7} " + " ".join(f"{p:>16}" for p in protocols.split(","))
      + "   (predicted mask | true mask)")
for c in (0.0, 0.1, 0.3, 1.0, 3.0):
    for d in (0.0, 0.03, 0.1, 0.3):
        cells = []
        for proto in protocols.split(","):
            ts = [t for t in targets if t["protocol"] == proto and t["candidates"]]
            for suffix in ("", "_true_mask"):
                picks = [pick(t["candidates"], 1.0, 0.01, c, d, suffix) for t in ts]
                cells.append(f"{100 * np.mean([p['proj_pass'] for p in picks]):5.1f} / "
                             f"{100 * np.mean([p['add_pass'] for p in picks]):5.1f}")
        print(f"{c:>9g} {d:>7g} " + "  ".join(cells))
for proto in protocols.split(","):
    ts = [t for t in targets if t["protocol"] == proto]
    print(f"{proto}: any candidate passing 2D projection: "
          f"{100 * np.mean([any(c['proj_pass'] for c in t['candidates']) for t in ts]):.1f}%")
