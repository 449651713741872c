r"""Pose from voted keypoints: EPnP, then (uncertainty-driven) Levenberg-Marquardt.

Methods (``method=``):

* ``"uncertainty"`` (both papers; PVNet's uncertainty-driven PnP): minimise
  :math:`\sum_k (\tilde x_k - \mu_k)^T \Sigma_k^{-1} (\tilde x_k - \mu_k)`,
  :math:`\tilde x_k = \pi(R X_k + t)`, over ``R, t``. The residuals are
  whitened, :math:`r_k = W_k (\tilde x_k - \mu_k)` with
  :math:`W_k^T W_k = (\Sigma_k + \sigma_0^2 I)^{-1}`; ``sigma_0^2`` is
  ``PnPConfig.cov_floor_px2``, which keeps a zero covariance (a perfect vector
  field) usable and bounds any keypoint's weight.
* ``"plain"``: the same LM on unwhitened pixel residuals (``Sigma_k = I``),
  i.e. the maximum-likelihood pose under isotropic noise.
* ``"epnp"``: OpenCV's EPnP alone.

All start from ``cv2.solvePnP(..., flags=SOLVEPNP_EPNP)`` (at least 4 points).
The LM is pvbench's own (numpy, 6 parameters): the state is ``(R, t)``; a step
``(omega, dt)`` updates ``R <- Rodrigues(omega) R``, ``t <- t + dt``, with the
analytic Jacobian of the pinhole projection; damping ``lambda * diag(J^T J)``.

A pose exists (``PoseResult.has_pose``, ``R`` and ``t`` set) when it is
finite and every 3D keypoint and the object centre (the model origin) are at
least ``min_depth_m`` in front of the camera; such a pose is scored, as PVNet
and bop_toolkit score every estimate. It is also *accepted*
(``PoseResult.ok``) when the RMS reprojection error of the keypoints used is
at most ``max_reproj_error_px``: a diagnostic verdict (the uncertainty-driven
PnP may rightly down-weight one bad keypoint and leave a large unweighted
RMS), kept with its reason but not a reason to drop the pose. Degenerate inputs are
rejected *before* OpenCV is called: fewer than 4 usable keypoints, fewer than 4
distinct 3D points, collinear 3D points, or collinear 2D points (OpenCV's EPnP
reports success on collinear points with reprojection errors in the thousands
of pixels). A rejection is a :class:`PoseResult` with ``ok`` False and the
reason, never an exception.

Example:
    >>> import numpy as np
    >>> from pvbench.geometry.camera import LINEMOD_CAMERA, project_points
    >>> X = np.array([[0, 0, 0], [.05, 0, 0], [0, .05, 0], [0, 0, .05], [.03, .03, .03]])
    >>> T = np.eye(4); T[:3, 3] = [0.02, -0.01, 0.6]
    >>> uv = project_points(LINEMOD_CAMERA.K, T, X)
    >>> res = solve_pnp(X, uv, LINEMOD_CAMERA.K, method="plain")
    >>> res.ok, bool(np.allclose(res.t, T[:3, 3], atol=1e-6))
    (True, True)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from pvbench.errors import PvbenchError
from pvbench.geometry.transforms import make_transform

from .filters import get_pixel_filter
from .voting import KeypointVotes, VotingConfig, vote_keypoints

__all__ = [
    "PnPConfig",
    "PoseEstimate",
    "PoseResult",
    "estimate_pose_from_outputs",
    "solve_pnp",
    "solve_pose",
]

Method = Literal["uncertainty", "plain", "epnp"]
METHODS = ("uncertainty", "plain", "epnp")


@dataclass(frozen=True)
class PnPConfig:
    """Settings of :func:`solve_pnp`.

    Attributes:
        max_reproj_error_px: accept a pose only if the RMS distance between the
            reprojected 3D keypoints and the 2D keypoints used is at most this.
            A correct pose from PVNet-quality keypoints is at a few pixels; a
            degenerate EPnP solution is at hundreds to thousands.
        min_depth_m: every 3D keypoint and the model origin must have
            ``z >= min_depth_m`` in the camera frame.
        cov_floor_px2: ``sigma_0^2`` added to every covariance (px^2).
        lm_max_iters: most LM iterations.
        lm_tol: stop when the relative cost decrease or the step is below this.
        collinear_tol: point sets whose second singular value (centred) is at
            most this fraction of the first count as collinear (3D and 2D).
        min_keypoints: fewest usable keypoints (EPnP needs 4).
    """

    max_reproj_error_px: float = 15.0
    min_depth_m: float = 1e-3
    cov_floor_px2: float = 0.25
    lm_max_iters: int = 30
    lm_tol: float = 1e-8
    collinear_tol: float = 1e-3
    min_keypoints: int = 4

    def __post_init__(self) -> None:
        for name in ("max_reproj_error_px", "cov_floor_px2", "collinear_tol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise PvbenchError(f"PnP config '{name}' must be a positive number, got {v!r}")
        if not math.isfinite(self.min_depth_m):
            raise PvbenchError(f"PnP config 'min_depth_m' must be finite, got {self.min_depth_m!r}")
        if not (isinstance(self.lm_max_iters, int) and self.lm_max_iters >= 0):
            raise PvbenchError(f"PnP config 'lm_max_iters' must be an integer >= 0, got {self.lm_max_iters!r}")
        if not (isinstance(self.min_keypoints, int) and self.min_keypoints >= 4):
            raise PvbenchError(f"PnP config 'min_keypoints' must be an integer >= 4, got {self.min_keypoints!r}")
        if not (math.isfinite(self.lm_tol) and self.lm_tol >= 0):
            raise PvbenchError(f"PnP config 'lm_tol' must be >= 0, got {self.lm_tol!r}")


@dataclass(frozen=True)
class PoseResult:
    """A pose, or "no pose" with the reason.

    Attributes:
        ok: whether a pose was accepted (every check, the reprojection bound included).
        R: ``(3, 3)`` float64 rotation (model to camera), ``None`` without a
            pose; set for a pose rejected only by the reprojection bound.
        t: ``(3,)`` float64 translation in the 3D keypoints' unit (metres), as ``R``.
        reason: ``""`` when ok, else why there is no pose or why it was not accepted.
        reproj_error_px: RMS reprojection error of the keypoints used (NaN
            when no pose was computed; set for a pose rejected by the bound).
        reproj_errors_px: ``(K,)`` per keypoint (NaN for keypoints not used or
            without a pose).
        n_keypoints: keypoints used.
        method: the method asked for.
        iterations: LM iterations run.
    """

    ok: bool
    R: np.ndarray | None
    t: np.ndarray | None
    reason: str
    reproj_error_px: float
    reproj_errors_px: np.ndarray
    n_keypoints: int
    method: str
    iterations: int = 0

    @property
    def has_pose(self) -> bool:
        """A finite pose in front of the camera exists (accepted or not)."""
        return self.R is not None and self.t is not None

    @property
    def T_m2c(self) -> np.ndarray | None:
        """``(4, 4)`` model-to-camera pose, ``None`` without a pose."""
        return make_transform(self.R, self.t) if self.has_pose else None


def _fail(reason: str, k: int, method: str, n: int = 0, errs: np.ndarray | None = None, rms: float = math.nan,
          iterations: int = 0, R: np.ndarray | None = None, t: np.ndarray | None = None) -> PoseResult:
    return PoseResult(
        ok=False, R=R, t=t, reason=reason, reproj_error_px=rms,
        reproj_errors_px=np.full(k, np.nan) if errs is None else errs, n_keypoints=n, method=method,
        iterations=iterations,
    )


def _as_numpy(x: ArrayLike | Tensor | None, dtype=np.float64) -> np.ndarray | None:
    if x is None:
        return None
    if isinstance(x, Tensor):
        x = x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=dtype)


def _collinear(points: np.ndarray, tol: float) -> bool:
    """True when the centred points' 2nd singular value <= tol * the 1st (or all coincide)."""
    c = points - points.mean(0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[0] <= 0 or s[1] <= tol * s[0])


