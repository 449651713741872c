"""The rotation search after the joint fit: hypotheses scored by the predicted mask."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.errors import PvbenchError
from pvbench.geometry.raster import rasterize_silhouette
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.pvnet.joint import JointConfig, fit_pose, surface_points
from pvbench.pvnet.search import (SearchConfig, keypoint_translation, rotation_offsets, search_pose,
                                  splat_silhouette)

from test_contour import CROP, K, _scene  # the synthetic crop of the duck (the ``duck`` fixture: tests/conftest.py)
from test_joint import _angle, _project


def test_the_hypotheses_are_rotations_by_the_set_angles() -> None:
    cfg = SearchConfig(axes=12, angles_deg=(30.0, 90.0))
    D = rotation_offsets(cfg)
    assert D.shape == (1 + 12 * 2, 3, 3) and np.array_equal(D[0], np.eye(3))
    assert np.allclose(D @ D.transpose(0, 2, 1), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(D), 1)
    angles = sorted(round(_angle(np.eye(3), d), 6) for d in D[1:])
    assert angles == [30.0] * 12 + [90.0] * 12
    axes = [np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) for d in D[1:13]]
    axes = [a / np.linalg.norm(a) for a in axes]
    assert min(np.linalg.norm(a - b) for i, a in enumerate(axes) for b in axes[i + 1:]) > 0.3  # spread out


def test_the_keypoints_translation_is_exact_for_exact_keypoints(duck_keypoints) -> None:
    R = axis_angle_to_matrix(np.array([0.2, 1.0, -0.4]), 1.3)
    t = np.array([0.05, -0.03, 0.9])
    assert np.allclose(keypoint_translation(R, duck_keypoints, _project(R, t, duck_keypoints), K), t, atol=1e-9)
    # a keypoint of weight 0 does not count, however wrong its vote
    uv = _project(R, t, duck_keypoints)
    uv[2] += 40.0
    weights = np.ones(len(uv))
    weights[2] = 0.0
    assert np.allclose(keypoint_translation(R, duck_keypoints, uv, K, weights), t, atol=1e-9)
    assert not np.allclose(keypoint_translation(R, duck_keypoints, uv, K), t, atol=1e-4)


def test_the_splatted_silhouette_matches_the_rasterised_one(duck) -> None:
    V, F, _ = duck
    t = np.array([0.0, 0.0, 0.8])
    R, m, _ = _scene(duck, t)
    Kv = np.vstack([m, [0, 0, 1]]) @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    exact = rasterize_silhouette(Kv, T, V, F, CROP.size, CROP.size)
    fast = splat_silhouette(Kv, R, t, surface_points(V, F, 8000), CROP.size, CROP.size)
    assert exact.sum() > 500 and (exact & fast).sum() / (exact | fast).sum() > 0.9


def test_the_search_finds_a_rotation_the_local_fit_cannot_reach(duck, duck_keypoints) -> None:
    """The joint fit's pose is 60 degrees off (as when the duck_keypoints were wrong together) while the mask and the
    duck_keypoints are the true pose's: a searched pose replaces it, within a few degrees of the truth; from the true
    pose the search keeps a pose as good."""
    t_true = np.array([0.01, 0.0, 0.8])
    R, m, logit = _scene(duck, t_true)
    V, F, _ = duck
    surface = surface_points(V, F, 8000)
    uv = _project(R, t_true, duck_keypoints)
    cov = np.tile(np.eye(2) * 4.0, (len(duck_keypoints), 1, 1))
    R_off = axis_angle_to_matrix(np.array([1.0, 0.3, 0.0]), np.radians(60.0)) @ R
    # the joint fit from the wrong rotation, held there by a narrow bound
    stuck = fit_pose(R_off, t_true, K, m, logit, V, F, duck_keypoints, uv, cov,
                     config=JointConfig(max_rotation_deg=1.0), surface=surface)
    assert _angle(stuck.R, R) > 55
    found = search_pose(stuck, 1.0, K, m, logit, V, F, duck_keypoints, uv, cov, surface=surface)
    assert found.accepted and found.reason == "" and found.chosen > 0
    assert _angle(found.R, R) < 3 and np.linalg.norm(found.t - t_true) < 0.01
    assert found.score < found.joint_score and abs(found.rotation_deg - _angle(found.R, stuck.R)) < 1e-6
    assert np.array_equal(found.joint["R"], stuck.as_dict()["R"]) and found.first == stuck.first
    scores = [c["score"] for c in found.candidates]  # the joint fit's pose, then the fits from 3 hypotheses
    assert [c["hypothesis"] for c in found.candidates][0] == -1 and len(scores) == 4
    assert found.score == min(scores) and found.joint_score == scores[0]
    chosen = next(c for c in found.candidates if c["hypothesis"] == found.chosen)
    assert np.allclose(chosen["R"], found.R) and chosen["miss"] < found.candidates[0]["miss"]
    right = fit_pose(R, t_true, K, m, logit, V, F, duck_keypoints, uv, cov, surface=surface)
    kept = search_pose(right, 1.0, K, m, logit, V, F, duck_keypoints, uv, cov, surface=surface)
    assert _angle(kept.R, R) < 2 and np.linalg.norm(kept.t - t_true) < 0.005
    if not kept.accepted:
        assert kept.reason == "the joint fit's pose scored best" and kept.chosen == -1
        assert np.array_equal(kept.R, right.R)
    d = found.as_dict()
    assert len(d["R"]) == 3 and d["joint"]["R"] == stuck.as_dict()["R"] and d["accepted"] is True


def test_nothing_to_search_keeps_the_joint_fit(duck, duck_keypoints) -> None:
    t_true = np.array([0.0, 0.0, 0.8])
    R, m, logit = _scene(duck, t_true)
    V, F, _ = duck
    uv = _project(R, t_true, duck_keypoints)
    cov = np.tile(np.eye(2), (len(duck_keypoints), 1, 1))
    joint = fit_pose(R, t_true, K, m, logit, V, F, duck_keypoints, uv, cov)
    empty = search_pose(joint, 1.0, K, m, np.full_like(logit, -1.0), V, F, duck_keypoints, uv, cov)
    assert not empty.accepted and "no mask outline" in empty.reason and np.array_equal(empty.R, joint.R)
    few = uv.copy()
    few[3:] = np.nan
    lost = search_pose(joint, 1.0, K, m, logit, V, F, duck_keypoints, few, cov)
    assert not lost.accepted and "fewer than 4" in lost.reason and np.array_equal(lost.t, joint.t)


@pytest.mark.parametrize("field,value", [("axes", 0), ("angles_deg", (0.0,)), ("angles_deg", (200.0,)),
                                         ("starts", 0), ("starts", 10_000), ("extra_weight", -1.0)])
def test_bad_settings_are_refused_by_name(field: str, value) -> None:
    with pytest.raises(PvbenchError, match=f"rotation search: bad {field}="):
        SearchConfig(**{field: value})
