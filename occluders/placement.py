"""Placing an occluder so that it hides a chosen number of a target's pixels.

Moving an occluder parallel to the image plane moves its silhouette (nearly)
rigidly in the image. So: render the occluder's silhouette once at a
provisional position, count for every 2D shift how many still-visible target
pixels it would cover (a cross-correlation, :func:`overlap_map`, computed with
OpenCV's ``matchTemplate``), and pick a random shift among those that cover
the wanted count within a tolerance while covering none of the pixels that must
stay free (the other targets). The renderer converts the shift to a 3D
translation at the occluder's depth and re-measures.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Placement:
    """Chosen shift (dx, dy) in pixels and the pixels it covers (predicted)."""

    dx: int
    dy: int
    covered: int


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(x, y, w, h) of a non-empty bool mask."""
    return cv2.boundingRect(mask.astype(np.uint8))


def _crop(mask: np.ndarray) -> tuple[np.ndarray, int, int]:
    x0, y0, w, h = _bbox(mask)
    return mask[y0 : y0 + h, x0 : x0 + w], int(x0), int(y0)


def overlap_map(target: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Overlap counts of ``template`` (h, w) over ``target`` (H, W) for every placement.

    Returns ``R`` (H + h - 1, W + w - 1) float32: ``R[y, x]`` is the number of
    target pixels covered when the template's top-left corner is at image
    coordinates ``(x - w + 1, y - h + 1)``.
    """
    h, w = template.shape
    padded = cv2.copyMakeBorder(target.astype(np.float32), h - 1, h - 1, w - 1, w - 1, cv2.BORDER_CONSTANT, value=0)
    return np.rint(cv2.matchTemplate(padded, template.astype(np.float32), cv2.TM_CCORR))


def choose_shift(
    rng: np.random.Generator,
    visible: np.ndarray,
    silhouette: np.ndarray,
    goal: int,
    tolerance: int,
    forbidden: np.ndarray | None = None,
    max_shift: float | None = None,
    dy_band: tuple[float, float] | None = None,
    nearest: bool = False,
) -> Placement | None:
    """A shift of ``silhouette`` that covers ``goal`` +- ``tolerance`` pixels of ``visible``.

    Args:
        rng: random generator (which of the acceptable shifts).
        visible: (H, W) bool, the target's currently visible pixels.
        silhouette: (H, W) bool, the occluder at its provisional position.
        goal: pixels of ``visible`` to cover.
        tolerance: accepted deviation in pixels.
        forbidden: (H, W) bool pixels the occluder must not cover (other targets).
        max_shift: largest shift length in pixels (keeps the occluder near its
            provisional position, in view).
        dy_band: ``(lo, hi)`` allowed vertical shifts in pixels (a rock on the
            ground moves sideways freely but up and down only as far as it can
            sink or rise); None: any.
        nearest: draw among the shortest acceptable shifts only (within 1.5
            times the shortest, plus 3 px) instead of all of them.

    Returns:
        The placement, or None when no shift comes within the tolerance (the
        occluder is too small, or every good shift hits ``forbidden``).
    """
    if not silhouette.any() or not visible.any():
        return None
    tmpl, x0, y0 = _crop(silhouette)
    h, w = tmpl.shape
    # only placements that touch the target matter: work in its bounding box,
    # grown by the template size (the forbidden pixels there are all that count)
    bx, by, bw, bh = _bbox(visible)
    H, W = visible.shape
    rx0, ry0 = max(0, bx - w + 1), max(0, by - h + 1)
    rx1, ry1 = min(W, bx + bw + w - 1), min(H, by + bh + h - 1)
    cover = overlap_map(visible[ry0:ry1, rx0:rx1], tmpl)
    ok = np.abs(cover - goal) <= tolerance
    if forbidden is not None:
        region = forbidden[ry0:ry1, rx0:rx1]
        if region.any():
            ok &= overlap_map(region, tmpl) == 0
    if dy_band is not None:
        dy_of_row = np.arange(ok.shape[0]) - (h - 1) + ry0 - y0
        ok &= ((dy_of_row >= np.floor(dy_band[0])) & (dy_of_row <= np.ceil(dy_band[1])))[:, None]
    ys, xs = np.nonzero(ok)
    if len(xs) == 0:
        return None
    dx = xs - (w - 1) + rx0 - x0
    dy = ys - (h - 1) + ry0 - y0
    if nearest:
        dist = np.hypot(dx, dy)
        keep = np.nonzero(dist <= 1.5 * dist.min() + 3.0)[0]
        dx, dy, ys, xs = dx[keep], dy[keep], ys[keep], xs[keep]
    if max_shift is not None:
        near = dx.astype(np.float64) ** 2 + dy.astype(np.float64) ** 2 <= max_shift**2
        dx, dy, ys, xs = dx[near], dy[near], ys[near], xs[near]
        if len(xs) == 0:
            return None
    i = int(rng.integers(len(xs)))
    return Placement(int(dx[i]), int(dy[i]), int(cover[ys[i], xs[i]]))


def max_cover(visible: np.ndarray, silhouette: np.ndarray) -> int:
    """The most pixels of ``visible`` any shift of ``silhouette`` can cover."""
    if not silhouette.any():
        return 0
    tmpl, _, _ = _crop(silhouette)
    return int(overlap_map(visible, tmpl).max())


def paste_region(mask: np.ndarray, x: int, y: int, shape: tuple[int, int]) -> tuple[slice, slice, slice, slice]:
    """Slices (image rows, image cols, patch rows, patch cols) for pasting ``mask`` (h, w) with its
    top-left corner at image pixel ``(x, y)`` into an image of ``shape`` (H, W), clipped to the image.

    The image and patch slices have equal lengths; both are empty when the
    patch lies wholly outside the image.
    """
    H, W = shape
    h, w = mask.shape
    ix0, iy0 = min(W, max(0, x)), min(H, max(0, y))
    ix1, iy1 = max(ix0, min(W, x + w)), max(iy0, min(H, y + h))
    return slice(iy0, iy1), slice(ix0, ix1), slice(iy0 - y, iy1 - y), slice(ix0 - x, ix1 - x)


def share_goals(rng: np.random.Generator, hidden: float, occlusion: float, per_target: tuple[int, int]) -> list[float]:
    """The cumulative hidden fraction each of a target's occluders aims for.

    ``per_target`` (min, max) occluders, drawn uniformly; the part still to hide
    (``occlusion - hidden``, where ``hidden`` is what truncation or the scene
    already hides) is split among them in random (Dirichlet) shares.
    """
    lo, hi = per_target
    n = int(rng.integers(lo, hi + 1))
    shares = np.cumsum(rng.dirichlet(np.full(n, 2.0))) if n > 1 else np.array([1.0])
    return [hidden + (occlusion - hidden) * s for s in shares]


def pixels_to_hide(goal_fraction: float, n_full: int, px_all: int, n_visible: int) -> int:
    """More in-image pixels to hide so that ``1 - visible / px_all`` reaches ``goal_fraction``.

    ``n_full``: the target's in-image full-mask pixels; ``px_all``: its whole
    projection (beyond the border too); ``n_visible``: still visible now.
    """
    goal = int(round(n_full - (1 - goal_fraction) * px_all))  # in-image pixels hidden in total
    return goal - int(n_full - n_visible)
