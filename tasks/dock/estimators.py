"""Pose estimators for the docking loop: a trained model, the oracle, the truth (with noise), none.

Each takes a :class:`Frame` (one camera tick) and returns the target's pose
in the camera, ``T_m2c`` (4, 4), or None (no estimate this tick):

* ``MODEL_DIR``: a trained network through :class:`pvbench.pvnet.predict.Predictor`,
  as ``pvbench predict`` runs it; a "no pose" is a tick without an estimate.
* ``oracle``: voting and PnP on the ground-truth visible mask and vector field
  of the rendered frame (:func:`pvbench.pvnet.oracle.run_oracle`): what the
  pipeline gives with a perfect network.
* ``truth``: the simulator's pose whenever the target's centre is in the
  camera's view (an upper bound for any camera-based estimator; occluders do
  not hide it from ``truth``), optionally perturbed (``pose_noise``) by a
  random rigid motion whose ADD is that fraction of the target's diameter.
* ``none``: never anything (the floor: the robot only searches).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pvbench.errors import PvbenchError
from pvbench.geometry.rotations import axis_angle_to_matrix

#: visible pixels below which the oracle has nothing to vote on
MIN_ORACLE_PIXELS = 30
BUILTIN = ("truth", "oracle", "none")


@dataclass
class Frame:
    """One camera tick: the image (None when the estimator needs none), the visible mask, the truth."""

    rgb: np.ndarray | None
    mask: np.ndarray | None
    T_true: np.ndarray
    K: np.ndarray
    width: int
    height: int
    #: the filter's predicted pose of the target in the camera while it tracks (None: not tracking)
    prior: np.ndarray | None = None

    def in_view(self) -> bool:
        """Whether the target's centre is in front of the camera and inside the image."""
        X = self.T_true[:3, 3]
        if X[2] <= 0.05:
            return False
        u = self.K[0, 0] * X[0] / X[2] + self.K[0, 2]
        v = self.K[1, 1] * X[1] / X[2] + self.K[1, 2]
        return 0 <= u < self.width and 0 <= v < self.height


class Estimator:
    """Base: ``name``; ``needs_rgb`` / ``needs_mask``: what :class:`Frame` must carry."""

    name = "none"
    needs_rgb = False
    needs_mask = False
    takes_prior = False  # whether it uses Frame.prior

    def __call__(self, frame: Frame) -> np.ndarray | None:
        return None


class TruthEstimator(Estimator):
    needs_rgb = False

    def __init__(self, points: np.ndarray, diameter: float, pose_noise: float, rng: np.random.Generator):
        if not (pose_noise >= 0 and np.isfinite(pose_noise)):
            raise PvbenchError(f"--pose-noise must be a fraction of the diameter >= 0, got {pose_noise}")
        self.name = "truth" if pose_noise == 0 else f"truth+noise{pose_noise:g}"
        self.points, self.diameter, self.noise, self.rng = points, diameter, float(pose_noise), rng

    def __call__(self, frame: Frame) -> np.ndarray | None:
        if not frame.in_view():
            return None
        if self.noise == 0:
            return frame.T_true.copy()
        return perturb(frame.T_true, self.points, self.noise * self.diameter, self.rng)