def _n_distinct(points: np.ndarray, tol: float) -> int:
    """Number of points not within ``tol`` of an earlier one."""
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    dup = np.triu(d <= tol, 1).any(0)
    return int((~dup).sum())


def _project(Kc: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 2)`` pixels and ``(N, 3)`` camera-frame points (callers check ``z > 0``)."""
    Xc = X @ R.T + t
    z = Xc[:, 2]
    iz = 1.0 / np.where(np.abs(z) > 1e-300, z, 1e-300)
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    uv = np.empty((X.shape[0], 2))
    uv[:, 0] = Kc[0, 0] * x + Kc[0, 1] * y + Kc[0, 2]
    uv[:, 1] = Kc[1, 1] * y + Kc[1, 2]
    return uv, Xc


def _whitening(cov: np.ndarray, floor: float) -> np.ndarray:
    """``(N, 2, 2)`` ``W`` with ``W^T W = (Sigma + floor I)^-1`` for ``cov`` ``(N, 2, 2)``.

    ``Sigma`` is symmetrised and its eigenvalues clipped at 0 first.
    """
    S = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    lam, Q = np.linalg.eigh(S)
    lam = np.clip(lam, 0.0, None) + floor
    # W = diag(1/sqrt(lam)) Q^T
    return (Q / np.sqrt(lam)[:, None, :]).transpose(0, 2, 1)


def _rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (3,)."""
    return cv2.Rodrigues(np.ascontiguousarray(omega, dtype=np.float64).reshape(3, 1))[0]


