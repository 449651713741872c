"""Tests for the oracle (pvbench.pvnet.oracle): GT fields and the full pipeline on them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pvbench.errors import PvbenchError
from pvbench.geometry.camera import LINEMOD_CAMERA, project_points
from pvbench.pvnet.oracle import gt_vector_field, oracle_outputs, run_oracle
from pvbench.pvnet.filters import get_pixel_filter
from pvbench.pvnet.registry import VARIANTS
from helpers import KEYPOINTS_3D as X, T_TRUE

K = LINEMOD_CAMERA.K
H, W = 480, 640



pytestmark = pytest.mark.usefixtures("one_torch_thread")

def rot_err_deg(R_e, R_g) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R_e @ R_g.T) - 1.0) / 2.0, -1.0, 1.0))))


def trans_err(t_e, t_g) -> float:
    return float(np.linalg.norm(np.asarray(t_e) - np.asarray(t_g)))


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def mask() -> torch.Tensor:
    """The object's blob around its projected centre, with its right part occluded."""
    c = project_points(K, T_TRUE, X[:1])[0]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    m = (((xs - c[0]) / 45) ** 2 + ((ys - c[1]) / 30) ** 2) <= 1
    return m & (xs < c[0] + 20)


def test_field_points_at_the_keypoints(mask):
    kp = np.array([[300.5, 250.0], [10.0, -40.0]])
    field = gt_vector_field(mask, kp)
    v = field.vertex.view(2, 2, H, W)
    norm = v.norm(dim=1)
    assert torch.allclose(norm[:, mask], torch.ones(1), atol=1e-6)
    assert float(norm[:, ~mask].abs().max()) == 0.0
    ys, xs = torch.nonzero(mask, as_tuple=True)
    for k in range(2):
        d = torch.stack([kp[k, 0] - xs, kp[k, 1] - ys]).double()
        cos = (v[k, :, ys, xs].double() * d).sum(0) / d.norm(dim=0)
        assert float(cos.min()) > 1 - 1e-6
    assert torch.equal(field.vertex, field.true_vertex)
    assert not field.outliers.any()


def test_pixel_on_a_keypoint_gets_a_zero_vector():
    m = torch.ones(5, 5, dtype=torch.bool)
    field = gt_vector_field(m, np.array([[2.0, 3.0]]))
    assert float(field.vertex[:, 3, 2].abs().sum()) == 0.0


def test_angular_noise_and_outliers(mask):
    kp = project_points(K, T_TRUE, X)
    sigma = 4.0
    field = gt_vector_field(mask, kp, angular_noise_deg=sigma, outlier_fraction=0.25, generator=gen(0))
    n = int(mask.sum())
    assert int(field.outliers.sum()) == round(0.25 * n)
    assert not (field.outliers & ~mask).any()
    v = field.vertex.view(9, 2, H, W)[:, :, mask].double()
    t = field.true_vertex.view(9, 2, H, W)[:, :, mask].double()
    ang = torch.atan2(t[:, 0] * v[:, 1] - t[:, 1] * v[:, 0], (t * v).sum(1))
    inl = ~field.outliers[mask]
    std = float(ang[:, inl].std().rad2deg())
    assert abs(std - sigma) < 0.1 * sigma
    # outliers: uniform directions, so about half of them are more than 90 degrees off
    off = (ang[:, ~inl].abs() > math.pi / 2).double().mean()
    assert 0.4 < float(off) < 0.6
    # seeded: the same generator seed gives the same field, another seed another one
    again = gt_vector_field(mask, kp, angular_noise_deg=sigma, outlier_fraction=0.25, generator=gen(0))
    assert torch.equal(again.vertex, field.vertex)
    other = gt_vector_field(mask, kp, angular_noise_deg=sigma, outlier_fraction=0.25, generator=gen(1))
    assert not torch.equal(other.vertex, field.vertex)


def test_field_arguments_are_checked(mask):
    kp = np.zeros((2, 2))
    with pytest.raises(PvbenchError, match="Generator"):
        gt_vector_field(mask, kp, angular_noise_deg=1.0)
    with pytest.raises(PvbenchError):
        gt_vector_field(mask, kp, outlier_fraction=1.5, generator=gen(0))
    with pytest.raises(PvbenchError):
        gt_vector_field(mask, np.zeros((2, 3)))
    with pytest.raises(PvbenchError):
        gt_vector_field(mask, np.array([[np.nan, 1.0]]))
    with pytest.raises(PvbenchError):
        gt_vector_field(mask[0], kp)


