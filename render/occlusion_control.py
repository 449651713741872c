"""Occlusion control shared by the scenes: topping each target up to its requested occlusion.

A scene places its targets, measures what already hides them (the image
border, the environment), then calls :func:`hide_targets`, which splits each
target's remaining share among its occluders (:func:`~pvbench.occluders.
placement.share_goals`) and asks the scene to place one occluder per share.
A scene places 3D occluders its own way; 2D patches are placed the same way in
every scene (:func:`place_patch`). The whole image is drawn again
(:func:`first_success`, at most :data:`MAX_ATTEMPTS` draws) when a target ends
up outside the acceptance tolerance.

Masks are (H, W) bool, pixel counts are ints, occlusion is a fraction of a
target's whole projection (``px_all``, beyond the image border too).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import cv2
import numpy as np

from pvbench.errors import PvbenchError
from pvbench.geometry.camera import project_points
from pvbench.occluders.kinds import Patch
from pvbench.occluders.placement import choose_shift, max_cover, paste_region, pixels_to_hide, share_goals

#: Draws of an image before its occlusion is reported as unreachable.
MAX_ATTEMPTS = 40
#: Placement aims this close to the requested occlusion (the acceptance tolerance is wider).
AIM = 0.015

R = TypeVar("R")
Box = tuple[float, float, float, float]  # (x0, y0, x1, y1) px, a target's projected 3D box


class OccludedTarget(Protocol):
    """What occlusion control reads and updates of a scene's target."""

    occ: float  # requested occlusion
    full: np.ndarray  # (H, W) bool, the target's in-image full mask
    px_all: int  # pixels of its whole projection
    visible: np.ndarray  # (H, W) bool, still visible; occluders clear it as they are placed


#: ``place(target, need, others) -> bool``: hide ``need`` more pixels of ``target``
#: without touching ``others`` ((H, W) bool, the other targets); False when no occluder did.
PlaceOccluder = Callable[[OccludedTarget, int, np.ndarray], bool]


def hide_targets(
    rng: np.random.Generator,
    targets: list[OccludedTarget],
    per_target: tuple[int, int],
    place: PlaceOccluder,
    hidden_beyond: str,
) -> str | None:
    """Place occluders until every target's visible share is down to its request.

    Args:
        rng: the image's generator.
        targets: the image's targets, their ``visible`` masks as measured so far.
        per_target: (min, max) occluders per occluded target.
        place: the scene's occluder placement (see :data:`PlaceOccluder`).
        hidden_beyond: the failure to report when a target is already hidden
            beyond its request ("a target is truncated by the border beyond its occlusion").

    Returns:
        None when every share was placed, else why the attempt failed.
    """
    all_full = np.zeros(targets[0].full.shape, bool)
    for t in targets:
        all_full |= t.full
    for t in targets:
        hidden = 1.0 - t.visible.sum() / t.px_all
        if hidden > t.occ + AIM:
            return f"{hidden_beyond} ({hidden:.2f} > {t.occ:.2f})"
        if t.occ - hidden <= AIM:
            continue
        others = all_full & ~t.full
        for goal_frac in share_goals(rng, hidden, t.occ, per_target):
            need = pixels_to_hide(goal_frac, int(t.full.sum()), t.px_all, int(t.visible.sum()))
            if need <= 0:
                continue
            if not place(t, need, others):
                return "no occluder placement covered the wanted share"
    return None


def box_apart(uv: np.ndarray, boxes: list[Box], width: int, height: int) -> Box | None:
    """The box of a target's projected 3D box corners ``uv`` (8, 2) px when it lies inside the image
    (1 px in from the left and top, 2 px from the right and bottom) and overlaps none of ``boxes``; else None.

    Targets kept apart so are hidden only by their own occluders.
    """
    x0, y0 = uv.min(axis=0)
    x1, y1 = uv.max(axis=0)
    if x0 < 1 or y0 < 1 or x1 > width - 2 or y1 > height - 2:
        return None
    return _apart((x0, y0, x1, y1), boxes)


