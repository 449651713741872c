r"""A rotation search scored by the predicted mask, after the joint fit (``refine="search"``).

The joint fit (:mod:`pvbench.pvnet.joint`) is local: it starts at PnP's rotation
and may turn it by at most ``max_rotation_deg``. When the voted keypoints are
wrong together (a tilt of a small object and a few pixels of keypoint error
look alike), PnP's rotation is 40-60 degrees off, and no local fit reaches
the truth, although the silhouette of the estimate then visibly disagrees
with the network's own mask. This stage searches wider, in the way
render-and-compare refiners test pose hypotheses against the image:

1. **Hypotheses.** The joint fit's rotation itself and turned by each of
   ``len(angles_deg)`` angles about each of ``axes`` directions spread evenly
   over the sphere (a Fibonacci lattice), each with the translation that best
   fits the voted keypoints at that rotation (linear least squares).
2. **Screen.** Each hypothesis's silhouette is drawn in the view of the
   last crop (the mesh's vertices and seeded surface points splatted, small
   holes closed: 20x cheaper than rasterising its triangles) and scored
   against the predicted mask ``M``:
   ``|M \ S| / |M| + w * |S \ M| / |S|`` with ``w = screen_extra_weight``. A
   mask pixel outside the silhouette cannot be explained by any pose, while
   silhouette outside the mask may be occlusion, so the second term weighs
   less.
3. **Fit.** The ``starts`` best hypotheses each start a joint fit of their own
   (any rotation allowed: ``JointConfig.max_rotation_deg`` 180).
4. **Choice.** Of the joint fit's pose and those ``starts`` poses (their
   silhouettes now rasterised from the mesh's triangles), the one
   with the lowest score ``|M \ S| / |M| + extra_weight * |S \ M| / |S| +
   keypoint_weight * log(1 + e_kp)`` is kept, where ``e_kp`` is the keypoint
   term of the joint fit's cost (mean squared whitened reprojection error).

The joint fit's pose stands whenever it scores best; :class:`SearchFit`
says which pose was kept and carries the joint fit, which ``pvbench
evaluate`` also scores (rows ``:joint``).

**With an amodal mask** (``amodal``: a network's prediction of the object's
whole silhouette ``A``, its hidden parts included, from a model trained with
``--amodal``), the choice scores against ``A`` instead of ``M``:
``|A \ S| / |A| + amodal_extra_weight * |S \ A| / |S| + keypoint_weight * log(1 + e_kp)``,
so silhouette outside the object's whole extent is no longer excused as
occlusion. The screen and the fits keep the visible mask and its outline,
whose edges are observed (the amodal mask's hidden part is the network's
guess, too coarse for the outline term). Each candidate records both pairs
of terms (``miss`` / ``extra`` against ``M``, ``amodal_miss`` /
``amodal_extra`` against ``A``). An empty amodal mask leaves the choice to
``M``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

from pvbench.errors import PvbenchError
from pvbench.geometry.raster import rasterize_silhouette

from .contour import ContourConfig, mask_edges
from .joint import (JointConfig, JointFit, _angle_deg, fit_pose, hidden_keypoint_weights, surface_points,
                    whitened_keypoints)
from .pnp import PnPConfig, _rodrigues

__all__ = ["SearchConfig", "SearchFit", "keypoint_translation", "rotation_offsets", "search_pose",
           "splat_silhouette"]


@dataclass(frozen=True)
class SearchConfig:
    """Settings of the rotation search (module docstring).

    Attributes:
        axes: rotation axes, spread over the sphere.
        angles_deg: the angles the joint fit's rotation is turned by about each axis.
        starts: the best-screened hypotheses that each start a joint fit.
        screen_extra_weight: weight of the silhouette outside the mask when screening.
        extra_weight: the same weight when choosing between the fitted poses.
        keypoint_weight: weight of ``log(1 + keypoint term)`` when choosing.
        amodal_extra_weight: the weight of the silhouette outside the amodal mask when choosing by it.
    """

    axes: int = 30
    angles_deg: tuple[float, ...] = (15.0, 30.0, 45.0, 60.0, 90.0, 135.0, 180.0)
    starts: int = 3
    screen_extra_weight: float = 0.3
    extra_weight: float = 1.0
    keypoint_weight: float = 0.01
    amodal_extra_weight: float = 1.0

    def __post_init__(self):
        angles = tuple(self.angles_deg)
        ok = {"axes": isinstance(self.axes, int) and self.axes >= 1,
              "angles_deg": len(angles) >= 1 and all(0 < a <= 180 for a in angles),
              "starts": isinstance(self.starts, int) and 1 <= self.starts <= 1 + self.axes * len(angles),
              "screen_extra_weight": self.screen_extra_weight >= 0, "extra_weight": self.extra_weight >= 0,
              "keypoint_weight": self.keypoint_weight >= 0,
              "amodal_extra_weight": self.amodal_extra_weight >= 0}
        bad = [n for n, good in ok.items() if not good]
        if bad:
            raise PvbenchError(f"rotation search: bad {', '.join(f'{n}={getattr(self, n)!r}' for n in bad)} "
                               "(axes an integer >= 1, angles_deg in (0, 180], starts an integer from 1 to the number "
                               "of hypotheses, weights >= 0)")
        object.__setattr__(self, "angles_deg", tuple(float(a) for a in angles))


@dataclass(frozen=True)
class SearchFit:
    """The outcome of :func:`search_pose`.

    Attributes:
        R, t: the pose to use.
        accepted: a searched pose replaced the joint fit's (False: the joint fit's pose scored best).
        reason: why the joint fit's pose stands.
        chosen: the index into :func:`rotation_offsets` of the hypothesis kept (0: the joint fit's rotation
            fitted afresh; -1: the joint fit's pose).
        score: the chosen pose's score; joint_score: the joint fit's.
        rotation_deg: the angle between the chosen rotation and the joint fit's.
        joint: the joint fit (:meth:`JointFit.as_dict`), which ``pvbench evaluate`` scores as ``:joint``.
        joint_ms: its time.
        candidates: the poses compared, the joint fit's first: ``hypothesis`` (-1 for the joint fit's), ``R``,
            ``t``, ``miss`` (share of the mask outside the silhouette), ``extra`` (share of the silhouette
            outside the mask), ``keypoints`` (the keypoint term) and ``score``.
        first, first_ms: the joint fit's own first stage (the contour fit at PnP's rotation) and its time.
    """

    R: np.ndarray
    t: np.ndarray
    accepted: bool
    reason: str
    chosen: int
    score: float
    joint_score: float
    rotation_deg: float
    joint: dict
    joint_ms: float
    first: dict
    first_ms: float
    candidates: tuple = ()

    def as_dict(self) -> dict:
        out = asdict(self)
        out["R"] = [[float(v) for v in row] for row in self.R]
        out["t"] = [float(v) for v in self.t]
        out["candidates"] = [dict(c) for c in self.candidates]
        return out


def rotation_offsets(config: SearchConfig = SearchConfig()) -> np.ndarray:
    """``(1 + axes * len(angles_deg), 3, 3)`` rotations: the identity, then each angle about each of ``axes``
    Fibonacci-lattice axes."""
    n = config.axes
    i = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * i / n)
    azimuth = np.pi * (1 + 5 ** 0.5) * i
    axes = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], 1)
    return np.stack([np.eye(3)] + [_rodrigues(a * np.radians(g)) for g in config.angles_deg for a in axes])


def keypoint_translation(R: np.ndarray, keypoints_3d: np.ndarray, keypoints_2d: np.ndarray, K: np.ndarray,
                         weights: np.ndarray | None = None) -> np.ndarray:
    """The translation whose projection of ``R``-rotated keypoints best fits the voted ones (linear least
    squares of the projection equations, each multiplied by its depth; each keypoint's two equations
    weighted by ``weights``, when given)."""
    Xr = np.asarray(keypoints_3d, np.float64) @ R.T
    u = keypoints_2d[:, 0] - K[0, 2]
    v = keypoints_2d[:, 1] - K[1, 2]
    A = np.zeros((2 * len(Xr), 3))
    b = np.zeros(2 * len(Xr))
    A[0::2, 0], A[0::2, 2], b[0::2] = K[0, 0], -u, u * Xr[:, 2] - K[0, 0] * Xr[:, 0]
    A[1::2, 1], A[1::2, 2], b[1::2] = K[1, 1], -v, v * Xr[:, 2] - K[1, 1] * Xr[:, 1]
    if weights is not None:
        r = np.repeat(np.sqrt(np.asarray(weights, np.float64)), 2)
        A, b = A * r[:, None], b * r
    return np.linalg.lstsq(A, b, rcond=None)[0]


def splat_silhouette(K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray, width: int,
                     height: int) -> np.ndarray:
    """``(height, width)`` bool: the pixels that surface ``points`` (dense, model frame) project into at pose
    ``(R, t)``, one-pixel holes closed; an approximation of :func:`rasterize_silhouette` for screening."""
    p = (points @ R.T + t) @ K.T
    front = p[:, 2] > 1e-6
    uv = np.rint(p[front, :2] / p[front, 2:3]).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    out = np.zeros((height, width), np.uint8)
    out[uv[ok, 1], uv[ok, 0]] = 1
    return cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0


def search_pose(joint: JointFit, joint_ms: float, K: np.ndarray, image_to_view: np.ndarray,
                logit: torch.Tensor | np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                keypoints_3d: np.ndarray, keypoints_2d: np.ndarray, cov: np.ndarray,
                contour: ContourConfig = ContourConfig(), joint_config: JointConfig = JointConfig(),
                surface: np.ndarray | None = None, pnp: PnPConfig = PnPConfig(),
                config: SearchConfig = SearchConfig(), amodal: torch.Tensor | np.ndarray | None = None) -> SearchFit:
    """The joint fit's pose, or a pose from a wider rotation search that the predicted mask prefers (module
    docstring). Arguments as :func:`pvbench.pvnet.joint.fit_pose`'s, with ``joint`` its outcome; ``amodal``:
    the network's amodal-mask logit in the view's pixels (``logit``'s shape), which the choice then scores
    against, or None."""
    R0, t0 = np.asarray(joint.R, np.float64), np.asarray(joint.t, np.float64)

    def stand(reason: str, score=float("nan"), candidates=()) -> SearchFit:
        return SearchFit(R0.copy(), t0.copy(), False, reason, -1, float(score), float(score), 0.0,
                         joint.as_dict(), float(joint_ms), joint.first, joint.first_ms, tuple(candidates))

    K = np.asarray(K, np.float64)
    edges = mask_edges(logit, 1)
    if edges is None or not (np.all(np.isfinite(R0)) and np.all(np.isfinite(t0)) and t0[2] > 0):
        return stand("no mask outline or no pose to search from")
    M = edges.mask
    h, w = edges.view_hw
    A = None
    if amodal is not None:
        a = amodal.numpy() if isinstance(amodal, torch.Tensor) else np.asarray(amodal)
        if a.shape != M.shape:
            raise PvbenchError(f"rotation search: amodal logit of shape {a.shape}, expected the mask's {M.shape}")
        A = a > 0
        if not A.any():  # the network sees no object there: nothing to choose by, so the visible mask decides
            A = None
    Kv = np.vstack([np.asarray(image_to_view, np.float64), [0.0, 0.0, 1.0]]) @ K
    voted = whitened_keypoints(keypoints_3d, keypoints_2d, cov, pnp)
    if voted is None:
        return stand("fewer than 4 voted keypoints")
    X, mu, W = voted
    kp_weights = hidden_keypoint_weights(mu, M, image_to_view, 1, joint_config.hidden_keypoint_weight)
    if kp_weights is not None:  # a keypoint off the mask weighs less (JointConfig.hidden_keypoint_weight)
        W = W * np.sqrt(kp_weights)[:, None, None]
    n_mask = max(int(M.sum()), 1)
    points = surface if surface is not None else surface_points(vertices, faces, joint_config.samples)

    def parts(R: np.ndarray, t: np.ndarray, screen: bool = False) -> tuple[float, ...]:
        """Mask outside the silhouette (share of the mask), silhouette outside the mask (share of the
        silhouette), keypoint term; with an amodal mask (not when screening) the first two against it."""
        if screen:
            S = splat_silhouette(Kv, R, t, points, w, h)
        else:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            S = rasterize_silhouette(Kv, T, vertices, faces, w, h)
        p = (X @ R.T + t) @ K.T
        r = (W @ (p[:, :2] / p[:, 2:3] - mu)[:, :, None])[:, :, 0]
        out = (float((M & ~S).sum()) / n_mask, float((S & ~M).sum()) / max(int(S.sum()), 1),
               float((r ** 2).sum(1).mean()))
        if A is not None and not screen:
            out += (float((A & ~S).sum()) / max(int(A.sum()), 1), float((S & ~A).sum()) / max(int(S.sum()), 1))
        return out

    def choice(p: tuple[float, ...]) -> float:
        if A is not None:
            return p[3] + config.amodal_extra_weight * p[4] + config.keypoint_weight * np.log1p(p[2])
        return p[0] + config.extra_weight * p[1] + config.keypoint_weight * np.log1p(p[2])

    offsets = rotation_offsets(config)
    screened = []
    for i, D in enumerate(offsets):
        R = D @ R0
        t = keypoint_translation(R, X, mu, K, kp_weights)
        if not (np.all(np.isfinite(t)) and t[2] > 0.05 * t0[2]):
            continue
        miss, extra, _ = parts(R, t, screen=True)
        screened.append((miss + config.screen_extra_weight * extra, i, R, t))
    screened.sort(key=lambda s: s[0])
    wide = JointConfig(**{**asdict(joint_config), "max_rotation_deg": 180.0})
    candidates = []

    def compare(i: int, R: np.ndarray, t: np.ndarray) -> float:
        p = parts(R, t)
        score = float(choice(p))
        candidates.append({"hypothesis": int(i), "R": [[float(v) for v in row] for row in R],
                           "t": [float(v) for v in t], "miss": p[0], "extra": p[1], "keypoints": p[2], "score": score}
                          | ({"amodal_miss": p[3], "amodal_extra": p[4]} if A is not None else {}))
        return score

    best_score = joint_score = compare(-1, R0, t0)
    best = (-1, R0, t0)
    for _, i, R, t in screened[:config.starts]:
        fit = fit_pose(R, t, K, image_to_view, logit, vertices, faces, keypoints_3d, keypoints_2d, cov, contour,
                       wide, surface, pnp)
        if not (np.all(np.isfinite(fit.R)) and np.all(np.isfinite(fit.t)) and fit.t[2] > 0):
            continue
        score = compare(i, fit.R, fit.t)
        if score < best_score:
            best_score, best = score, (i, fit.R, fit.t)
    i, R, t = best
    if i < 0:
        return stand("the joint fit's pose scored best", joint_score, candidates)
    return SearchFit(np.asarray(R, np.float64).copy(), np.asarray(t, np.float64).copy(), True, "", int(i),
                     float(best_score), float(joint_score), _angle_deg(R0, R), joint.as_dict(), float(joint_ms),
                     joint.first, joint.first_ms, tuple(candidates))