def perturb(T: np.ndarray, points: np.ndarray, add: float, rng: np.random.Generator) -> np.ndarray:
    """``T`` moved by a random rigid motion (about the model's origin) whose ADD over ``points`` is ``add`` (m).

    A random axis and direction, and a random share between rotation and
    translation, scaled by bisection until the ADD matches.
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    share = rng.uniform(0.2, 0.8)  # of the ADD from the translation alone at small scales
    radius = float(np.sqrt((points**2).sum(axis=1).mean()))

    def moved(s: float) -> np.ndarray:
        D = np.eye(4)
        D[:3, :3] = axis_angle_to_matrix(axis, s * (1 - share) / max(radius, 1e-9))
        D[:3, 3] = s * share * direction
        out = T.copy()
        out[:3, :3] = T[:3, :3] @ D[:3, :3]
        out[:3, 3] = T[:3, :3] @ D[:3, 3] + T[:3, 3]
        return out

    def add_of(s: float) -> float:
        a = points @ moved(s)[:3, :3].T + moved(s)[:3, 3]
        b = points @ T[:3, :3].T + T[:3, 3]
        return float(np.linalg.norm(a - b, axis=1).mean())

    lo, hi = 0.0, max(add, 1e-6)
    while add_of(hi) < add and hi < 1e3:
        hi *= 2
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if add_of(mid) < add else (lo, mid)
    return moved(0.5 * (lo + hi))


class OracleEstimator(Estimator):
    name = "oracle"
    needs_mask = True

    def __init__(self, keypoints_3d: np.ndarray, seed: int):
        import torch

        self.keypoints_3d = keypoints_3d
        self.generator = torch.Generator().manual_seed(int(seed))

    def __call__(self, frame: Frame) -> np.ndarray | None:
        from pvbench.pvnet.oracle import run_oracle

        if frame.mask is None or int(frame.mask.sum()) < MIN_ORACLE_PIXELS:
            return None
        result = run_oracle(frame.mask, self.keypoints_3d, frame.T_true, frame.K, generator=self.generator)
        pose = result.pose
        if pose.R is None or pose.t is None:
            return None
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = pose.R, pose.t
        return T


class ModelEstimator(Estimator):
    needs_rgb = True

    def __init__(self, folder: Path, obj_id: int, camera, device: str = "cpu", tracking: bool = True):
        from pvbench.pvnet.predict import Predictor

        self.predictor = Predictor(folder, device=device)
        # tracking: while the filter holds a recent estimate its prediction places the crop and the
        # whole-image pass is skipped (a two-stage model only)
        self.takes_prior = bool(tracking) and self.predictor.crop is not None
        ids = [o.id for o in self.predictor.meta.objects]
        if obj_id not in ids:
            names = ", ".join(o.name for o in self.predictor.meta.objects)
            raise PvbenchError(f"--estimator {folder}: the model was trained on {names}, not on the docking target "
                               f"(id {obj_id}); train one on it (pvbench render --models dock --objects dock ...)")
        self.name = f"{self.predictor.label}:{Path(folder).name}" + ("" if self.takes_prior or
                                                                     self.predictor.crop is None else ":no-tracking")
        self.obj_id, self.camera = obj_id, camera

    def __call__(self, frame: Frame) -> np.ndarray | None:
        self.last_timings_ms: dict[str, float] = {}
        prior = {self.obj_id: frame.prior} if self.takes_prior and frame.prior is not None else None
        for p in self.predictor.predict(frame.rgb, self.camera, prior=prior):
            if p.obj_id == self.obj_id:
                self.last_timings_ms = dict(p.timings_ms)
                if p.has_pose:
                    return p.T_m2c
        return None


def make_estimator(spec: str, *, obj_id: int, keypoints_3d: np.ndarray, points: np.ndarray, diameter: float,
                   camera, pose_noise: float, rng: np.random.Generator, seed: int, tracking: bool = True) -> Estimator:
    """The estimator ``spec`` names: ``truth``, ``oracle``, ``none`` or a model folder."""
    if pose_noise and spec != "truth":
        raise PvbenchError("--pose-noise perturbs the simulator's truth; use it with --estimator truth")
    if spec == "truth":
        return TruthEstimator(points, diameter, pose_noise, rng)
    if spec == "oracle":
        return OracleEstimator(keypoints_3d, seed)
    if spec == "none":
        return Estimator()
    folder = Path(spec)
    if not (folder / "checkpoint.pt").is_file():
        raise PvbenchError(f"--estimator {spec!r}: expected truth, oracle, none or a trained model folder "
                           f"(with checkpoint.pt); {folder} has none")
    return ModelEstimator(folder, obj_id, camera, tracking=tracking)