def _residuals(Kc, R, t, X, uv, W) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals ``(2N,)`` (``W`` None: unwhitened) and camera-frame points."""
    proj, Xc = _project(Kc, R, t, X)
    e = proj - uv
    if W is not None:
        e = (W @ e[:, :, None])[:, :, 0]
    return e.reshape(-1), Xc


def _jacobian(Kc: np.ndarray, R: np.ndarray, X: np.ndarray, Xc: np.ndarray, W: np.ndarray | None) -> np.ndarray:
    """``(2N, 6)`` Jacobian of the whitened residuals wrt ``(omega, dt)`` (``W`` None: identity)."""
    n = X.shape[0]
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    iz = 1.0 / z
    fx, s, fy = Kc[0, 0], Kc[0, 1], Kc[1, 1]
    Jp = np.zeros((n, 2, 3))
    Jp[:, 0, 0] = fx * iz
    Jp[:, 0, 1] = s * iz
    Jp[:, 0, 2] = -(fx * x + s * y) * iz * iz
    Jp[:, 1, 1] = fy * iz
    Jp[:, 1, 2] = -fy * y * iz * iz
    RX = X @ R.T
    # d(RX)/d omega = -[RX]_x
    S = np.zeros((n, 3, 3))
    S[:, 0, 1], S[:, 0, 2] = RX[:, 2], -RX[:, 1]
    S[:, 1, 0], S[:, 1, 2] = -RX[:, 2], RX[:, 0]
    S[:, 2, 0], S[:, 2, 1] = RX[:, 1], -RX[:, 0]
    WJ = Jp if W is None else W @ Jp
    J = np.concatenate([WJ @ S, WJ], axis=2)
    return J.reshape(2 * n, 6)


def _levenberg_marquardt(
    Kc: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray, uv: np.ndarray, W: np.ndarray | None,
    max_iters: int, tol: float, min_depth: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    r, Xc = _residuals(Kc, R, t, X, uv, W)
    cost = float(r @ r)
    if not math.isfinite(cost):
        return R, t, 0
    lam = 1e-3
    it = 0
    for it in range(1, max_iters + 1):
        J = _jacobian(Kc, R, X, Xc, W)
        g = J.T @ r
        if cost <= 1e-20 or float(np.abs(g).max()) <= 1e-14:
            it -= 1
            break
        Hm = J.T @ J
        improved = False
        while lam < 1e12:
            A = Hm + lam * np.diag(np.diag(Hm) + 1e-12)
            try:
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            R_new = _rodrigues(step[:3]) @ R
            t_new = t + step[3:]
            r_new, Xc_new = _residuals(Kc, R_new, t_new, X, uv, W)
            cost_new = float(r_new @ r_new)
            if math.isfinite(cost_new) and cost_new < cost and np.all(Xc_new[:, 2] > min_depth):
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        decrease = cost - cost_new
        R, t, r, Xc = R_new, t_new, r_new, Xc_new
        cost = cost_new
        if decrease <= tol * max(cost, 1e-300) or np.linalg.norm(step) <= tol:
            break
    # re-orthonormalise against drift
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return R, t, it


def solve_pnp(
    keypoints_3d: ArrayLike | Tensor,
    keypoints_2d: ArrayLike | Tensor,
    K_cam: ArrayLike,
    *,
    cov: ArrayLike | Tensor | None = None,
    valid: ArrayLike | Tensor | None = None,
    method: Method = "uncertainty",
    config: PnPConfig = PnPConfig(),
) -> PoseResult:
    """Pose from 2D-3D keypoint correspondences (module docstring).

    Args:
        keypoints_3d: ``(K, 3)`` model-frame keypoints (metres).
        keypoints_2d: ``(K, 2)`` pixel keypoints (``mu_k``); NaN rows are unused.
        K_cam: ``(3, 3)`` intrinsics.
        cov: ``(K, 2, 2)`` px^2, used by ``"uncertainty"`` (``None``: identity,
            i.e. plain). Keypoints with a non-finite covariance are unused.
        valid: optional ``(K,)`` bool of keypoints to use.
        method: ``"uncertainty"``, ``"plain"`` or ``"epnp"``.
        config: :class:`PnPConfig`.

    Returns:
        :class:`PoseResult`.

    Raises:
        PvbenchError: on malformed shapes or an unknown method (a programming
            or user error, not a degenerate input).
    """
    if method not in METHODS:
        raise PvbenchError(f"unknown PnP method '{method}'; known: {', '.join(METHODS)}")
    X = _as_numpy(keypoints_3d)
    uv = _as_numpy(keypoints_2d)
    Kc = _as_numpy(K_cam)
    if X.ndim != 2 or X.shape[1] != 3 or uv.shape != (X.shape[0], 2):
        raise PvbenchError(
            f"keypoints_3d must be (K, 3) and keypoints_2d (K, 2), got {X.shape} and {uv.shape}"
        )
    if Kc.shape != (3, 3) or not np.all(np.isfinite(Kc)):
        raise PvbenchError(f"K_cam must be a finite (3, 3) matrix, got {Kc.shape}")
    k = X.shape[0]
    use = np.isfinite(uv).all(1) & np.isfinite(X).all(1)
    C = None
    if method == "uncertainty" and cov is not None:
        C = _as_numpy(cov)
        if C.shape != (k, 2, 2):
            raise PvbenchError(f"cov must be (K, 2, 2) = ({k}, 2, 2), got {C.shape}")
        use &= np.isfinite(C).all((1, 2))
    if valid is not None:
        v = _as_numpy(valid, dtype=bool).reshape(-1)
        if v.shape != (k,):
            raise PvbenchError(f"valid must be (K,) = ({k},), got {v.shape}")
        use &= v
    n = int(use.sum())
    if n < config.min_keypoints:
        return _fail(f"too few usable keypoints: {n} of {k} (need >= {config.min_keypoints})", k, method, n)
    Xu, uvu = X[use], uv[use]
    scale3 = float(np.abs(Xu - Xu.mean(0)).max())
    if _n_distinct(Xu, 1e-9 * max(scale3, 1e-12)) < config.min_keypoints or scale3 == 0:
        return _fail(f"fewer than {config.min_keypoints} distinct 3D keypoints", k, method, n)
    if _collinear(Xu, config.collinear_tol):
        return _fail("3D keypoints are collinear", k, method, n)
    if _collinear(uvu, config.collinear_tol):
        return _fail("2D keypoints are collinear (degenerate view or votes)", k, method, n)

    try:
        ok, rvec, tvec = cv2.solvePnP(
            np.ascontiguousarray(Xu), np.ascontiguousarray(uvu), Kc, None, flags=cv2.SOLVEPNP_EPNP
        )
    except cv2.error as exc:  # pragma: no cover - OpenCV rejects inputs we already check
        return _fail(f"EPnP failed: {str(exc).strip().splitlines()[-1]}", k, method, n)
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return _fail("EPnP found no solution", k, method, n)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3).astype(np.float64)
    iters = 0
    if method != "epnp" and config.lm_max_iters > 0:
        W = _whitening(C[use], config.cov_floor_px2) if C is not None else None
        R, t, iters = _levenberg_marquardt(Kc, R, t, Xu, uvu, W, config.lm_max_iters, config.lm_tol, config.min_depth_m)

    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return _fail("pose is not finite", k, method, n, iterations=iters)
    Xall = X[np.isfinite(X).all(1)]
    depth = (Xall @ R.T + t)[:, 2]
    if t[2] < config.min_depth_m or np.any(depth < config.min_depth_m):
        return _fail(
            f"pose puts {'the object centre' if t[2] < config.min_depth_m else 'keypoints'} behind the camera "
            f"(min z {min(float(t[2]), float(depth.min())):.4g} < {config.min_depth_m:g})",
            k, method, n, iterations=iters,
        )
    proj, _ = _project(Kc, R, t, X)
    errs = np.where(use, np.linalg.norm(proj - uv, axis=1), np.nan)
    rms = float(np.sqrt(np.mean(errs[use] ** 2)))
    if not rms <= config.max_reproj_error_px:
        return _fail(
            f"reprojection error {rms:.3g} px exceeds {config.max_reproj_error_px:g} px", k, method, n, errs, rms, iters,
            R=R, t=t,
        )
    return PoseResult(True, R, t, "", rms, errs, n, method, iters)


def solve_pose(
    keypoints_3d: ArrayLike | Tensor,
    votes: KeypointVotes,
    K_cam: ArrayLike,
    *,
    method: Method = "uncertainty",
    config: PnPConfig = PnPConfig(),
) -> PoseResult:
    """:func:`solve_pnp` on voted keypoints: their ``mean``, ``cov`` and ``valid``.

    When too few keypoints are valid the reason names the voting's reasons.
    """
    res = solve_pnp(
        keypoints_3d, votes.mean, K_cam, cov=votes.cov, valid=votes.valid, method=method, config=config
    )
    if not res.ok and res.n_keypoints < config.min_keypoints and votes.reason:
        res = _fail(f"{res.reason}; {votes.reason}", res.reproj_errors_px.shape[0], method, res.n_keypoints)
    return res


@dataclass(frozen=True)
class PoseEstimate:
    """What :func:`estimate_pose_from_outputs` returns: the votes and the pose."""

    votes: KeypointVotes
    pose: PoseResult

    @property
    def ok(self) -> bool:
        return self.pose.ok


def _single(t: Tensor, name: str, ndim: int) -> Tensor:
    if t.ndim == ndim + 1:
        if t.shape[0] != 1:
            raise PvbenchError(f"outputs['{name}'] holds a batch of {t.shape[0]}; pass one image")
        return t[0]
    if t.ndim != ndim:
        raise PvbenchError(f"outputs['{name}'] must have {ndim} or {ndim + 1} dims, got {tuple(t.shape)}")
    return t


def estimate_pose_from_outputs(
    outputs: Mapping[str, Tensor],
    keypoints_3d: ArrayLike | Tensor,
    K_cam: ArrayLike,
    *,
    variant: str = "pvnet",
    voting_config: VotingConfig = VotingConfig(),
    pnp_config: PnPConfig = PnPConfig(),
    method: Method = "uncertainty",
    generator: torch.Generator,
) -> PoseEstimate:
    """Network outputs of one image -> votes and pose (for a ``Predictor``).

    Args:
        outputs: ``seg`` logits ``([1,] 2, H, W)`` (object where channel 1 >
            channel 0), ``vertex`` ``([1,] 2K, H, W)`` and, for ``pvnet-vc`` /
            ``cos-pvnet``, ``conf`` ``([1,] K, H, W)``.
        keypoints_3d: ``(K, 3)`` model keypoints (metres), in the network's order.
        K_cam: ``(3, 3)`` intrinsics of the image the outputs are in.
        variant: a variant name (it votes with its pixel filter) or a pixel filter name
            (:data:`pvbench.pvnet.filters.PIXEL_FILTERS`).
        voting_config, pnp_config: settings.
        method: PnP method.
        generator: voting's random source.
    """
    flt = get_pixel_filter(variant)
    for name in ("seg", "vertex"):
        if name not in outputs:
            raise PvbenchError(f"network outputs lack '{name}'")
    seg = _single(outputs["seg"], "seg", 3)
    if seg.shape[0] != 2:
        raise PvbenchError(f"outputs['seg'] must have 2 channels (background, object), got {seg.shape[0]}")
    vertex = _single(outputs["vertex"], "vertex", 3)
    conf = outputs.get("conf")
    if conf is not None:
        conf = _single(conf, "conf", 3)
    elif flt.needs_conf:
        raise PvbenchError(f"variant '{flt.name}' needs outputs['conf'], which the network did not return")
    mask = seg[1] > seg[0]
    votes = vote_keypoints(mask, vertex, conf if flt.needs_conf else None, voting_config, generator, variant=flt)
    pose = solve_pose(keypoints_3d, votes, K_cam, method=method, config=pnp_config)
    return PoseEstimate(votes, pose)
