"""What the rotation-search probes share: run ``Predictor(refine="search")`` once per target and keep every
compared pose (the joint fit's and the fits from the screened hypotheses) with its score parts and its
verdicts against the truth.

Used by ``search_weights.py``, ``search_appearance.py``, ``search_field.py``, ``search_amodal.py`` and
``amodal_probe.py``; not a command of its own.
"""
import numpy as np

from pvbench.benchmark.evaluate import model_points, score
from pvbench.dataset.reader import BopDataset

#: the score parts of a candidate that every probe keeps (``pvbench.pvnet.search``)
PARTS = ("hypothesis", "miss", "extra", "keypoints")


def each_target(root, obj, obj_id, protocols, count, split="test"):
    """``(protocol, dataset, info, model points, label, target index, target, sample)`` for the first ``count``
    targets of ``obj_id`` in each protocol folder ``root/PROTOCOL/obj``."""
    for proto in protocols.split(","):
        ds = BopDataset(f"{root}/{proto}/{obj}", split)
        info, mesh = ds.models.info(obj_id), ds.models.mesh(obj_id)
        pts = model_points(np.asarray(mesh.vertices))
        n = 0
        for lab in ds.labels:
            for ti, t in enumerate(lab.targets):
                if n >= int(count) or t.obj_id != obj_id:
                    continue
                n += 1
                yield proto, ds, info, pts, lab, ti, t, ds.load(lab, depth=False)


def capture_amodal(seen: dict) -> None:
    """Make every :class:`~pvbench.pvnet.predict.Predictor` keep its last crop's amodal mask, in the image's
    pixels, as ``seen["amodal"]`` (bool; a network trained with ``--amodal`` only)."""
    from pvbench.pvnet.crops import warp_labels
    from pvbench.pvnet.predict import Predictor

    original = Predictor._vote_and_solve

    def keep(self, view, *args, **kwargs):
        a = view.outputs.get("amodal")
        if a is not None and view.crop_to_image is not None:
            h, w = view.image_hw
            seen["amodal"] = warp_labels((a.detach().float().cpu().numpy() > 0).astype(np.uint8),
                                         view.crop_to_image, 0, size_wh=(w, h)) > 0
        return original(self, view, *args, **kwargs)

    Predictor._vote_and_solve = keep


def search_targets(predictor, root, obj, protocols, count, split="test", keys=(), extra=None, setup=None):
    """One entry per target of ``obj`` (the first ``count`` of each protocol folder ``root/PROTOCOL/obj``):
    ``protocol``, ``im_id``, ``occlusion`` and ``candidates``, each a dict of :data:`PARTS`, ``keys`` (further
    fields of the search's candidate), ``proj_pass``, ``add_pass``, ``depth_err_rel`` and what
    ``extra(candidate, R, t, sample, label, target_index, prediction, context)`` returns. ``setup(dataset, mesh)``
    gives that ``context`` once per protocol (None without it)."""
    obj_id = predictor.meta.objects[0].id
    targets, contexts = [], {}
    for proto, ds, info, pts, lab, ti, t, sample in each_target(root, obj, obj_id, protocols, count, split):
        if proto not in contexts:
            contexts[proto] = setup(ds, ds.models.mesh(obj_id)) if setup else None
        pred = {q.obj_id: q for q in predictor.predict(sample.rgb, lab.camera)}[obj_id]
        cands = []
        if pred.refinement is not None and pred.refinement.get("candidates"):
            for c in pred.refinement["candidates"]:
                R, tt = np.array(c["R"]), np.array(c["t"])
                s = score(R, tt, t.T_m2c, lab.camera.K, pts, info.diameter, info.symmetric)
                cands.append({k: c[k] for k in (*PARTS, *keys)}
                             | {"proj_pass": bool(s["proj_pass"]), "add_pass": bool(s["add_pass"]),
                                "depth_err_rel": float(s["depth_err_rel"])}
                             | (extra(c, R, tt, sample, lab, ti, pred, contexts[proto]) if extra else {}))
        targets.append({"protocol": proto, "im_id": int(lab.im_id), "occlusion": 1.0 - float(t.visib_fract),
                        "candidates": cands})
    return targets
