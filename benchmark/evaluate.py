"""Scoring predictors on a dataset: one row per (method, target) with every error.

The oracle runs the same voting and PnP on the ground-truth visible mask and
vector field at full resolution: the upper bound of what a network could reach
with perfect outputs. Model points for ADD / ADD-S are up to
:data:`MAX_MODEL_POINTS` mesh vertices, evenly spaced in vertex order
(deterministic). "No pose" is a miss on every metric.

Times per image: ``net_ms`` (the network), ``vote_ms``, ``pnp_ms`` and
``other_ms`` (image loading, pre-processing and the metrics), so that the
share of everything outside the network can be reported; ``time_s`` is the
method's wall time on the image (one prediction of the network, or the
oracle's runs on every target of the object), the same on each of its rows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from pvbench import __version__
from pvbench.benchmark import metrics
from pvbench.benchmark.results import RESULTS_FORMAT, format_vector
from pvbench.dataset.atomic import atomic_write_bytes
from pvbench.dataset.reader import BopDataset
from pvbench.draw import BLUE, GREEN, draw_box
from pvbench.progress import Progress
from pvbench.pvnet.crops import projected_diameter
from pvbench.workspace import overlays_dir

MAX_MODEL_POINTS = 2000


def model_points(vertices: np.ndarray) -> np.ndarray:
    """At most :data:`MAX_MODEL_POINTS` of ``vertices`` (N, 3), evenly spaced."""
    if len(vertices) <= MAX_MODEL_POINTS:
        return vertices
    return vertices[np.linspace(0, len(vertices) - 1, MAX_MODEL_POINTS).round().astype(int)]


def score(R_e, t_e, T_g: np.ndarray, K: np.ndarray, pts: np.ndarray, diameter: float, symmetric: bool) -> dict:
    """Every error and pass flag of one estimate (``R_e`` None: no pose)."""
    if R_e is None:
        return {"pose_found": False, "add_m": np.nan, "adds_m": np.nan, "addss_m": np.nan, "proj_px": np.nan,
                "re_deg": np.nan, "te_m": np.nan, "add_pass": False, "proj_pass": False, "cm5deg_pass": False,
                "depth_err_rel": np.nan, "addss_true_t_m": np.nan, "addss_true_r_m": np.nan}
    R_g, t_g = T_g[:3, :3], T_g[:3, 3]
    e_add = metrics.add(R_e, t_e, R_g, t_g, pts)
    e_adi = metrics.adi(R_e, t_e, R_g, t_g, pts)
    e = e_adi if symmetric else e_add
    p = metrics.proj(R_e, t_e, R_g, t_g, K, pts)
    r, t = metrics.re(R_e, R_g), metrics.te(t_e, t_g)
    scored = metrics.adi if symmetric else metrics.add
    return {"pose_found": True, "add_m": e_add, "adds_m": e_adi, "addss_m": e, "proj_px": p, "re_deg": r, "te_m": t,
            "add_pass": metrics.add_pass(e, diameter), "proj_pass": metrics.proj_pass(p), "cm5deg_pass": metrics.cm_deg_pass(t, r),
            # where the error lies: each half of the estimate alone, the other half true
            "depth_err_rel": float((np.asarray(t_e, np.float64)[2] - t_g[2]) / t_g[2]),
            "addss_true_t_m": scored(R_e, t_g, R_g, t_g, pts), "addss_true_r_m": scored(R_g, t_e, R_g, t_g, pts)}


def _overlay(rgb, K, T_gt, T_pred, corners) -> bytes:
    img = rgb.copy()
    draw_box(img, K, T_gt, corners, GREEN)
    if T_pred is not None:
        draw_box(img, K, T_pred, corners, BLUE)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return buf.tobytes()


@dataclass
class _Estimate:
    """One method's estimate of one target.

    ``R``: (3, 3), ``t``: (3,) metres, None without a pose; ``ok``: the pose
    also passed the reprojection bound (a diagnostic, every pose is scored); ``keypoints``:
    (K, 2) px; ``mask``: (H, W) bool at the image's size; ``timing``: ms by
    stage (``network``, ``voting``, ``pnp``, ``prepare``).
    """

    R: np.ndarray | None
    t: np.ndarray | None
    ok: bool
    reason: str
    keypoints: np.ndarray
    mask: np.ndarray
    timing: dict[str, float]


def _oracle_estimate(sample, gt_id: int, kp3d: np.ndarray, T_gt: np.ndarray, K: np.ndarray, seed: int) -> _Estimate:
    from pvbench.pvnet.oracle import run_oracle

    gen = torch.Generator().manual_seed(seed)
    ta = time.perf_counter()
    res = run_oracle(sample.masks_visib[gt_id], kp3d, T_gt, K, generator=gen)
    timing = {"network": 0.0, "voting": 1000 * (time.perf_counter() - ta), "pnp": 0.0, "prepare": 0.0}
    pose = res.pose
    kps = res.votes.mean.detach().cpu().double().numpy()
    return _Estimate(pose.R, pose.t, pose.ok, pose.reason, kps, sample.masks_visib[gt_id], timing)


#: the refinement stages scored for a predictor of each ``refine``, its own first
REFINE_STAGES = {"none": ("none",), "contour": ("contour", "none"), "joint": ("joint", "contour", "none"),
                 "search": ("search", "joint", "contour", "none")}


def _network_estimate(p, width: int, height: int, stage: str) -> _Estimate:
    """A network's estimate at refinement ``stage``: the prediction's own pose; ``"none"``, PnP's (no
    refinement time); ``"contour"`` under a ``joint`` or ``search`` refinement, the joint fit's first stage
    (PnP's rotation, the contour fit's translation and time); ``"joint"`` under ``search``, the joint fit's
    pose and time."""
    mask = cv2.resize(p.mask.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
    ref = p.refinement
    if ref is None or stage == ref.get("kind", "contour"):
        return _Estimate(p.R, p.t, p.ok, p.reason, p.keypoints, mask, p.timings_ms)
    R = p.R_pnp if p.R_pnp is not None else p.R
    if stage == "none":
        return _Estimate(R, p.t_pnp, p.ok, p.reason, p.keypoints, mask, {**p.timings_ms, "refine": 0.0})
    if stage == "joint":  # under search
        j = ref["joint"]
        return _Estimate(np.asarray(j["R"], np.float64), np.asarray(j["t"], np.float64), p.ok, p.reason,
                         p.keypoints, mask, {**p.timings_ms, "refine": _refine_ms(p, stage)})
    return _Estimate(R, np.asarray(ref["first"]["t"], np.float64), p.ok, p.reason, p.keypoints, mask,
                     {**p.timings_ms, "refine": _refine_ms(p, stage)})


def _refine_ms(p, stage: str) -> float:
    """The refinement time of a prediction's pose at ``stage`` (as :func:`_network_estimate` charges it)."""
    ref = p.refinement
    if ref is None or stage == "none":
        return 0.0
    if stage == ref.get("kind", "contour"):
        return p.timings_ms.get("refine", 0.0)
    return ref["joint_ms"] if stage == "joint" else ref["first_ms"]