def _apart(box: Box, boxes: list[Box]) -> Box | None:
    x0, y0, x1, y1 = box
    if any(x0 < b[2] and b[0] < x1 and y0 < b[3] and b[1] < y1 for b in boxes):
        return None
    return box


def target_box(K: np.ndarray, T: np.ndarray, mesh, corners: np.ndarray, width: int, height: int, boxes: list[Box],
               truncation: float = 0.0, min_pixels: int = 30) -> Box | None:
    """A target's image box at pose ``T`` when it may be placed (both scenes' test), else None.

    ``truncation`` 0: its projected 3D box ``corners`` (8, 3) inside the image
    (:func:`box_apart`); above 0: at most that share of its silhouette outside
    (:func:`truncated_box_apart`). In both cases apart from ``boxes``.
    """
    if truncation > 0:
        return truncated_box_apart(K, T, mesh.vertices, mesh.faces, width, height, boxes, truncation, min_pixels)
    return box_apart(project_points(K, T, corners), boxes, width, height)


#: the silhouette test of :func:`truncated_box_apart` rasterises at this fraction of the image's size
TRUNCATION_RASTER_SCALE = 0.25


def truncated_box_apart(K: np.ndarray, T: np.ndarray, vertices: np.ndarray, faces: np.ndarray, width: int,
                        height: int, boxes: list[Box], truncation: float, min_pixels: int = 30) -> Box | None:
    """The box of the target's silhouette inside the image when at most ``truncation`` of the silhouette
    lies outside it, at least ``min_pixels`` inside, and the box overlaps none of ``boxes``; else None.

    Close views of a large object project its near 3D box corners far
    outside the image, so the share is measured on the silhouette itself,
    rasterised at :data:`TRUNCATION_RASTER_SCALE` of the image (the labels'
    own count of the pixels beyond the border, at full size, then decides the
    occlusion, as for any target).
    """
    from pvbench.geometry.raster import rasterize_silhouette

    f = TRUNCATION_RASTER_SCALE
    w, h = max(1, int(round(width * f))), max(1, int(round(height * f)))
    Ks = np.asarray(K, np.float64).copy()
    Ks[0] *= w / width
    Ks[1] *= h / height
    Ks[0, 2] += 0.5 * w / width - 0.5  # pixel centres: x_small = (x + 0.5) s - 0.5
    Ks[1, 2] += 0.5 * h / height - 0.5
    pad = max(w, h) * 2
    sil = rasterize_silhouette(Ks, T, vertices, faces, w, h, pad=pad)
    inside = sil[pad:pad + h, pad:pad + w]
    n_all, n_in = int(sil.sum()), int(inside.sum())
    if n_in * (width / w) * (height / h) < min_pixels or n_all == 0 or 1.0 - n_in / n_all > truncation:
        return None
    ys, xs = np.nonzero(inside)
    sx, sy = width / w, height / h
    box = (max(0.0, xs.min() * sx - sx), max(0.0, ys.min() * sy - sy),
           min(width - 1.0, (xs.max() + 2) * sx), min(height - 1.0, (ys.max() + 2) * sy))
    return _apart(box, boxes)


@dataclass(frozen=True)
class Aim:
    """Where one occluder of a target aims: a pixel tolerance, the visible centroid and size."""

    tol: int  # accepted deviation from the wanted pixel count
    centre: tuple[float, float]  # (u, v) px, centroid of the still-visible pixels
    extent: float  # px, the longer side of their bounding box


def aim_at(t: OccludedTarget) -> Aim | None:
    """The :class:`Aim` of an occluder of ``t``; None when nothing of ``t`` is visible."""
    tol = max(1, int(AIM * t.px_all))
    visible = t.visible.astype(np.uint8)
    mom = cv2.moments(visible, binaryImage=True)
    if mom["m00"] == 0:
        return None
    _, _, bw, bh = cv2.boundingRect(visible)
    return Aim(tol, (mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]), float(max(bw, bh)))


