r"""Rotation and translation from the voted keypoints and the mask's outline together (``refine="joint"``).

The contour fit (:mod:`pvbench.pvnet.contour`) moves PnP's translation onto
the predicted mask's outline and keeps PnP's rotation, so after it the pose
is as good as the rotation; a wrong rotation also pulls the fitted
translation, since the silhouette it gives cannot lie on the outline. This
stage refines all six degrees of freedom against both kinds of evidence:

    E(R, t) = mean_k |W_k (pi(R X_k + t) - mu_k)|^2
              + contour_weight * mean_i min(D(pi_v(R Y_i + t)), tau)^2

The first term is the uncertainty-driven PnP's (``X_k`` the 3D keypoints,
``mu_k`` the voted ones, ``W_k`` their whitened inverse covariances, as
:mod:`pvbench.pvnet.pnp` weighs them); the second is the contour fit's
truncated, normal-gated outline distance in the view's pixels (``D``, the
distance to the predicted mask's outline, counted only where the mask edge
faces the way the silhouette does). ``Y_i`` are points of the object's
surface that project onto the silhouette's outline at the current pose (its
contour generator, taken from a fixed, seeded sample of the surface): under
a small change of pose they stay on the outline to first order, as
edge-based trackers assume. Each round re-rasterises the silhouette at the
pose and re-selects ``Y_i``, then minimises ``E`` over a rotation vector and
a translation step (least squares, from the round's pose). The contour fit
then runs again at the new rotation (its outside term, which needs the
silhouette itself, is not part of ``E``).

The joint stage starts from the contour fit at PnP's rotation, or from PnP's
pose where that fit was refused (a rotation far enough off leaves no
translation whose silhouette fits). The result is kept only when the rotation
moved by at most ``max_rotation_deg`` from PnP's and the final translation
fit was accepted; otherwise the contour fit at PnP's rotation stands (or
PnP's pose, when that one was refused too), and :class:`JointFit` says why.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
from scipy.optimize import least_squares

from pvbench.errors import PvbenchError
from pvbench.geometry.raster import rasterize_silhouette

from .contour import (ContourConfig, ContourFit, _bilinear, _clamp, _outline, _supersampled_intrinsics, fit_translation,
                      mask_edges)
from .pnp import PnPConfig, _rodrigues, _whitening

__all__ = ["JointConfig", "JointFit", "fit_pose", "hidden_keypoint_weights", "keypoints_on_mask", "surface_points",
           "surface_samples", "whitened_keypoints"]


@dataclass(frozen=True)
class JointConfig:
    """Settings of the joint fit (lengths in pixels of the view before supersampling).

    Attributes:
        contour_weight: weight of the outline term against the keypoint term.
        rounds: rasterise, select the outline's surface points and fit, this many times.
        band: surface points whose projection lies within this of the silhouette's outline are its points.
        samples: surface points sampled on the mesh (seeded, area-weighted).
        max_rotation_deg: a fit that turns the object further than this from PnP's rotation is refused.
        hidden_keypoint_weight: the weight, in the keypoint term (and in the rotation search's), of a voted
            keypoint that lies outside the predicted mask (1: every keypoint alike). Such a keypoint is voted
            by rays that all come from one side of it, and ray intersections there are pulled towards the
            mask.
    """

    contour_weight: float = 64.0
    rounds: int = 2
    band: float = 0.5
    samples: int = 8000
    max_rotation_deg: float = 30.0
    hidden_keypoint_weight: float = 1.0

    def __post_init__(self):
        ok = {"contour_weight": self.contour_weight >= 0, "rounds": isinstance(self.rounds, int) and self.rounds >= 1,
              "band": self.band > 0, "samples": isinstance(self.samples, int) and self.samples >= 100,
              "max_rotation_deg": 0 < self.max_rotation_deg <= 180,
              "hidden_keypoint_weight": 0 < self.hidden_keypoint_weight <= 1}
        bad = [n for n, good in ok.items() if not good]
        if bad:
            raise PvbenchError(f"joint fit: bad {', '.join(f'{n}={getattr(self, n)!r}' for n in bad)} "
                               "(contour_weight >= 0, rounds an integer >= 1, band > 0, samples an integer >= 100, "
                               "0 < max_rotation_deg <= 180, 0 < hidden_keypoint_weight <= 1)")


@dataclass(frozen=True)
class JointFit:
    """The outcome of :func:`fit_pose`.

    Attributes:
        R, t: the pose to use.
        accepted: the joint fit passed its checks (else ``R`` is PnP's and ``t`` the contour fit's outcome).
        reason: why it was not accepted.
        rotation_deg: how far the joint fit turned PnP's rotation.
        points: outline surface points of the last round.
        contour: the final translation fit (:meth:`ContourFit.as_dict`; the first one's where none ran).
        first: the contour fit at PnP's rotation (:meth:`ContourFit.as_dict`), the first stage, which
            ``pvbench evaluate`` also scores (``:contour``).
        first_ms: its time.
    """

    R: np.ndarray
    t: np.ndarray
    accepted: bool
    reason: str
    rotation_deg: float
    points: int
    contour: dict
    first: dict
    first_ms: float

    def as_dict(self) -> dict:
        out = asdict(self)
        out["R"] = [[float(v) for v in row] for row in self.R]
        out["t"] = [float(v) for v in self.t]
        return out


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` seeded samples spread over the mesh's surface (area-weighted): each one's face index and its
    barycentric coordinates ``u``, ``v`` along the face's second and third vertex (``u + v <= 1``)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return pick, u, v


def surface_points(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` points spread over the mesh's surface (:func:`surface_samples`), and its vertices."""
    V = np.asarray(vertices, np.float64)
    tri = V[np.asarray(faces, np.int64)]
    pick, u, v = surface_samples(V, faces, n, seed)
    P = tri[pick, 0] + u[:, None] * (tri[pick, 1] - tri[pick, 0]) + v[:, None] * (tri[pick, 2] - tri[pick, 0])
    return np.concatenate([V, P])


def whitened_keypoints(keypoints_3d: np.ndarray, keypoints_2d: np.ndarray, cov: np.ndarray,
                       pnp: PnPConfig = PnPConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The voted keypoints the fits use: ``(X, mu, W)``, the 3D keypoints, their votes and the whitening
    matrices of the votes' covariances (as the uncertainty-driven PnP weighs them), for the keypoints with a
    finite vote and covariance; None with fewer than 4."""
    X = np.asarray(keypoints_3d, np.float64)
    mu = np.asarray(keypoints_2d, np.float64)
    C = np.asarray(cov, np.float64)
    use = np.isfinite(mu).all(1) & np.isfinite(C).all((1, 2))
    if use.sum() < 4:
        return None
    return X[use], mu[use], _whitening(C[use], pnp.cov_floor_px2)


def keypoints_on_mask(mu: np.ndarray, mask: np.ndarray, image_to_view: np.ndarray, f: int) -> np.ndarray:
    """``(K,)`` bool: which voted keypoints ``mu`` (image pixels) lie on ``mask``, the predicted mask in the
    view at ``f`` times its resolution."""
    A = np.vstack([np.asarray(image_to_view, np.float64), [0.0, 0.0, 1.0]])
    qi = np.rint((np.c_[mu, np.ones(len(mu))] @ _supersampled_intrinsics(A, f).T)[:, :2]).astype(np.int64)
    h, w = mask.shape
    inside = (qi[:, 0] >= 0) & (qi[:, 0] < w) & (qi[:, 1] >= 0) & (qi[:, 1] < h)
    on_mask = np.zeros(len(mu), bool)
    on_mask[inside] = mask[qi[inside, 1], qi[inside, 0]]
    return on_mask


def hidden_keypoint_weights(mu: np.ndarray, mask: np.ndarray, image_to_view: np.ndarray, f: int,
                            weight: float) -> np.ndarray | None:
    """``(K,)`` weights of the voted keypoints in the fits' squared keypoint terms: ``weight`` for a keypoint
    off ``mask`` (:func:`keypoints_on_mask`), 1 on it; None where ``weight`` is 1 (every keypoint alike)."""
    if weight == 1.0:
        return None
    return np.where(keypoints_on_mask(mu, mask, image_to_view, f), 1.0, weight)


def _proj(Km: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    """``(N, 2)`` pixels of camera-frame points under a general 3x3 intrinsic matrix."""
    p = Xc @ Km.T
    return p[:, :2] / p[:, 2:3]


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def fit_pose(R: np.ndarray, t: np.ndarray, K: np.ndarray, image_to_view: np.ndarray,
             logit: torch.Tensor | np.ndarray, vertices: np.ndarray, faces: np.ndarray,
             keypoints_3d: np.ndarray, keypoints_2d: np.ndarray, cov: np.ndarray,
             contour: ContourConfig = ContourConfig(), config: JointConfig = JointConfig(),
             surface: np.ndarray | None = None, pnp: PnPConfig = PnPConfig()) -> JointFit:
    """PnP's pose refined by its keypoints and the predicted mask's outline together (module docstring).

    Args:
        R, t: PnP's pose (model to camera, metres).
        K: the image's intrinsics; image_to_view: the 2x3 similarity from image to view pixels.
        logit: ``(h, w)`` foreground-minus-background logit of the view.
        vertices, faces: the object's mesh (metres).
        keypoints_3d: ``(K, 3)``; keypoints_2d: ``(K, 2)`` voted (image pixels, NaN: none);
            cov: ``(K, 2, 2)`` their covariances (px^2).
        surface: :func:`surface_points` of the mesh (computed when None).
    """
    R = np.asarray(R, np.float64)
    start = time.perf_counter()
    f = contour.supersample
    edges = mask_edges(logit, f)  # the mask's outline, shared by every fit below
    first = fit_translation(R, t, K, image_to_view, logit, vertices, faces, contour, edges)
    first_ms = 1000 * (time.perf_counter() - start)

    def keep(reason: str, rotation=0.0, points=0) -> JointFit:
        return JointFit(R.copy(), first.t.copy(), False, reason, float(rotation), points, first.as_dict(),
                        first.as_dict(), first_ms)

    if edges is None or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0):
        return keep(f"no contour to fit ({first.reason})")
    h, w = edges.view_hw
    A = np.vstack([np.asarray(image_to_view, np.float64), [0.0, 0.0, 1.0]])
    K = np.asarray(K, np.float64)
    Kf = _supersampled_intrinsics(A @ K, f)
    voted = whitened_keypoints(keypoints_3d, keypoints_2d, cov, pnp)
    if voted is None:
        return keep("fewer than 4 voted keypoints")
    X, mu, W = voted
    kp_weights = hidden_keypoint_weights(mu, edges.mask, image_to_view, f, config.hidden_keypoint_weight)
    if kp_weights is not None:  # a keypoint off the mask weighs less in the squared term
        W = W * np.sqrt(kp_weights)[:, None, None]
    Y_all = surface if surface is not None else surface_points(vertices, faces, config.samples)
    tau = contour.tau * f
    w_kp = 1.0 / np.sqrt(len(X))
    cur_R, cur_t = R.copy(), first.t.copy()  # PnP's translation where the contour fit at PnP's rotation failed
    T = np.eye(4)
    n_pts = 0
    for _ in range(config.rounds):
        T[:3, :3], T[:3, 3] = cur_R, cur_t
        sil = rasterize_silhouette(Kf, T, vertices, faces, w * f, h * f)
        outline = _outline(sil)
        if outline.sum() < 8:
            return keep("the silhouette has no outline in the view")
        d_out, lab = cv2.distanceTransformWithLabels((~outline).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        sy, sx = np.gradient(cv2.GaussianBlur(sil.astype(np.float64), (0, 0), f / 2))
        oy, ox = np.nonzero(outline)
        sil_normal = np.zeros((lab.max() + 1, 2))
        g = -np.stack([sx[oy, ox], sy[oy, ox]], 1)
        sil_normal[lab[oy, ox]] = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        Yc = Y_all @ cur_R.T + cur_t
        q = _proj(Kf, Yc)
        inside = (q[:, 0] >= 0) & (q[:, 0] <= w * f - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h * f - 1) & (Yc[:, 2] > 0)
        qi = np.rint(q[inside]).astype(np.int64)
        near = np.zeros(len(q), bool)
        near[np.flatnonzero(inside)] = d_out[qi[:, 1], qi[:, 0]] <= config.band * f
        Y = Y_all[near]
        if len(Y) < 8:
            return keep("too few surface points on the silhouette's outline")
        qn = np.rint(q[near]).astype(np.int64)
        n_y = sil_normal[lab[qn[:, 1], qn[:, 0]]]  # the outline's normal where each point projects
        w_c = np.sqrt(config.contour_weight / len(Y))
        R_round, t_round = cur_R.copy(), cur_t.copy()

        def residuals(x):
            Rx = _rodrigues(x[:3]) @ R_round
            tx = t_round + x[3:]
            e = (W @ (_proj(K, X @ Rx.T + tx) - mu)[:, :, None])[:, :, 0].reshape(-1) * w_kp
            Q = _proj(Kf, Y @ Rx.T + tx)
            d = _bilinear(edges.dist, Q[:, 0], Q[:, 1])
            qx = _clamp(np.rint(Q[:, 0]).astype(np.int64), 0, w * f - 1)
            qy = _clamp(np.rint(Q[:, 1]).astype(np.int64), 0, h * f - 1)
            facing = (edges.normal[edges.labels[qy, qx]] * n_y).sum(1) >= contour.min_cos
            d = np.where(facing, np.minimum(d, tau), tau) / f
            return np.concatenate([e, w_c * d])

        scale = np.array([1e-2, 1e-2, 1e-2, 1e-3, 1e-3, 1e-3 * max(cur_t[2], 0.1)])
        res = least_squares(residuals, np.zeros(6), method="trf", x_scale=scale, diff_step=1e-4,
                            xtol=1e-8, ftol=1e-8, max_nfev=200)
        cur_R = _rodrigues(res.x[:3]) @ R_round
        cur_t = t_round + res.x[3:]
        n_pts = len(Y)
    U, _, Vt = np.linalg.svd(cur_R)
    cur_R = U @ Vt
    turned = _angle_deg(R, cur_R)
    if turned > config.max_rotation_deg:
        return keep(f"the rotation moved {turned:.1f} deg from PnP's (at most {config.max_rotation_deg:g})", turned, n_pts)
    final: ContourFit = fit_translation(cur_R, cur_t, K, image_to_view, logit, vertices, faces, contour, edges)
    if not final.accepted:
        return keep(f"the contour fit at the new rotation was refused ({final.reason})", turned, n_pts)
    return JointFit(cur_R, final.t.copy(), True, "", turned, n_pts, final.as_dict(), first.as_dict(), first_ms)
