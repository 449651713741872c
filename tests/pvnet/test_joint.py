"""The joint fit: rotation and translation from the voted keypoints and the predicted mask's outline together."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.errors import PvbenchError
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.pvnet.joint import JointConfig, fit_pose, surface_points

from test_contour import K, _scene  # the synthetic crop of the duck (the ``duck`` fixture: tests/conftest.py)


def _angle(Ra, Rb) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def _project(R, t, X):
    p = (X @ R.T + t) @ K.T
    return p[:, :2] / p[:, 2:]


def test_the_outline_pulls_a_rotation_the_keypoints_got_wrong(duck, duck_keypoints) -> None:
    """Keypoints that are exactly those of a pose turned 3 degrees: PnP's rotation is that pose's, and the
    outline of the true pose's mask, weighted well above them, turns it most of the way back about every axis;
    the translation follows."""
    t_true = np.array([0.02, -0.01, 0.8])
    R, m, logit = _scene(duck, t_true)
    V, F, _ = duck
    surface = surface_points(V, F, 8000)
    cov = np.tile(np.eye(2) * 2.0, (len(duck_keypoints), 1, 1))
    for axis in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]):
        R_kp = axis_angle_to_matrix(np.array(axis), np.radians(3.0)) @ R
        uv = _project(R_kp, t_true, duck_keypoints)
        alone = fit_pose(R_kp, t_true, K, m, logit, V, F, duck_keypoints, uv, cov,
                         config=JointConfig(contour_weight=0.0), surface=surface)
        fit = fit_pose(R_kp, t_true, K, m, logit, V, F, duck_keypoints, uv, cov,
                       config=JointConfig(contour_weight=64.0), surface=surface)
        assert alone.accepted and _angle(alone.R, R_kp) < 0.3  # the keypoint term alone keeps the keypoints' pose
        assert fit.accepted and fit.reason == "" and fit.points > 100
        assert _angle(fit.R, R) < 0.4 * _angle(R_kp, R)
        assert abs(fit.rotation_deg - _angle(fit.R, R_kp)) < 1e-6
        assert abs(fit.t[2] - t_true[2]) / t_true[2] < 0.005 and fit.contour["accepted"]


def test_a_refused_fit_keeps_the_contour_fit_or_pnps_pose(duck, duck_keypoints) -> None:
    t_true = np.array([0.0, 0.0, 0.8])
    R, m, logit = _scene(duck, t_true)
    V, F, _ = duck
    R_kp = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.radians(3.0)) @ R
    uv = _project(R_kp, t_true, duck_keypoints)
    cov = np.tile(np.eye(2), (len(duck_keypoints), 1, 1))
    t_pnp = t_true * 1.04
    tight = fit_pose(R_kp, t_pnp, K, m, logit, V, F, duck_keypoints, uv, cov,
                     config=JointConfig(contour_weight=4.0, max_rotation_deg=0.01))
    assert not tight.accepted and "rotation moved" in tight.reason and np.array_equal(tight.R, R_kp)
    assert tight.contour["accepted"] and abs(tight.t[2] - t_true[2]) < abs(t_pnp[2] - t_true[2])  # the contour fit's t
    empty = fit_pose(R_kp, t_pnp, K, m, np.full_like(logit, -1.0), V, F, duck_keypoints, uv, cov)
    assert not empty.accepted and "no contour to fit (the predicted mask has no outline" in empty.reason
    assert np.array_equal(empty.t, t_pnp) and np.array_equal(empty.R, R_kp)
    # PnP's depth 30% off: the contour fit at PnP's rotation is refused, the joint fit starts from PnP's pose
    far = fit_pose(R_kp, t_true * 1.3, K, m, logit, V, F, duck_keypoints, uv, cov,
                   config=JointConfig(contour_weight=4.0))
    assert far.accepted and abs(far.t[2] - t_true[2]) / t_true[2] < 0.01
    few = uv.copy()
    few[3:] = np.nan
    lost = fit_pose(R_kp, t_pnp, K, m, logit, V, F, duck_keypoints, few, cov)
    assert not lost.accepted and "fewer than 4" in lost.reason
    d = tight.as_dict()
    assert d["accepted"] is False and len(d["R"]) == 3 and len(d["t"]) == 3 and "accepted" in d["contour"]


def test_surface_points_are_seeded_and_on_the_mesh(duck) -> None:
    V, F, _ = duck
    a, b = surface_points(V, F, 500, seed=1), surface_points(V, F, 500, seed=1)
    assert np.array_equal(a, b) and len(a) == len(V) + 500
    assert not np.array_equal(a, surface_points(V, F, 500, seed=2))
    lo, hi = V.min(0), V.max(0)
    assert np.all(a >= lo - 1e-9) and np.all(a <= hi + 1e-9)


@pytest.mark.parametrize("field, value", [("contour_weight", -1.0), ("rounds", 0), ("band", 0.0), ("samples", 10),
                                          ("max_rotation_deg", 0.0)])
def test_bad_settings_are_refused_by_name(field: str, value) -> None:
    with pytest.raises(PvbenchError, match=f"joint fit: bad {field}={value!r}"):
        JointConfig(**{field: value})