def grow_factor(base: float, attempt: int, need: int, visible: np.ndarray) -> float:
    """How much larger than usual the ``attempt``-th try (from 0) at hiding ``need`` pixels draws its occluder.

    Grows by ``base`` per failed try, and with the share of ``visible`` to hide beyond 40 %.
    """
    return base**attempt * max(1.0, np.sqrt(need / max(1, visible.sum()) / 0.4))


def patch_size(rng: np.random.Generator, extent: float, grow: float) -> tuple[float, float]:
    """Width and height (px) of a patch for a target ``extent`` px across, scaled by ``grow``."""
    size = extent * rng.uniform(0.5, 1.0) * grow
    aspect = rng.uniform(0.5, 2.0)
    return size * np.sqrt(aspect), size / np.sqrt(aspect)


def patch_size_for_need(rng: np.random.Generator, need: int, grow: float, shape: tuple[int, int]) -> tuple[float, float]:
    """Width and height (px) of a patch that is to hide ``need`` pixels of a target that may fill the view
    (``shape``: the image's height and width): its box holds 1.5 to 3 times ``need``, scaled by ``grow``, and
    fits in the image with a margin, so that a shift can place it over the target without hiding too much.
    A patch sized from the target's extent (:func:`patch_size`) is as large as the image for a target at
    close range and then hides too much wherever it lies."""
    area = need * rng.uniform(1.5, 3.0) * grow**2
    aspect = rng.uniform(0.5, 2.0)
    w, h = np.sqrt(area * aspect), np.sqrt(area / aspect)
    scale = min(1.0, 0.9 * shape[1] / w, 0.9 * shape[0] / h)
    return w * scale, h * scale


def _pasted(patch: Patch, x: int, y: int, shape: tuple[int, int]) -> np.ndarray:
    sil = np.zeros(shape, bool)
    ri, ci, rp, cp = paste_region(patch.mask, x, y, shape)
    sil[ri, ci] = patch.mask[rp, cp]
    return sil


def place_patch(
    rng: np.random.Generator,
    t: OccludedTarget,
    patch: Patch,
    need: int,
    aim: Aim,
    others: np.ndarray,
    patches: list[tuple[Patch, int, int]],
) -> bool:
    """Shift ``patch`` from ``aim.centre`` so that it hides ``need`` +- ``aim.tol`` pixels of ``t``.

    On success the patch and its top-left corner are appended to ``patches``
    and its pixels cleared from ``t.visible``.
    """
    shape = t.full.shape
    h, w = patch.mask.shape
    x, y = int(round(aim.centre[0] - w / 2)), int(round(aim.centre[1] - h / 2))
    tol = aim.tol
    sil = _pasted(patch, x, y, shape)
    if sil.sum() < patch.mask.sum():  # keep the provisional patch wholly in the image
        return False
    if max_cover(t.visible, sil) < need - tol:
        return False
    p = choose_shift(rng, t.visible, sil, need, tol, others, max_shift=None)
    if p is None:
        return False
    x, y = x + p.dx, y + p.dy
    t.visible &= ~_pasted(patch, x, y, shape)
    patches.append((patch, x, y))
    return True


def first_success(attempt: Callable[[], R | str], attempts: int = MAX_ATTEMPTS) -> R | str:
    """The first result of ``attempt()`` that is not a string (a failure reason); else the last reason."""
    last = ""
    for _ in range(attempts):
        result = attempt()
        if not isinstance(result, str):
            return result
        last = result
    return last


def unreachable(where: str, tolerance: float, reason: str) -> PvbenchError:
    """The error for an image whose occlusion was not reached in :data:`MAX_ATTEMPTS` draws."""
    return PvbenchError(
        f"{where}: no placement reached the requested occlusion within "
        f"{tolerance} after {MAX_ATTEMPTS} draws ({reason}); try a wider --occlusion range, "
        "smaller objects in view (a larger distance) or other --occluders"
    )
