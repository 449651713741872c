"""Probe: does the network's vector field tell the rotation search's candidates apart?

For every target, ``Predictor(refine="search")`` is run once and each compared pose (the joint fit's and the
fits from the screened hypotheses) is also scored by how well the predicted vector field agrees with it: at
every pixel of the predicted mask and for every keypoint, the angle between the pixel's predicted direction and
the direction to where the candidate pose projects that keypoint. Three agreement terms per candidate:

* ``inl99``: the share of (pixel, keypoint) pairs within acos(0.99) = 8.1 degrees (PVNet's inlier test),
* ``inl95``: the same within acos(0.95) = 18.2 degrees,
* ``angle``: the mean angle in degrees, each pair's clipped at 30.

Unlike the voted keypoints, this needs no intersection of rays, so a keypoint the mask does not hold is not
pulled inwards; but where the field itself points at a wrong pose it prefers that pose too. The replay adds
``c * (1 - inl)`` (or ``c * angle / 30``) to the search's own choice (``miss + extra_weight * extra +
keypoint_weight * log(1 + keypoints)``, the defaults) for a grid of ``c``, and also ranks by the field alone.
The screen is not re-run: the grid varies only the choice among the same candidates.

usage: .venv/bin/python scripts/experiments/search_field.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT OUT.json
   e.g. .venv/bin/python scripts/experiments/search_field.py workspace/cpu-benchmark/models/pvnet-duck-cpu-seed1 \\
            workspace/exp-search-val/protocols duck lmo-val 60 workspace/exp-search-val/seed1-field.json
A "protocol" is a folder PROTOCOLS_DIR/PROTOCOL/OBJECT (any BOP folder of that shape).
"""
import json
import sys

import numpy as np
import torch

import pvbench.pvnet.predict as predict_module
from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.search import SearchConfig
from search_probe import search_targets

torch.set_num_threads(2)
model, root, obj, protocols, count, out = sys.argv[1:7]
stash = {}
_vote_and_solve = Predictor._vote_and_solve
_search_pose = predict_module.search_pose


def keep_field(self, view, *args, **kwargs):
    stash["vertex"] = view.outputs["vertex"].detach().float().cpu().numpy()
    return _vote_and_solve(self, view, *args, **kwargs)


def agreement(R, t, Kv, M, V, X):
    """(inl99, inl95, angle): the field's agreement with pose (R, t) over the mask pixels (module docstring)."""
    ys, xs = np.nonzero(M)
    if xs.size == 0:
        return 0.0, 0.0, 30.0
    p = (X @ R.T + t) @ Kv.T
    p = p[:, :2] / p[:, 2:3]                                     # keypoints in the view's pixels, (k, 2)
    k = X.shape[0]
    v = V.reshape(k, 2, *M.shape)[:, :, ys, xs]                  # (k, 2, n)
    d = p[:, :, None] - np.stack([xs, ys])[None].astype(np.float64)
    cos = (v * d).sum(1) / (np.linalg.norm(v, axis=1) * np.linalg.norm(d, axis=1) + 1e-12)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return float((cos > 0.99).mean()), float((cos > 0.95).mean()), float(np.minimum(ang, 30.0).mean())


def search_with_field(joint, joint_ms, K, image_to_view, logit, vertices, faces, keypoints_3d, *args, **kwargs):
    fit = _search_pose(joint, joint_ms, K, image_to_view, logit, vertices, faces, keypoints_3d, *args, **kwargs)
    Kv = np.vstack([np.asarray(image_to_view, np.float64), [0.0, 0.0, 1.0]]) @ np.asarray(K, np.float64)
    lg = logit.numpy() if isinstance(logit, torch.Tensor) else np.asarray(logit)
    M = lg > 0
    X = np.asarray(keypoints_3d, np.float64)
    for c in fit.candidates:
        c["inl99"], c["inl95"], c["angle"] = agreement(np.array(c["R"]), np.array(c["t"]), Kv, M, stash["vertex"], X)
    return fit


Predictor._vote_and_solve = keep_field
predict_module.search_pose = search_with_field
predictor = Predictor(model, device="cpu", refine="search")
targets = search_targets(predictor, root, obj, protocols, count, keys=("inl99", "inl95", "angle"))
json.dump(targets, open(out, "w"))

d = SearchConfig()


def base(c):
    return c["miss"] + d.extra_weight * c["extra"] + d.keypoint_weight * np.log1p(c["keypoints"])


terms = {"inl99": lambda c: 1.0 - c["inl99"], "inl95": lambda c: 1.0 - c["inl95"], "angle": lambda c: c["angle"] / 30}
print(f"{'term':>8} {'weight':>8} " + " ".join(f"{p:>16}" for p in protocols.split(",")))
rows = [("default", 0.0, None)] + [(name, w, f) for name, f in terms.items() for w in (0.1, 0.3, 1.0, 3.0, "alone")]
for name, w, f in rows:
    cells = []
    for proto in protocols.split(","):
        ts = [t for t in targets if t["protocol"] == proto and t["candidates"]]
        if f is None:
            picks = [min(t["candidates"], key=base) for t in ts]
        elif w == "alone":
            picks = [min(t["candidates"], key=f) for t in ts]
        else:
            picks = [min(t["candidates"], key=lambda c: base(c) + w * f(c)) for t in ts]
        n_all = sum(t["protocol"] == proto for t in targets)
        cells.append(f"{100 * sum(c['proj_pass'] for c in picks) / n_all:5.1f} / "
                     f"{100 * sum(c['add_pass'] for c in picks) / n_all:5.1f}  ")
    print(f"{name:>8} {str(w):>8} " + " ".join(f"{c:>16}" for c in cells))
for proto in protocols.split(","):
    ts = [t for t in targets if t["protocol"] == proto]
    mixed = [t for t in ts if any(c["proj_pass"] for c in t["candidates"]) and not all(c["proj_pass"] for c in t["candidates"])]
    firsts = {name: sum(min(t["candidates"], key=f)["proj_pass"] for t in mixed) for name, f in terms.items()}
    firsts["default"] = sum(min(t["candidates"], key=base)["proj_pass"] for t in mixed)
    print(f"{proto}: any candidate passing {100 * np.mean([any(c['proj_pass'] for c in t['candidates']) for t in ts]):.1f}%;"
          f" of the {len(mixed)} targets with passing and failing candidates, a passing one first by: "
          + ", ".join(f"{k} {v}" for k, v in firsts.items()))