def _refinement_note(p, stage: str) -> str:
    """The ``refinement`` column of a network's row: empty (``stage`` none); ``contour`` or ``contour: kept PnP
    (why)``; ``joint``, ``joint: kept the contour fit (why)`` or ``joint: kept PnP (why)``; ``search`` or
    ``search: kept the joint fit (why)``."""
    if stage == "none" or p is None or p.refinement is None:
        return ""
    ref = p.refinement
    kind = ref.get("kind", "contour")
    if kind == "search" and stage == "search":
        return "search" if ref["accepted"] else f"search: kept the joint fit ({ref['reason']})"
    if kind == "search" and stage == "joint":
        ref, kind = ref["joint"], "joint"
    elif stage != kind:  # the joint fit's first stage, the contour fit at PnP's rotation
        ref, kind = ref["first"], stage
    if ref["accepted"]:
        return kind
    if kind == "joint" and ref["first"]["accepted"]:
        return f"joint: kept the contour fit ({ref['reason']})"
    return f"{kind}: kept PnP ({ref['reason']})"


def _has_pose(est: _Estimate) -> bool:
    return est.R is not None and est.t is not None


def _pose_matrix(est: _Estimate) -> np.ndarray | None:
    if not _has_pose(est):
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = est.R, est.t
    return T


def _quality(ds: BopDataset, sample, lab, gt_id: int, est: _Estimate, pts: np.ndarray, n_keypoints: int) -> dict:
    """The pose errors and pass flags (:func:`score`), the mean keypoint error (px) and the mask IoU of one estimate."""
    info = ds.models.info(lab.targets[gt_id].obj_id)
    T_gt = lab.targets[gt_id].T_m2c
    s = score(est.R if _has_pose(est) else None, est.t, T_gt, lab.camera.K, pts, info.diameter, info.symmetric)
    err = np.linalg.norm(est.keypoints - ds.keypoints_2d(lab, gt_id, n_keypoints), axis=1)
    kp_err = float(np.nanmean(err)) if np.isfinite(err).any() else np.nan
    return {**s, "kp_err_px": kp_err, "mask_iou": metrics.mask_iou(est.mask, sample.masks_visib[gt_id])}


