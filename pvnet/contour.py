r"""The translation from the predicted mask's outline: a robust contour fit after PnP.

PnP sets an object's depth from the spread of its voted keypoints, so a
keypoint error of a pixel or two on a small object moves the depth by a few
percent, more than ADD(-S)'s tolerance (0.1 d is 1.4% of the distance for
the duck at 0.8 m). The predicted mask outlines the object with a few
hundred boundary pixels instead of nine points. This stage keeps PnP's
rotation and moves its translation, along the line of sight (depth, the
scale ``s``) and across it (an image shift ``d``), so that the model's
silhouette at the pose lies on the mask's boundary.

The residual of each silhouette outline point is its distance to the
nearest boundary pixel of the predicted mask, truncated at ``tau``, and
counted only where that mask edge faces the same way (outward normals within
``acos(min_cos)``): outline points hidden by an occluder have no mask edge of
their own near them and cost the same whatever the pose, so they do not
pull the fit, and an occluder's edge across the object, which faces
elsewhere, does not stand in for the object's. A second, lighter term
(``outside_weight``) charges the mask's edge pixels that lie outside the
silhouette: whatever hides part of an object, its visible mask never
extends beyond its silhouette. The mask's *area*, which occlusion shrinks,
is not used. The fit runs in the frame of the view the mask was predicted
in (a second-pass crop), supersampled: the foreground-minus-background
logit is upsampled bilinearly and the silhouette rasterised at the same
resolution, so both outlines are placed to a fraction of a network pixel.

With ``c0`` the projection of ``t``, moving the object to depth ``s t_z``
scales its image about ``c0`` by ``1 / s`` (to first order in the object's
depth extent over its distance); the fit minimises, over ``(s, d)``,

    mean_i min(D(c0 + (p_i - c0) / s + d)^2, tau^2)
      + outside_weight * mean_j min(O(c0 + (b_j - d - c0) s)^2 / s^2, outside_tau^2)

(``p_i`` the outline points, ``D`` the distance map of the mask's edge,
``inf`` where the normals disagree; ``b_j`` the mask's edge pixels, ``O``
the distance outside the silhouette), first on a grid of ``s`` and then
with Nelder-Mead over all three, and re-rasterises at the new pose for a
second round that starts where the first ended. The fit is kept only
when enough outline points end within ``tau`` of the mask's boundary
(``min_inliers``) and ``s`` is inside the searched range; otherwise PnP's
translation stays, and :class:`ContourFit` says why.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
from scipy.optimize import minimize

from pvbench.errors import PvbenchError
from pvbench.geometry.raster import rasterize_silhouette

__all__ = ["REFINEMENTS", "ContourConfig", "ContourFit", "MaskEdges", "fit_translation", "mask_edges"]

#: pose refinements after PnP: ``none`` (PnP's pose), ``contour`` (this module), ``joint``
#: (:mod:`pvbench.pvnet.joint`: rotation and translation from the keypoints and the outline) or ``search``
#: (:mod:`pvbench.pvnet.search`: the joint fit, then a wider rotation search scored by the predicted mask)
REFINEMENTS = ("none", "contour", "joint", "search")


@dataclass(frozen=True)
class ContourConfig:
    """Settings of the contour fit (lengths in pixels of the view, before supersampling).

    Attributes:
        tau: residual truncation: outline points further than this from the
            mask's boundary count as hidden (or wrong) and stop pulling.
        outside_tau: truncation of the second term, the distance of the
            mask's outline points outside the silhouette (further: a false
            positive elsewhere, which should not drag the fit).
        outside_weight: the second term's weight (0: the first term alone).
        min_cos: an outline point is compared with the nearest mask edge only
            where their outward normals' cosine is at least this (-1: always).
        scale_range: depth factors ``1 +- scale_range`` are searched.
        scale_step: the grid step of the first search over the depth factor.
        max_shift: the largest image shift the fit may make.
        supersample: both outlines at this many times the view's resolution.
        min_inliers: the share of outline points that must end within ``tau``.
        rounds: rasterise-and-fit rounds (the second removes the first
            round's scaling approximation).
    """

    tau: float = 2.0
    outside_tau: float = 6.0
    outside_weight: float = 0.25
    min_cos: float = 0.5
    scale_range: float = 0.15
    scale_step: float = 0.005
    max_shift: float = 4.0
    supersample: int = 2
    min_inliers: float = 0.3
    rounds: int = 2

    def __post_init__(self):
        checks = {"tau": self.tau > 0, "outside_tau": self.outside_tau > 0, "outside_weight": self.outside_weight >= 0, "min_cos": -1 <= self.min_cos <= 1, "scale_range": 0 < self.scale_range < 0.9,
                  "scale_step": 0 < self.scale_step <= self.scale_range, "max_shift": self.max_shift >= 0,
                  "supersample": isinstance(self.supersample, int) and 1 <= self.supersample <= 16,
                  "min_inliers": 0 <= self.min_inliers <= 1, "rounds": isinstance(self.rounds, int) and self.rounds >= 1}
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise PvbenchError(f"contour fit: bad {', '.join(f'{n}={getattr(self, n)!r}' for n in bad)} "
                               f"(tau > 0, 0 < scale_range < 0.9, 0 < scale_step <= scale_range, max_shift >= 0, "
                               f"supersample an integer 1-16, min_inliers in [0, 1], rounds >= 1)")


@dataclass(frozen=True)
class ContourFit:
    """The outcome of :func:`fit_translation`.

    Attributes:
        t: the translation to use (metres): the fitted one when ``accepted``, else PnP's.
        accepted: the fit passed its checks; ``reason`` says why not.
        scale: depth factor found (fitted depth over PnP's).
        shift_px: ``(dx, dy)`` image shift found, in pixels of the original image.
        inliers: share of outline points within ``tau`` of the mask's boundary at the fit.
        points: outline points used.
    """

    t: np.ndarray
    accepted: bool
    reason: str
    scale: float
    shift_px: tuple[float, float]
    inliers: float
    points: int

    def as_dict(self) -> dict:
        out = asdict(self)
        out["t"] = [float(v) for v in self.t]
        out["shift_px"] = [float(v) for v in self.shift_px]
        return out


def _outline(mask: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` with a 4-neighbour outside it, the canvas edge not counting as outside."""
    m = mask.astype(np.uint8)
    inner = cv2.erode(m, np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8), borderType=cv2.BORDER_REPLICATE)
    return (m > 0) & (inner == 0)


def _clamp(a: np.ndarray, lo, hi) -> np.ndarray:
    """``np.clip(a, lo, hi)``, the same values at a fraction of its cost on the fits' small arrays (called
    hundreds of thousands of times per benchmark image)."""
    return np.minimum(np.maximum(a, lo), hi)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = img.shape
    x = _clamp(x, 0, w - 1.0001)
    y = _clamp(y, 0, h - 1.0001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = x - x0, y - y0
    flat = img.reshape(-1)
    i = y0 * w + x0  # the four neighbours from the flat image: the same values as img[y0, x0] etc., faster
    return (flat[i] * (1 - fx) * (1 - fy) + flat[i + 1] * fx * (1 - fy)
            + flat[i + w] * (1 - fx) * fy + flat[i + w + 1] * fx * fy)


@dataclass(frozen=True)
class MaskEdges:
    """The predicted mask's outline in a supersampled view, what both fits compare silhouettes with.

    Attributes:
        view_hw: the view's size before supersampling.
        mask: ``(h f, w f)`` bool, the upsampled logit > 0.
        boundary: its outline pixels.
        dist: each pixel's distance to the nearest outline pixel (supersampled pixels).
        labels: the nearest outline pixel's label (``cv2.DIST_LABEL_PIXEL``), an index of ``normal``.
        normal: ``(labels.max() + 1, 2)`` outward unit normal of the outline at each labelled pixel.
    """

    view_hw: tuple[int, int]
    mask: np.ndarray
    boundary: np.ndarray
    dist: np.ndarray
    labels: np.ndarray
    normal: np.ndarray


def mask_edges(logit: torch.Tensor | np.ndarray, f: int) -> MaskEdges | None:
    """:class:`MaskEdges` of a ``(h, w)`` foreground-minus-background logit upsampled ``f`` times (bilinearly);
    None when the mask has (almost) no outline."""
    lg = torch.as_tensor(logit, dtype=torch.float32)
    h, w = lg.shape
    up = torch.nn.functional.interpolate(lg[None, None], size=(h * f, w * f), mode="bilinear", align_corners=False)
    field = up[0, 0].numpy().astype(np.float64)
    mask = field > 0
    boundary = _outline(mask)
    if boundary.sum() < 8:
        return None
    dist, labels = cv2.distanceTransformWithLabels((~boundary).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    # the outward normal of the mask's outline at each of its pixels, by label (the logit falls outwards)
    gy, gx = np.gradient(cv2.GaussianBlur(field, (0, 0), f / 2))
    by, bx = np.nonzero(boundary)
    normal = np.zeros((labels.max() + 1, 2))
    g = -np.stack([gx[by, bx], gy[by, bx]], 1)
    normal[labels[by, bx]] = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    return MaskEdges((h, w), mask, boundary, dist.astype(np.float64), labels, normal)


def _supersampled_intrinsics(K_view: np.ndarray, f: int) -> np.ndarray:
    """``K`` of the view at ``f`` times its resolution (pixel centres at integers, as OpenCV and torch's
    ``align_corners=False`` resampling place them)."""
    S = np.array([[f, 0.0, (f - 1) / 2], [0.0, f, (f - 1) / 2], [0.0, 0.0, 1.0]])
    return S @ K_view


def fit_translation(R: np.ndarray, t: np.ndarray, K: np.ndarray, image_to_view: np.ndarray,
                    logit: torch.Tensor | np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    config: ContourConfig = ContourConfig(), edges: MaskEdges | None = None) -> ContourFit:
    """PnP's translation refined by the predicted mask's outline (module docstring).

    Args:
        R, t: PnP's pose (model to camera, metres).
        K: the image's intrinsics.
        image_to_view: the 2x3 similarity from image pixels to the view's
            pixels (a second-pass crop's map).
        logit: ``(h, w)`` foreground-minus-background logit of the view
            (> 0: the object).
        vertices, faces: the object's mesh (metres).
        edges: :func:`mask_edges` of ``logit`` at ``config.supersample``, when the caller has them already.
    """
    t = np.asarray(t, np.float64)
    f = config.supersample

    def keep(reason: str, scale=1.0, shift=(0.0, 0.0), inliers=float("nan"), points=0) -> ContourFit:
        return ContourFit(t.copy(), False, reason, float(scale), tuple(float(v) for v in shift), float(inliers), points)

    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0):
        return keep("no finite pose in front of the camera")
    edges = edges if edges is not None else mask_edges(logit, f)
    if edges is None:
        return keep("the predicted mask has no outline in the view")
    h, w = edges.view_hw
    boundary, dist, labels, mask_normal = edges.boundary, edges.dist, edges.labels, edges.normal
    A = np.vstack([np.asarray(image_to_view, np.float64), [0.0, 0.0, 1.0]])
    Kf = _supersampled_intrinsics(A @ np.asarray(K, np.float64), f)
    Kf_inv = np.linalg.inv(Kf)
    tau2 = (config.tau * f) ** 2
    max_shift = config.max_shift * f
    lo, hi = 1.0 - config.scale_range, 1.0 + config.scale_range
    T = np.eye(4)
    T[:3, :3] = R
    cur = t.copy()
    scale_total, inl, n_pts = 1.0, 0.0, 0
    c_first = None
    ys, xs = np.nonzero(boundary)
    B = np.stack([xs, ys], 1).astype(np.float64)  # the mask's outline points
    out2 = (config.outside_tau * f) ** 2
    for _ in range(config.rounds):
        T[:3, 3] = cur
        sil = rasterize_silhouette(Kf, T, vertices, faces, w * f, h * f)
        ys, xs = np.nonzero(_outline(sil))
        if len(xs) < 8:
            return keep("the silhouette at PnP's pose has no outline in the view")
        P = np.stack([xs, ys], 1).astype(np.float64)
        # the silhouette's outward normals at its outline points
        sy, sx = np.gradient(cv2.GaussianBlur(sil.astype(np.float64), (0, 0), f / 2))
        sil_normal = -np.stack([sx[ys, xs], sy[ys, xs]], 1)
        sil_normal /= np.maximum(np.linalg.norm(sil_normal, axis=1, keepdims=True), 1e-12)
        # how far outside the silhouette each point of the view is (0 inside): the mask never extends beyond
        # the object's silhouette, whatever hides part of it
        u8 = sil.astype(np.uint8)
        beyond = cv2.distanceTransform(1 - u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
        c = Kf @ cur
        c0 = c[:2] / c[2]
        if c_first is None:
            c_first = c0

        def residuals(s, dx, dy):
            Q = c0 + (P - c0) / s + (dx, dy)
            r2 = _bilinear(dist, Q[:, 0], Q[:, 1]) ** 2
            if config.min_cos <= -1:
                return r2
            # an outline point counts only against a mask edge that faces the same way: the edge of an
            # occluder across the object faces elsewhere (and costs the truncation, as a hidden point does)
            qx = _clamp(np.rint(Q[:, 0]).astype(np.int64), 0, w * f - 1)
            qy = _clamp(np.rint(Q[:, 1]).astype(np.int64), 0, h * f - 1)
            facing = (mask_normal[labels[qy, qx]] * sil_normal).sum(axis=1) >= config.min_cos
            return np.where(facing, r2, np.inf)

        moved = c0 - c_first  # the earlier rounds' shift: max_shift bounds the total

        def loss(x):
            s, dx, dy = x
            sx_, sy_ = moved[0] + dx, moved[1] + dy
            if not (lo * 0.999 <= s * scale_total <= hi * 1.001) or sx_ * sx_ + sy_ * sy_ > max_shift ** 2 * 1.0001:
                return np.inf
            first = float(np.minimum(residuals(s, dx, dy), tau2).mean())
            if not config.outside_weight:
                return first
            Qb = c0 + (B - (dx, dy) - c0) * s  # the mask's outline in the frame of the silhouette as rasterised
            over = (_bilinear(beyond, Qb[:, 0], Qb[:, 1]) / s) ** 2
            return first + config.outside_weight * float(np.minimum(over, out2).mean())

        if n_pts == 0:  # the first round searches the whole range; the next start where it ended
            grid = np.arange(lo, hi + 1e-9, config.scale_step)
            start = grid[int(np.argmin([loss((s, 0.0, 0.0)) for s in grid]))]
        else:
            start = 1.0
        res = minimize(loss, np.array([start, 0.0, 0.0]), method="Nelder-Mead",
                       options=dict(xatol=5e-4, fatol=1e-5, initial_simplex=np.array(
                           [[start, 0, 0], [start + 2 * config.scale_step, 0, 0], [start, f, 0], [start, 0, f]])))
        s, dx, dy = res.x if np.isfinite(res.fun) else (start, 0.0, 0.0)
        inl = float((residuals(s, dx, dy) < tau2).mean())
        n_pts = len(P)
        z = cur[2] * s
        cur = z * (Kf_inv @ np.array([c0[0] + dx, c0[1] + dy, 1.0]))
        cur = cur * (z / cur[2])
        scale_total = cur[2] / t[2]
    c_end = Kf @ cur
    shift_view = (c_end[:2] / c_end[2] - c_first) / f
    # the shift in image pixels: the view's map is a similarity, so its scale divides out
    shift_img = np.linalg.solve(A[:2, :2], shift_view)
    if not (lo * 0.999 < scale_total < hi * 1.001) or abs(scale_total - lo) < 1e-3 or abs(scale_total - hi) < 1e-3:
        return keep(f"the depth factor reached the searched range's bound ({scale_total:.3f})", scale_total, shift_img,
                    inl, n_pts)
    if inl < config.min_inliers:
        return keep(f"only {100 * inl:.0f}% of the outline fits the mask (at least {100 * config.min_inliers:.0f}% needed)",
                    scale_total, shift_img, inl, n_pts)
    return ContourFit(cur, True, "", float(scale_total), (float(shift_img[0]), float(shift_img[1])), inl, n_pts)
