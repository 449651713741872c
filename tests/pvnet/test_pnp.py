"""Tests for PnP (pvbench.pvnet.pnp): EPnP init, uncertainty-driven LM, acceptance checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from pvbench.errors import PvbenchError
from pvbench.geometry.camera import LINEMOD_CAMERA, project_points
from pvbench.geometry.transforms import make_transform
from pvbench.pvnet.oracle import gt_vector_field, oracle_outputs
from pvbench.pvnet.pnp import PnPConfig, estimate_pose_from_outputs, solve_pnp, solve_pose
from pvbench.pvnet.registry import VARIANTS
from pvbench.pvnet.voting import VotingConfig, vote_keypoints
from helpers import KEYPOINTS_3D as X, T_TRUE

K = LINEMOD_CAMERA.K



pytestmark = pytest.mark.usefixtures("one_torch_thread")

def rot_err_deg(R_e, R_g) -> float:
    c = (np.trace(R_e @ R_g.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def trans_err(t_e, t_g) -> float:
    return float(np.linalg.norm(np.asarray(t_e) - np.asarray(t_g)))


def true_uv(T=T_TRUE, Kc=K) -> np.ndarray:
    return project_points(Kc, T, X)


# ----------------------------------------------------------------------------- correct poses


@pytest.mark.parametrize("method", ["uncertainty", "plain", "epnp"])
def test_exact_correspondences_give_the_true_pose(method):
    res = solve_pnp(X, true_uv(), K, cov=np.tile(np.eye(2), (9, 1, 1)), method=method)
    assert res.ok and res.reason == ""
    assert rot_err_deg(res.R, T_TRUE[:3, :3]) < 1e-4
    assert trans_err(res.t, T_TRUE[:3, 3]) < 1e-6
    assert res.reproj_error_px < 1e-3
    assert res.n_keypoints == 9
    assert np.allclose(res.T_m2c, T_TRUE, atol=1e-6)


def test_other_intrinsics_and_tensor_inputs():
    Kc = np.array([[800.0, 0.0, 200.0], [0.0, 760.0, 150.0], [0.0, 0.0, 1.0]])
    T = make_transform(cv2.Rodrigues(np.array([-1.2, 0.4, 2.0]))[0], [-0.05, 0.04, 1.1])
    uv = torch.from_numpy(project_points(Kc, T, X))
    res = solve_pnp(torch.from_numpy(X), uv, Kc, method="uncertainty", cov=torch.eye(2).expand(9, 2, 2))
    assert res.ok
    assert rot_err_deg(res.R, T[:3, :3]) < 1e-4 and trans_err(res.t, T[:3, 3]) < 1e-6


def test_lm_improves_on_epnp_with_noise():
    rng = np.random.default_rng(0)
    e_epnp, e_plain = [], []
    for _ in range(30):
        uv = true_uv() + rng.normal(0, 2.0, (9, 2))
        e_epnp.append(solve_pnp(X, uv, K, method="epnp").reproj_error_px)
        e_plain.append(solve_pnp(X, uv, K, method="plain").reproj_error_px)
    # LM minimises exactly this error, starting from EPnP: never worse
    assert all(p <= e + 1e-9 for p, e in zip(e_plain, e_epnp))
    assert np.mean(e_plain) < np.mean(e_epnp)


def test_uncertainty_pnp_beats_plain_pnp_under_anisotropic_noise():
    """Each keypoint gets its own elongated Gaussian; the whitened LM is the ML pose, plain LM is not."""
    rng = np.random.default_rng(12345)
    r_unc, r_plain, t_unc, t_plain = [], [], [], []
    for _ in range(150):
        covs = []
        for _k in range(9):
            a = rng.uniform(0, np.pi)
            Rk = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            covs.append(Rk @ np.diag([rng.uniform(0.3, 1.0), rng.uniform(4.0, 12.0)]) ** 2 @ Rk.T)
        covs = np.array(covs)
        uv = true_uv() + np.array([rng.multivariate_normal(np.zeros(2), c) for c in covs])
        unc = solve_pnp(X, uv, K, cov=covs, method="uncertainty", config=PnPConfig(max_reproj_error_px=100))
        plain = solve_pnp(X, uv, K, method="plain", config=PnPConfig(max_reproj_error_px=100))
        assert unc.ok and plain.ok
        r_unc.append(rot_err_deg(unc.R, T_TRUE[:3, :3]))
        r_plain.append(rot_err_deg(plain.R, T_TRUE[:3, :3]))
        t_unc.append(trans_err(unc.t, T_TRUE[:3, 3]))
        t_plain.append(trans_err(plain.t, T_TRUE[:3, 3]))
    assert np.mean(r_unc) < 0.8 * np.mean(r_plain), (np.mean(r_unc), np.mean(r_plain))
    assert np.mean(t_unc) < 0.8 * np.mean(t_plain), (np.mean(t_unc), np.mean(t_plain))


def test_zero_covariance_is_usable_and_huge_covariance_silences_a_keypoint():
    uv = true_uv()
    cov = np.zeros((9, 2, 2))
    res = solve_pnp(X, uv, K, cov=cov)  # the floor makes it invertible
    assert res.ok and trans_err(res.t, T_TRUE[:3, 3]) < 1e-6
    bad = uv.copy()
    bad[3] += [40.0, -25.0]
    cov = np.tile(np.eye(2), (9, 1, 1))
    cov[3] *= 1e8
    unc = solve_pnp(X, bad, K, cov=cov, config=PnPConfig(max_reproj_error_px=100))
    plain = solve_pnp(X, bad, K, method="plain", config=PnPConfig(max_reproj_error_px=100))
    assert trans_err(unc.t, T_TRUE[:3, 3]) < 1e-4
    assert trans_err(plain.t, T_TRUE[:3, 3]) > 10 * trans_err(unc.t, T_TRUE[:3, 3])
    assert unc.reproj_errors_px[3] > 30  # reported per keypoint


# ----------------------------------------------------------------------------- no pose


def test_three_keypoints_give_no_pose():
    res = solve_pnp(X[:3], true_uv()[:3], K)
    assert not res.ok and res.R is None and res.t is None and res.T_m2c is None
    assert "too few" in res.reason and "3 of 3" in res.reason


def test_nan_keypoints_are_skipped():
    uv = true_uv()
    uv[[1, 4]] = np.nan
    res = solve_pnp(X, uv, K)
    assert res.ok and res.n_keypoints == 7
    assert np.isnan(res.reproj_errors_px[[1, 4]]).all()
    uv[[0, 2, 3, 5, 6]] = np.nan
    res = solve_pnp(X, uv, K)
    assert not res.ok and "2 of 9" in res.reason


def test_non_finite_covariance_drops_the_keypoint():
    cov = np.tile(np.eye(2), (9, 1, 1))
    cov[:6] = np.nan
    res = solve_pnp(X, true_uv(), K, cov=cov)
    assert not res.ok and "3 of 9" in res.reason
    assert solve_pnp(X, true_uv(), K, cov=cov, method="plain").ok  # plain ignores cov


def test_collinear_3d_keypoints_are_rejected_before_opencv(monkeypatch):
    Xl = np.array([[t, 2 * t, -t] for t in np.linspace(-0.05, 0.05, 6)])
    uv = project_points(K, T_TRUE, Xl)

    def boom(*args, **kwargs):
        raise AssertionError("OpenCV must not be called on a degenerate point set")

    monkeypatch.setattr(cv2, "solvePnP", boom)
    for method in ("uncertainty", "plain", "epnp"):
        res = solve_pnp(Xl, uv, K, method=method)
        assert not res.ok and "collinear" in res.reason


def test_collinear_2d_keypoints_are_rejected():
    uv = np.stack([np.linspace(100, 400, 9), np.linspace(50, 200, 9)], 1)
    res = solve_pnp(X, uv, K)
    assert not res.ok and "2D keypoints are collinear" in res.reason


def test_duplicated_3d_keypoints_are_rejected():
    Xd = np.repeat(X[:2], 3, axis=0)
    res = solve_pnp(Xd, project_points(K, T_TRUE, Xd), K)
    assert not res.ok and "distinct" in res.reason


def test_inconsistent_keypoints_fail_the_reprojection_bound():
    rng = np.random.default_rng(3)
    uv = rng.uniform([100, 100], [500, 400], (9, 2))
    res = solve_pnp(X, uv, K)
    assert not res.ok
    assert "reprojection error" in res.reason or "behind the camera" in res.reason
    if "reprojection" in res.reason:
        assert res.reproj_error_px > PnPConfig().max_reproj_error_px
        assert res.has_pose  # not accepted, but a pose to score


def test_a_good_pose_with_one_wrong_keypoint_is_scored_not_dropped():
    """Uncertainty-driven PnP down-weights a keypoint voted 150 px off (with a wide
    covariance); the unweighted RMS over all keypoints then exceeds the bound, so
    the pose is not *accepted*, but it exists and passes ADD and 2D projection."""
    from pvbench.benchmark.evaluate import score

    uv = true_uv().copy()
    uv[3] += [150.0, -40.0]
    cov = np.repeat(np.eye(2)[None] * 0.5, len(X), axis=0)
    cov[3] = np.eye(2) * 1e4
    res = solve_pnp(X, uv, K, cov=cov)
    assert not res.ok and "reprojection error" in res.reason
    assert res.has_pose and res.T_m2c is not None
    assert rot_err_deg(res.R, T_TRUE[:3, :3]) < 1.0 and trans_err(res.t, T_TRUE[:3, 3]) < 0.005
    s = score(res.R, res.t, T_TRUE, K, X, 0.12, False)
    assert s["pose_found"] and s["add_pass"] and s["proj_pass"]


def test_pose_behind_the_camera_is_rejected(monkeypatch):
    behind = (True, cv2.Rodrigues(np.eye(3))[0], np.array([[0.0], [0.0], [-0.5]]))
    monkeypatch.setattr(cv2, "solvePnP", lambda *a, **k: behind)
    res = solve_pnp(X, true_uv(), K, method="epnp")
    assert not res.ok and "behind the camera" in res.reason and res.R is None


def test_non_finite_or_failed_epnp_is_no_pose(monkeypatch):
    monkeypatch.setattr(cv2, "solvePnP", lambda *a, **k: (True, np.full((3, 1), np.nan), np.zeros((3, 1))))
    assert "EPnP" in solve_pnp(X, true_uv(), K).reason
    monkeypatch.setattr(cv2, "solvePnP", lambda *a, **k: (False, np.zeros((3, 1)), np.zeros((3, 1))))
    assert "EPnP" in solve_pnp(X, true_uv(), K).reason


def test_bad_arguments_raise():
    with pytest.raises(PvbenchError, match="method"):
        solve_pnp(X, true_uv(), K, method="ransac")
    with pytest.raises(PvbenchError):
        solve_pnp(X, true_uv()[:5], K)
    with pytest.raises(PvbenchError):
        solve_pnp(X, true_uv(), K, cov=np.zeros((3, 2, 2)))
    with pytest.raises(PvbenchError):
        PnPConfig(max_reproj_error_px=0)
    with pytest.raises(PvbenchError):
        PnPConfig(min_keypoints=3)


# ----------------------------------------------------------------------------- with votes


H, W = 480, 640


def _object_mask(T=T_TRUE) -> torch.Tensor:
    """Pixels within 30 px of the projected centre, minus a band: an occluded blob."""
    c = project_points(K, T, X[:1])[0]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    m = torch.hypot(xs - c[0], ys - c[1]) <= 30
    m &= xs < c[0] + 18
    return m


def test_votes_to_pose_and_reasons_propagate():
    mask = _object_mask()
    field = gt_vector_field(mask, true_uv())
    votes = vote_keypoints(mask, field.vertex, None, VotingConfig(), torch.Generator().manual_seed(0))
    res = solve_pose(X, votes, K)
    assert res.ok
    assert rot_err_deg(res.R, T_TRUE[:3, :3]) < 0.01 and trans_err(res.t, T_TRUE[:3, 3]) < 1e-4

    empty = torch.zeros(H, W, dtype=torch.bool)
    votes = vote_keypoints(empty, field.vertex, None, VotingConfig(), torch.Generator().manual_seed(0))
    res = solve_pose(X, votes, K)
    assert not res.ok and "empty mask" in res.reason and res.R is None


def test_estimate_pose_from_outputs_glue():
    mask = _object_mask()
    field = gt_vector_field(mask, true_uv(), angular_noise_deg=1.0, outlier_fraction=0.2,
                            generator=torch.Generator().manual_seed(1))
    for variant in VARIANTS.names():
        out = oracle_outputs(field, variant)
        est = estimate_pose_from_outputs(out, X, K, variant=variant, generator=torch.Generator().manual_seed(2))
        assert est.ok, est.pose.reason
        assert rot_err_deg(est.pose.R, T_TRUE[:3, :3]) < 2.0 and trans_err(est.pose.t, T_TRUE[:3, 3]) < 0.02
        # unbatched outputs work the same
        est2 = estimate_pose_from_outputs(
            {k: v[0] for k, v in out.items()}, X, K, variant=variant, generator=torch.Generator().manual_seed(2)
        )
        assert np.allclose(est2.pose.t, est.pose.t)
    out = oracle_outputs(field, "pvnet")
    with pytest.raises(PvbenchError, match="conf"):
        estimate_pose_from_outputs(out, X, K, variant="pvnet-vc", generator=torch.Generator())
    with pytest.raises(PvbenchError, match="batch"):
        estimate_pose_from_outputs(
            {k: v.expand(2, *v.shape[1:]) for k, v in out.items()}, X, K, generator=torch.Generator()
        )
    with pytest.raises(PvbenchError, match="vertex"):
        estimate_pose_from_outputs({"seg": out["seg"]}, X, K, generator=torch.Generator())


@pytest.mark.parametrize("kind", ["nan", "parallel", "zero"])
def test_degenerate_vector_fields_give_no_pose(kind):
    mask = _object_mask()
    vertex = torch.zeros(18, H, W)
    if kind == "nan":
        vertex[:] = float("nan")
    elif kind == "parallel":
        vertex[0::2] = 0.6
        vertex[1::2] = -0.8
    votes = vote_keypoints(mask, vertex, None, VotingConfig(max_rounds=2), torch.Generator().manual_seed(0))
    for method in ("uncertainty", "plain", "epnp"):
        res = solve_pose(X, votes, K, method=method)
        assert not res.ok and res.R is None and res.t is None
        assert "too few usable keypoints: 0 of 9" in res.reason
        assert ("no valid hypothesis" if kind == "parallel" else "voting pixels") in res.reason
