"""What the rotation-search probes share: run ``Predictor(refine="search")`` once per target and keep every
compared pose (the joint fit's and the fits from the screened hypotheses) with its score parts and its
verdicts against the truth.

Used by ``search_weights.py``, ``search_appearance.py`` and ``search_field.py``; not a command of its own.
"""
import numpy as np

from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset

#: the score parts of a candidate that every probe keeps (``pvbench.pvnet.search``)
PARTS = ("hypothesis", "miss", "extra", "keypoints")


def search_targets(predictor, root, obj, protocols, count, split="test", keys=(), extra=None, setup=None):
    """One entry per target of ``obj`` (the first ``count`` of each protocol folder ``root/PROTOCOL/obj``):
    ``protocol``, ``im_id``, ``occlusion`` and ``candidates``, each a dict of :data:`PARTS`, ``keys`` (further
    fields of the search's candidate), ``proj_pass``, ``add_pass``, ``depth_err_rel`` and what
    ``extra(candidate, R, t, sample, label, target_index, prediction, context)`` returns. ``setup(dataset, mesh)``
    gives that ``context`` once per protocol (None without it)."""
    obj_id = predictor.meta.objects[0].id
    targets = []
    for proto in protocols.split(","):
        ds = BopDataset(f"{root}/{proto}/{obj}", split)
        info, mesh = ds.models.info(obj_id), ds.models.mesh(obj_id)
        pts = model_points(np.asarray(mesh.vertices))
        context = setup(ds, mesh) if setup else None
        n = 0
        for lab in ds.labels:
            for ti, t in enumerate(lab.targets):
                if n >= int(count) or t.obj_id != obj_id:
                    continue
                n += 1
                sample = ds.load(lab, depth=False)
                pred = {q.obj_id: q for q in predictor.predict(sample.rgb, lab.camera)}[obj_id]
                cands = []
                if pred.refinement is not None and pred.refinement.get("candidates"):
                    for c in pred.refinement["candidates"]:
                        R, tt = np.array(c["R"]), np.array(c["t"])
                        s = score(R, tt, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
                        cands.append({k: c[k] for k in (*PARTS, *keys)}
                                     | {"proj_pass": bool(s["proj_pass"]), "add_pass": bool(s["add_pass"]),
                                        "depth_err_rel": float(s["depth_err_rel"])}
                                     | (extra(c, R, tt, sample, lab, ti, pred, context) if extra else {}))
                targets.append({"protocol": proto, "im_id": int(lab.im_id), "occlusion": 1.0 - float(t.visib_fract),
                                "candidates": cands})
    return targets
