"""The joint fit: rotation and translation from the voted keypoints and the predicted mask's outline together."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.errors import PvbenchError
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.pvnet.joint import JointConfig, fit_pose, keypoints_on_mask, surface_points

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
                                          ("max_rotation_deg", 0.0), ("hidden_keypoint_weight", 0.0),
                                          ("hidden_keypoint_weight", 1.5)])
def test_bad_settings_are_refused_by_name(field: str, value) -> None:
    with pytest.raises(PvbenchError, match=f"joint fit: bad {field}={value!r}"):
        JointConfig(**{field: value})


def test_keypoints_on_mask_are_looked_up_in_the_supersampled_view() -> None:
    # the view: image pixels halved and shifted by (10, 20); supersampled twice, pixel centres at integers
    image_to_view = np.array([[0.5, 0.0, -10.0], [0.0, 0.5, -20.0]])
    mask = np.zeros((40, 60), bool)
    mask[10:20, 30:40] = True  # view pixels (15-20, 5-10) at f = 2
    # image (56, 56) -> view (18, 8) -> supersampled (36.5, 16.5): on; (20, 46) -> view (0, 3): off;
    # far outside the view: off
    mu = np.array([[56.0, 56.0], [20.0, 46.0], [1e4, -1e4]])
    assert keypoints_on_mask(mu, mask, image_to_view, 2).tolist() == [True, False, False]


def test_a_voted_keypoint_off_the_mask_weighs_less(duck, duck_keypoints) -> None:
    """The votes of the true pose, with one keypoint's vote moved 12 px off the object (off the mask), as the
    one-sided rays of a hidden keypoint misplace it: weighing the keypoints off the mask less keeps the
    rotation nearer the truth (the keypoint term alone, so that the outline does not mask the effect)."""
    t_true = np.array([0.02, -0.01, 0.8])
    R, m, logit = _scene(duck, t_true)
    V, F, _ = duck
    surface = surface_points(V, F, 8000)
    cov = np.tile(np.eye(2) * 2.0, (len(duck_keypoints), 1, 1))
    uv = _project(R, t_true, duck_keypoints)
    centre = uv.mean(0)
    k = int(np.argmax(np.linalg.norm(uv - centre, axis=1)))  # the outermost keypoint, moved further out
    uv[k] += 12.0 * (uv[k] - centre) / np.linalg.norm(uv[k] - centre)
    mask = np.asarray(logit) > 0
    f = 1
    assert not keypoints_on_mask(uv[k:k + 1], mask, m, f)[0]
    errors = {}
    for w in (1.0, 0.05):
        fit = fit_pose(R, t_true, K, m, logit, V, F, duck_keypoints, uv, cov,
                       config=JointConfig(contour_weight=0.0, hidden_keypoint_weight=w), surface=surface)
        assert fit.accepted
        errors[w] = _angle(fit.R, R)
    assert errors[1.0] > 0.5 and errors[0.05] < 0.25 * errors[1.0], errors