@pytest.mark.parametrize("variant", VARIANTS.names())
def test_outputs_look_like_a_network_s(mask, variant):
    field = gt_vector_field(mask, project_points(K, T_TRUE, X), angular_noise_deg=2.0, generator=gen(0))
    out = oracle_outputs(field, variant)
    assert out["seg"].shape == (1, 2, H, W) and out["vertex"].shape == (1, 18, H, W)
    assert torch.equal(out["seg"][0].argmax(0) == 1, mask)
    if get_pixel_filter(variant).needs_conf:
        conf = out["conf"]
        assert conf.shape == (1, 9, H, W)
        inside = conf[0][:, mask]
        assert float(inside.max()) <= 1.0 and float(inside.min()) > (0.0 if variant == "pvnet-vc" else 0.9)
    else:
        assert "conf" not in out


@pytest.mark.parametrize("variant", VARIANTS.names())
def test_perfect_oracle_recovers_keypoints_and_pose(mask, variant):
    res = run_oracle(mask, X, T_TRUE, K, generator=gen(0), variant=variant)
    kp = project_points(K, T_TRUE, X)
    assert res.votes.valid.all()
    assert float(np.abs(res.votes.mean.numpy() - kp).max()) < 1e-3
    assert res.pose.ok, res.pose.reason
    assert rot_err_deg(res.pose.R, T_TRUE[:3, :3]) < 1e-3
    assert trans_err(res.pose.t, T_TRUE[:3, 3]) < 1e-5


@pytest.mark.parametrize("method", ["uncertainty", "plain"])
def test_half_outliers_oracle(mask, method):
    kp = project_points(K, T_TRUE, X)
    for seed in range(2):
        res = run_oracle(mask, X, T_TRUE, K, generator=gen(seed), outlier_fraction=0.5, method=method)
        assert float(np.linalg.norm(res.votes.mean.numpy() - kp, axis=1).max()) < 1.0
        assert res.pose.ok
        assert rot_err_deg(res.pose.R, T_TRUE[:3, :3]) < 1.0 and trans_err(res.pose.t, T_TRUE[:3, 3]) < 0.01


def test_noisy_oracle_is_an_upper_bound_not_a_miracle(mask):
    res = run_oracle(mask, X, T_TRUE, K, generator=gen(3), angular_noise_deg=3.0, outlier_fraction=0.3)
    assert res.pose.ok
    assert rot_err_deg(res.pose.R, T_TRUE[:3, :3]) < 5.0 and trans_err(res.pose.t, T_TRUE[:3, 3]) < 0.05
    assert res.pose.reproj_error_px > 1e-3  # the noise shows


def test_oracle_is_deterministic(mask):
    a = run_oracle(mask, X, T_TRUE, K, generator=gen(7), angular_noise_deg=2.0, outlier_fraction=0.3)
    b = run_oracle(mask, X, T_TRUE, K, generator=gen(7), angular_noise_deg=2.0, outlier_fraction=0.3)
    assert torch.equal(a.votes.mean, b.votes.mean)
    assert np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4])
def test_empty_and_tiny_masks_give_no_pose(n):
    m = torch.zeros(H, W, dtype=torch.bool)
    m.view(-1)[torch.arange(n) * 3 + 240 * W + 300] = True
    res = run_oracle(m, X, T_TRUE, K, generator=gen(0))
    assert not res.pose.ok and res.pose.R is None and res.pose.T_m2c is None
    assert ("empty mask" if n == 0 else f"{n} pixel") in res.pose.reason


def test_keypoints_on_a_line_give_no_pose(mask):
    Xl = np.array([[t, 0.5 * t, 0.2 * t] for t in np.linspace(-0.05, 0.05, 9)])
    res = run_oracle(mask, Xl, T_TRUE, K, generator=gen(0))
    assert res.votes.valid.all()
    assert not res.pose.ok and "collinear" in res.pose.reason


@pytest.mark.gpu
def test_oracle_on_cuda_matches_cpu(mask):
    cpu = run_oracle(mask, X, T_TRUE, K, generator=gen(4), angular_noise_deg=1.0, outlier_fraction=0.3)
    gpu = run_oracle(mask, X, T_TRUE, K, generator=gen(4), angular_noise_deg=1.0, outlier_fraction=0.3, device="cuda")
    assert gpu.votes.mean.device.type == "cuda"
    assert float((cpu.votes.mean - gpu.votes.mean.cpu()).abs().max()) < 1e-3
    assert gpu.pose.ok and trans_err(gpu.pose.t, cpu.pose.t) < 1e-4
