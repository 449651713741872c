"""Labels shared by the scenes: measured occlusion, BOP fields, raw depth, pasted patches.

Conventions: masks are (H, W) bool; ``px_all`` counts a target's whole
projection, beyond the image border too (BOP counts truncation as
occlusion); depth is z-depth in metres (0 = nothing), written as uint16 raw
units of ``depth_scale`` millimetres; poses are ``T_m2c`` (4, 4).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pvbench.dataset.labels import ImageLabel, Sample, TargetLabel
from pvbench.dataset.models import ModelSet
from pvbench.dataset.writer import gt_info
from pvbench.geometry.camera import Camera, project_points
from pvbench.geometry.raster import rasterize_silhouette
from pvbench.occluders.kinds import Patch
from pvbench.occluders.placement import paste_region

#: Images per BOP scene folder (``index -> (scene_id, im_id)``).
IMAGES_PER_SCENE = 1000


def image_targets(target_ids: list[int], index: int, one_per_image: bool) -> list[int]:
    """The object ids image ``index`` labels: every target, or one, cycling through them."""
    return [target_ids[index % len(target_ids)]] if one_per_image else list(target_ids)


class LabelledTarget(Protocol):
    """What labelling reads of a scene's target."""

    obj_id: int
    T: np.ndarray  # (4, 4) T_m2c
    occ: float  # requested occlusion
    full: np.ndarray  # (H, W) bool full mask
    px_all: int


def pixels_beyond_border(cam: Camera, models: ModelSet, obj_id: int, T: np.ndarray, full: np.ndarray) -> int:
    """Pixels of the model's projection outside the image (0 unless ``full`` touches the border)."""
    if not (full[0].any() or full[-1].any() or full[:, 0].any() or full[:, -1].any()):
        return 0
    mesh = models.mesh(obj_id)
    W, H = cam.width, cam.height
    pad = max(W, H)
    sil = rasterize_silhouette(cam.K, T, mesh.vertices, mesh.faces, W, H, pad=pad)
    return int(sil.sum() - sil[pad : pad + H, pad : pad + W].sum())


def depth_to_raw(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) metres -> (H, W) uint16 in units of ``depth_scale`` mm; 0 where empty or out of range."""
    raw = np.rint(depth_m * (1000.0 / depth_scale))
    raw[(raw > 65535) | (depth_m <= 0)] = 0
    return raw.astype(np.uint16)


def patch_mask(patches: list[tuple[Patch, int, int]], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool union of the pasted patches (each with its top-left corner at ``(x, y)``)."""
    out = np.zeros(shape, bool)
    for patch, x, y in patches:
        ri, ci, rp, cp = paste_region(patch.mask, x, y, shape)
        out[ri, ci] |= patch.mask[rp, cp]
    return out


def paste_patches(rgb: np.ndarray, patches: list[tuple[Patch, int, int]]) -> None:
    """Paste each patch's texture into ``rgb`` (H, W, 3) uint8 in place, in order."""
    shape = rgb.shape[:2]
    for patch, x, y in patches:
        ri, ci, rp, cp = paste_region(patch.mask, x, y, shape)
        m = patch.mask[rp, cp]
        rgb[ri, ci][m] = patch.rgb[rp, cp][m]


def measure_targets(
    targets: list[LabelledTarget],
    visible: list[np.ndarray],
    tolerance: float,
    cam: Camera,
    models: ModelSet,
) -> tuple[list[TargetLabel], list[np.ndarray], list[np.ndarray]] | str:
    """Labels, full masks and visible masks of ``targets`` from their final ``visible`` masks.

    Returns why the image fails instead when a target's measured occlusion
    ``1 - visible / px_all`` is more than ``tolerance`` from its request.
    """
    labels, masks, visibs = [], [], []
    for t, vis in zip(targets, visible):
        occ = 1.0 - vis.sum() / t.px_all
        if abs(occ - t.occ) > tolerance:
            return f"measured occlusion {occ:.3f} vs requested {t.occ:.3f}"
        masks.append(t.full)
        visibs.append(vis)
        kp = project_points(cam.K, t.T, models.keypoints(t.obj_id))
        labels.append(TargetLabel(t.obj_id, t.T, keypoints_2d=kp, occlusion_requested=float(t.occ)))
    return labels, masks, visibs


def fill_gt_info(labels: list[TargetLabel], masks: list[np.ndarray], visibs: list[np.ndarray],
                 px_all: list[int], depth_raw: np.ndarray) -> None:
    """Set each label's BOP ``scene_gt_info`` fields and its measured occlusion."""
    for lab, full, vis, n_all in zip(labels, masks, visibs, px_all):
        info = gt_info(full, vis, depth_raw, n_all)
        lab.bbox_obj, lab.bbox_visib = info["bbox_obj"], info["bbox_visib"]
        lab.px_count_all, lab.px_count_valid = info["px_count_all"], info["px_count_valid"]
        lab.px_count_visib, lab.visib_fract = info["px_count_visib"], info["visib_fract"]
        lab.occlusion_measured = 1.0 - info["visib_fract"]


def make_sample(split: str, index: int, seed: int, cam: Camera, depth_scale: float, environment: str,
                frame: tuple, extra: dict | None = None) -> Sample:
    """The :class:`Sample` of image ``index`` of ``split`` from an attempt's
    ``frame = (rgb, depth_raw, labels, masks, visibs)``."""
    rgb, depth_raw, labels, masks, visibs = frame
    scene_id, im_id = divmod(index, IMAGES_PER_SCENE)
    label = ImageLabel(split, scene_id, im_id, cam, depth_scale, labels, environment, seed,
                       **({"extra": extra} if extra is not None else {}))
    return Sample(label, rgb, depth_raw, masks, visibs)
