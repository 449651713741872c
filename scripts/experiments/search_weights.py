"""Probe: the rotation search's choice weights (``SearchConfig.extra_weight``, ``keypoint_weight``) on one
model's targets.

Runs ``Predictor(refine="search")`` once per target, keeps every compared pose (the joint fit's and the fits
from the screened hypotheses, with their score parts: the mask outside the silhouette, the silhouette outside
the mask, the keypoint term), and then, for each pair of weights on a grid, counts the targets whose chosen
pose passes the 2D-projection test (5 px) and ADD(-S) (0.1 d). The screen itself is not re-run, so the grid
varies only the choice among the same candidates. Also prints how many targets have any passing candidate
(the best a choice could do) and writes the candidates to OUT.json.

usage: .venv/bin/python scripts/experiments/search_weights.py MODEL_DIR PROTOCOLS_DIR OBJECT PROTOCOLS COUNT OUT.json \\
           [STARTS [SPLIT [HIDDEN_WEIGHT]]]
   e.g. .venv/bin/python scripts/experiments/search_weights.py workspace/exp-jitter/models/jitter-0.85-1.2 \\
            workspace/exp-jitter/protocols duck lm,lmo 60 workspace/search-duck.json
STARTS: the hypotheses that start a joint fit (``SearchConfig.starts``, default 3); SPLIT: the datasets' split
(test); HIDDEN_WEIGHT: ``JointConfig.hidden_keypoint_weight`` (default 1: the keypoints off the mask weigh as
the others). A "protocol" is a folder PROTOCOLS_DIR/PROTOCOL/OBJECT, so any BOP folder of that shape works, e.g. a
validation set rendered apart from the benchmark's.
"""
import json
import sys

import numpy as np
import torch

from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.joint import JointConfig
from pvbench.pvnet.search import SearchConfig
from search_probe import search_targets

torch.set_num_threads(2)
model, root, obj, protocols, count, out = sys.argv[1:7]
starts = int(sys.argv[7]) if len(sys.argv) > 7 else SearchConfig().starts
split = sys.argv[8] if len(sys.argv) > 8 else "test"
hidden = float(sys.argv[9]) if len(sys.argv) > 9 else 1.0
predictor = Predictor(model, device="cpu", refine="search", search=SearchConfig(starts=starts),
                      joint=JointConfig(hidden_keypoint_weight=hidden))
targets = search_targets(predictor, root, obj, protocols, count, split)
json.dump(targets, open(out, "w"))


def chosen(cands, a, b):
    return min(cands, key=lambda c: c["miss"] + a * c["extra"] + b * np.log1p(c["keypoints"]))


print(f"{'extra_weight':>12} {'keypoint_weight':>15} " + " ".join(f"{p:>16}" for p in protocols.split(",")))
rows = [("joint fit's pose", None, None)] + [(None, a, b) for a in (0.0, 0.3, 1.0, 3.0) for b in (0.0, 0.01, 0.05, 0.2)]
for label, a, b in rows:
    cells = []
    for proto in protocols.split(","):
        ts = [t for t in targets if t["protocol"] == proto]
        picks = [(t["candidates"][0] if label else chosen(t["candidates"], a, b)) if t["candidates"] else None
                 for t in ts]
        proj = 100 * np.mean([bool(c and c["proj_pass"]) for c in picks])
        add = 100 * np.mean([bool(c and c["add_pass"]) for c in picks])
        cells.append(f"{proj:5.1f} / {add:5.1f}  ")
    head = f"{label:>28}" if label else f"{a:>12g} {b:>15g}"
    print(f"{head} " + " ".join(f"{c:>16}" for c in cells))
best = []
for proto in protocols.split(","):
    ts = [t for t in targets if t["protocol"] == proto]
    best.append(f"{proto}: {100 * np.mean([any(c['proj_pass'] for c in t['candidates']) for t in ts]):.1f}% 2D projection")
print("any candidate passing:", ", ".join(best))
defaults = SearchConfig()
depth = [chosen(t["candidates"], defaults.extra_weight, defaults.keypoint_weight)["depth_err_rel"]
         for t in targets if t["candidates"]]
print(f"the default choice's depth error (estimated over true depth - 1): median {100 * np.median(depth):+.1f}%, "
      f"too far for {100 * np.mean(np.array(depth) > 0):.0f}% of the targets")