def _first_crop(p, ds: BopDataset, lab, gt_id: int, n_keypoints: int) -> dict:
    """``first_crop_off`` and ``first_crop_scale`` of a network's prediction ``p`` (NaN without a first crop: the
    oracle, a whole-image model, or nothing found): where the first stage placed its crop against the target."""
    crops = p.crops if p is not None else ()
    if not crops:
        return {"first_crop_off": np.nan, "first_crop_scale": np.nan}
    centre, extent = crops[0]
    t = lab.targets[gt_id]
    true_centre = ds.keypoints_2d(lab, gt_id, n_keypoints)[0]
    true_extent = projected_diameter(lab.camera.K, ds.models.info(t.obj_id).diameter, float(t.T_m2c[2, 3]))
    return {"first_crop_off": float(np.linalg.norm(np.asarray(centre, np.float64) - true_centre) / true_extent),
            "first_crop_scale": float(extent / true_extent)}


def _labels(predictor, pixel_filter: str | None, stage: str = "none") -> dict:
    """``filter``, ``method``, ``train_seed`` and ``model_notes`` of a row (``predictor`` None: the oracle)."""
    if predictor is None:
        return {"filter": "plain", "method": "oracle", "train_seed": None, "model_notes": ""}
    return {"filter": pixel_filter, "method": predictor.label_for(pixel_filter, stage),
            "train_seed": predictor.meta.train_config.get("seed"),
            "model_notes": "; ".join(predictor.meta.extra.get("deviations") or [])}


def _times(timing: dict[str, float], extra_ms: float) -> dict[str, float]:
    """``net_ms``, ``vote_ms``, ``pnp_ms`` and ``other_ms`` (preparation plus ``extra_ms``) of one estimate."""
    return {"net_ms": timing.get("network", 0.0), "vote_ms": timing.get("voting", 0.0),
            "pnp_ms": timing.get("pnp", 0.0) + timing.get("refine", 0.0),
            "other_ms": timing.get("prepare", 0.0) + extra_ms}


@dataclass
class _Run:
    """What every row of one :func:`evaluate` call shares (``saved``: overlays written per model)."""

    ds: BopDataset
    obj_id: int
    protocol: str
    pts: np.ndarray
    kp3d: np.ndarray
    mesh: object
    seed: int
    reference: str | None
    results_dir: Path | None
    overlays: int
    saved: dict


def _image_rows(run: _Run, sample, lab, variant: str, model_name: str, predictor, fname: str | None,
                preds: dict, wall_s: float, load_ms: float, stage: str = "none") -> list[dict]:
    """The rows of one method (a model voted with filter ``fname``, or the oracle) on the targets of one image
    (``stage``: the refinement whose poses are scored; another than the predictor's own is an ablation row)."""
    ds, obj_id, protocol, pts, kp3d, mesh = run.ds, run.obj_id, run.protocol, run.pts, run.kp3d, run.mesh
    seed, reference, results_dir, overlays, saved = run.seed, run.reference, run.results_dir, run.overlays, run.saved
    info = ds.models.info(obj_id)
    K = lab.camera.K
    image_rows = []
    for gt_id, t in enumerate(lab.targets):
        if t.obj_id != obj_id:
            continue
        t_metric = time.perf_counter()  # the metrics, and the network's mask resized to the image
        if predictor is None:
            est = _oracle_estimate(sample, gt_id, kp3d, t.T_m2c, K, seed)
            wall_s += time.perf_counter() - t_metric
            t_metric = time.perf_counter()
        else:
            est = _network_estimate(preds[obj_id], lab.camera.width, lab.camera.height, stage)
        quality = _quality(ds, sample, lab, gt_id, est, pts, len(kp3d) - 1)
        metric_ms = 1000 * (time.perf_counter() - t_metric)
        image_rows.append({
            "results_format": RESULTS_FORMAT, "pvbench_version": __version__, "variant": variant, "model": model_name,
            "object": info.name, "obj_id": obj_id, "protocol": protocol, "scene_id": lab.scene_id, "im_id": lab.im_id,
            "gt_id": gt_id, "symmetric": info.symmetric, "diameter_m": info.diameter,
            "occlusion": (t.occlusion_measured if t.occlusion_measured is not None else 1.0 - t.visib_fract),
            "reason": "" if est.ok else est.reason, "pose_accepted": bool(est.ok), **quality,
            **_times(est.timing, metric_ms + load_ms),
            "device": str(getattr(predictor, "device", "cpu")),
            "reference": reference or "",
            "R_est": format_vector(est.R if _has_pose(est) else None),
            "t_est_m": format_vector(est.t if _has_pose(est) else None),
            **_labels(predictor, fname, stage),
            "refinement": _refinement_note(preds.get(obj_id) if predictor is not None else None, stage),
            **_first_crop(preds.get(obj_id) if predictor is not None else None, ds, lab, gt_id, len(kp3d) - 1),
        })
        key = (variant, model_name)
        # another filter, or the poses before the refinement: the same network
        ablation = predictor is not None and (fname != predictor.filter.name or stage != predictor.refine)
        if results_dir is not None and not ablation and saved.get(key, 0) < overlays:
            name = f"{info.name}_{lab.scene_id:06d}_{lab.im_id:06d}_{gt_id}.png"
            folder = overlays_dir(results_dir, protocol, variant, model_name)
            atomic_write_bytes(folder / name, _overlay(sample.rgb, K, t.T_m2c, _pose_matrix(est), mesh.corners))
            saved[key] = saved.get(key, 0) + 1
    for row in image_rows:  # one time per image: the oracle's runs on every target of it add up
        row["time_s"] = wall_s
    return image_rows


