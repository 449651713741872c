"""The robot camera's pose in the world, and small rotations the scene uses.

World frame: z up, metres. Camera frame: OpenCV (x right, y down, z forward).
MuJoCo's cameras look along their -z with y up (OpenGL axes); ``CV_TO_GL``
converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvbench.geometry.camera import CV_TO_GL
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.geometry.transforms import invert_transform, make_transform


@dataclass
class View:
    """The camera's pose in the world for one frame (OpenCV axes)."""

    R: np.ndarray  # (3, 3) camera-to-world rotation
    c: np.ndarray  # (3,) camera centre, metres

    @property
    def T_w2c(self) -> np.ndarray:
        """(4, 4) world-to-camera transform."""
        return invert_transform(make_transform(self.R, self.c))

    def to_world(self, X_c: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> world points (..., 3)."""
        return np.asarray(X_c) @ self.R.T + self.c

    def to_cam(self, X_w: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3)."""
        return (np.asarray(X_w) - self.c) @ self.R

    def ray(self, K: np.ndarray, u: float, v: float) -> np.ndarray:
        """World direction (3,) of the ray through pixel (u, v), with unit camera-z component."""
        return self.R @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])


def camera_view(data, camera: int) -> View:
    """The :class:`View` of MuJoCo camera ``camera`` in the simulation state ``data``."""
    R_gl = data.cam_xmat[camera].reshape(3, 3)
    return View(R_gl @ CV_TO_GL[:3, :3], data.cam_xpos[camera].copy())


def pose_label(data, camera: int, body: int) -> np.ndarray:
    """``T_m2c`` (4, 4) of ``body`` seen by ``camera``: ``CV_TO_GL @ inv(T_cam_world_gl) @ T_obj_world``."""
    T_obj_world = make_transform(data.xmat[body].reshape(3, 3), data.xpos[body])
    T_cam_world_gl = make_transform(data.cam_xmat[camera].reshape(3, 3), data.cam_xpos[camera])
    return CV_TO_GL @ invert_transform(T_cam_world_gl) @ T_obj_world


def kinematics(model, data) -> None:
    """Update body, geom and camera poses of ``data`` after mocap bodies moved (no dynamics)."""
    import mujoco

    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)


def yaw(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    return axis_angle_to_matrix(axis / s, float(np.arctan2(s, np.dot(a, b))))