def evaluate(
    ds: BopDataset,
    obj_id: int,
    protocol: str,
    predictors: list[tuple[str, str, object]],
    oracle: bool = True,
    count: int | None = None,
    results_dir: Path | None = None,
    overlays: int = 0,
    seed: int = 0,
    progress: bool = True,
    reference: str | None = None,
) -> list[dict]:
    """Rows (columns :data:`~pvbench.benchmark.results.COLUMNS`) for every target of
    ``obj_id`` in ``ds`` (the first ``count`` images holding one).

    Args:
        predictors: ``(variant, model name, Predictor)``.
        oracle: also score the ground-truth-field oracle.
        results_dir, overlays: save that many overlays per model (ground truth
            green, prediction blue) in :func:`pvbench.workspace.overlays_dir`
            of ``results_dir`` (none when ``results_dir`` is None).
        reference: the protocol's reference dataset (``LINEMOD``, ``LM-O``)
            written in every row, or None.
    """
    info = ds.models.info(obj_id)
    mesh = ds.models.mesh(obj_id)
    pts = model_points(mesh.vertices)
    kp3d = ds.models.keypoints(obj_id)
    labels = [lab for lab in ds.labels if any(t.obj_id == obj_id for t in lab.targets)]
    if count is not None:
        labels = labels[:count]
    methods = [(v, m, p) for v, m, p in predictors] + ([("oracle", "oracle", None)] if oracle else [])
    rows: list[dict] = []
    run = _Run(ds, obj_id, protocol, pts, kp3d, mesh, seed, reference, results_dir, overlays, saved={})
    bar = Progress(len(labels) * len(methods), f"evaluate {protocol}/{info.name}", unit="pred") if progress else None
    for lab in labels:
        t_load = time.perf_counter()
        sample = ds.load(lab, depth=False)
        load_ms = 1000 * (time.perf_counter() - t_load)
        for variant, model_name, predictor in methods:
            # one network run per image; each of the predictor's filters votes on its outputs
            runs = predictor.predict_all(sample.rgb, lab.camera) if predictor is not None else {None: []}
            # a refining model is also scored with PnP's poses (the ablation row without the refinement), and a
            # jointly refined one with its first stage, the contour fit at PnP's rotation
            stages = REFINE_STAGES[getattr(predictor, "refine", "none")]
            for fname, predictions in runs.items():
                preds = {p.obj_id: p for p in predictions}
                for stage in stages:
                    # a filter's time: the shared preparation and network, then its own voting, PnP (and refinement)
                    wall_s = sum(p.timings_ms["voting"] + p.timings_ms["pnp"]
                                 + _refine_ms(p, stage)
                                 for p in predictions) / 1000
                    if predictions:
                        wall_s += (predictions[0].timings_ms["prepare"] + predictions[0].timings_ms["network"]) / 1000
                    rows.extend(_image_rows(run, sample, lab, variant, model_name, predictor, fname, preds, wall_s,
                                            load_ms / len(methods), stage))
            if bar:
                bar.update(1)
    if bar:
        bar.close()
    return rows
