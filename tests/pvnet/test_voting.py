"""Tests for RANSAC keypoint voting (pvbench.pvnet.voting)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pvbench.errors import PvbenchError
from pvbench.pvnet.oracle import gt_vector_field, oracle_outputs
from pvbench.pvnet.filters import PIXEL_FILTERS, get_pixel_filter, register_pixel_filter
from pvbench.pvnet.refine import weighted_cov
from pvbench.pvnet.registry import VARIANTS, get_variant
from pvbench.pvnet.voting import VotingConfig, vote_keypoints

H, W = 96, 128
# an ellipse-like blob; keypoints inside, on the border and outside (like FPS keypoints of an occluded object)
KP = np.array(
    [[64.3, 47.6], [80.2, 40.9], [47.5, 57.1], [101.7, 30.2], [20.4, 75.8], [66.0, 12.5], [118.9, 88.3],
     [60.6, 52.2], [35.1, 30.7]]
)



pytestmark = pytest.mark.usefixtures("one_torch_thread")

def blob_mask(h: int = H, w: int = W, cx: float = 62.0, cy: float = 48.0, a: float = 34.0, b: float = 22.0) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    u, v = (xs - cx) * math.cos(0.4) + (ys - cy) * math.sin(0.4), -(xs - cx) * math.sin(0.4) + (ys - cy) * math.cos(0.4)
    return (u / a) ** 2 + (v / b) ** 2 <= 1.0


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def kp_error(votes, kp=KP) -> np.ndarray:
    return np.linalg.norm(votes.mean.cpu().numpy() - kp, axis=1)


def variant_inputs(field, variant: str):
    out = oracle_outputs(field, variant)
    return out["vertex"][0], (out["conf"][0] if "conf" in out else None)


@pytest.fixture(scope="module")
def mask() -> torch.Tensor:
    return blob_mask()


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("variant", VARIANTS.names())
def test_perfect_field_gives_true_keypoints(mask, variant):
    field = gt_vector_field(mask, KP)
    vertex, conf = variant_inputs(field, variant)
    votes = vote_keypoints(mask, vertex, conf, VotingConfig(), gen(0), variant=variant)
    assert votes.valid.all()
    assert kp_error(votes).max() < 1e-3
    assert votes.n_pixels_mask == int(mask.sum())
    # a perfect field: every hypothesis is the keypoint, so the covariance vanishes
    assert float(votes.cov.abs().max()) < 1e-3


def test_half_outliers_stay_within_one_pixel(mask):
    for seed in range(3):
        field = gt_vector_field(mask, KP, outlier_fraction=0.5, generator=gen(seed))
        assert int(field.outliers.sum()) == round(0.5 * int(mask.sum()))
        votes = vote_keypoints(mask, field.vertex, None, VotingConfig(), gen(100 + seed))
        assert votes.valid.all()
        assert kp_error(votes).max() < 1.0, kp_error(votes)


def test_noisy_field_is_close_to_truth(mask):
    field = gt_vector_field(mask, KP, angular_noise_deg=2.0, outlier_fraction=0.2, generator=gen(5))
    votes = vote_keypoints(mask, field.vertex, None, VotingConfig(), gen(6))
    err = kp_error(votes)
    assert np.median(err) < 0.5 and err.max() < 6.0, err  # keypoint 6 is far outside: its rays are nearly parallel
    # the inliers of the estimate are roughly the non-outlier pixels
    assert (votes.inlier_ratio > 0.5).all() and (votes.inlier_ratio <= 1.0).all()


def test_subsampled_pool_stays_accurate(mask):
    n = int(mask.sum())
    field = gt_vector_field(mask, KP, outlier_fraction=0.3, generator=gen(1))
    cfg = VotingConfig(max_refine_pixels=n // 3, max_pixels=200)
    votes = vote_keypoints(mask, field.vertex, None, cfg, gen(2))
    assert (votes.n_pixels_used == n // 3).all()
    assert kp_error(votes).max() < 1.0


@pytest.mark.parametrize("k", [1, 4, 12])
def test_any_number_of_keypoints(mask, k):
    kp = np.stack([np.linspace(10, 120, k), np.linspace(80, 20, k)], 1)
    votes = vote_keypoints(mask, gt_vector_field(mask, kp).vertex, None, VotingConfig(), gen(0))
    assert votes.mean.shape == (k, 2) and votes.cov.shape == (k, 2, 2)
    assert kp_error(votes, kp).max() < 1e-3


def test_unnormalised_vectors_are_normalised(mask):
    field = gt_vector_field(mask, KP, angular_noise_deg=1.0, generator=gen(3))
    scale = 0.1 + torch.rand(field.vertex.shape[1:], generator=gen(4)) * 5
    a = vote_keypoints(mask, field.vertex, None, VotingConfig(), gen(7))
    b = vote_keypoints(mask, field.vertex * scale, None, VotingConfig(), gen(7))
    assert torch.allclose(a.mean, b.mean, atol=1e-3)


def test_iterated_refinement_matches_exhaustive_reference(mask):
    field = gt_vector_field(mask, KP, angular_noise_deg=2.0, outlier_fraction=0.2, generator=gen(8))
    ref = vote_keypoints(
        mask, field.vertex, None,
        VotingConfig(n_hypotheses=2048, max_pixels=None, max_refine_pixels=None, max_rounds=1), gen(9),
    )
    votes = vote_keypoints(mask, field.vertex, None, VotingConfig(max_pixels=256), gen(10))
    assert float((votes.mean - ref.mean).norm(dim=1).max()) < 0.5


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_result_different_seed_differs(mask):
    field = gt_vector_field(mask, KP, angular_noise_deg=3.0, outlier_fraction=0.3, generator=gen(11))
    cfg = VotingConfig(max_pixels=300, refine_iterations=0)  # the winner itself depends on the draws
    a = vote_keypoints(mask, field.vertex, None, cfg, gen(42))
    torch.manual_seed(1234)  # the global RNG must play no part
    b = vote_keypoints(mask, field.vertex, None, cfg, gen(42))
    assert torch.equal(a.mean, b.mean) and torch.equal(a.cov, b.cov) and torch.equal(a.inlier_counts, b.inlier_counts)
    others = [vote_keypoints(mask, field.vertex, None, cfg, gen(s)).mean for s in range(43, 46)]
    assert any(not torch.equal(a.mean, o) for o in others)


def test_stopping_rule_uses_more_rounds_on_hard_fields(mask):
    easy = vote_keypoints(mask, gt_vector_field(mask, KP).vertex, None, VotingConfig(), gen(0))
    assert easy.n_rounds == 1
    hard_field = gt_vector_field(mask, KP, outlier_fraction=0.93, generator=gen(1))
    cfg = VotingConfig(n_hypotheses=16, max_rounds=6)
    hard = vote_keypoints(mask, hard_field.vertex, None, cfg, gen(2))
    assert 1 < hard.n_rounds <= 6
    assert (hard.n_hypotheses <= 16 * hard.n_rounds).all()


@pytest.mark.gpu
def test_cpu_and_cuda_agree(mask):
    field = gt_vector_field(mask, KP, angular_noise_deg=1.0, outlier_fraction=0.3, generator=gen(12))
    for variant in VARIANTS.names():
        vertex, conf = variant_inputs(field, variant)
        cpu = vote_keypoints(mask, vertex, conf, VotingConfig(), gen(13), variant=variant)
        gpu = vote_keypoints(
            mask.cuda(), vertex.cuda(), None if conf is None else conf.cuda(), VotingConfig(), gen(13), variant=variant
        )
        assert gpu.mean.device.type == "cuda"
        assert torch.equal(cpu.valid, gpu.valid.cpu())
        assert float((cpu.mean - gpu.mean.cpu()).abs().max()) < 1e-3, variant


# ----------------------------------------------------------------------------- degenerate inputs


def test_empty_mask_gives_no_keypoints():
    mask = torch.zeros(H, W, dtype=torch.bool)
    votes = vote_keypoints(mask, torch.randn(18, H, W), None, VotingConfig(), gen(0))
    assert not votes.valid.any()
    assert torch.isnan(votes.mean).all()
    assert all("empty mask" in r for r in votes.reasons)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_tiny_masks_give_no_keypoints(n):
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask.view(-1)[torch.arange(n) * 7 + 1000] = True
    votes = vote_keypoints(mask, gt_vector_field(mask, KP).vertex, None, VotingConfig(), gen(0))
    assert not votes.valid.any() and torch.isnan(votes.mean).all()
    assert all(f"{n} pixel" in r for r in votes.reasons), votes.reasons


def test_nan_vectors(mask):
    vertex = torch.full((18, H, W), float("nan"))
    votes = vote_keypoints(mask, vertex, None, VotingConfig(), gen(0))
    assert not votes.valid.any()
    assert (votes.n_pixels_used == 0).all()
    assert "NaN" in votes.reason
    # NaN / inf on some pixels only: they are skipped, the rest votes
    field = gt_vector_field(mask, KP)
    v = field.vertex.clone()
    v[:, :40] = float("nan")
    v[0, 40:45] = float("inf")
    votes = vote_keypoints(mask, v, None, VotingConfig(), gen(0))
    assert votes.valid.all()
    assert kp_error(votes).max() < 1e-3
    assert int(votes.n_pixels_used[1]) == int(mask[40:].sum())


def test_parallel_vectors_give_no_hypotheses(mask):
    vertex = torch.zeros(18, H, W)
    vertex[0::2] = 1.0  # every vector points along +x
    votes = vote_keypoints(mask, vertex, None, VotingConfig(max_rounds=2), gen(0))
    assert not votes.valid.any()
    assert (votes.n_hypotheses == 0).all()
    assert "no valid hypothesis" in votes.reason


def test_zero_vectors_do_not_vote(mask):
    field = gt_vector_field(mask, KP)
    v = field.vertex.clone()
    v[:, :, :60] = 0.0
    votes = vote_keypoints(mask, v, None, VotingConfig(), gen(0))
    assert (votes.n_pixels_used == int(mask[:, 60:].sum())).all()
    assert kp_error(votes).max() < 1e-3


def test_bad_inputs_raise():
    m = torch.ones(8, 8, dtype=torch.bool)
    with pytest.raises(PvbenchError):
        vote_keypoints(m, torch.zeros(3, 8, 8), None, VotingConfig(), gen(0))
    with pytest.raises(PvbenchError):
        vote_keypoints(m, torch.zeros(4, 8, 9), None, VotingConfig(), gen(0))
    with pytest.raises(PvbenchError):
        vote_keypoints(m, torch.zeros(4, 8, 8), torch.zeros(3, 8, 8), VotingConfig(), gen(0), variant="pvnet-vc")
    with pytest.raises(PvbenchError, match="needs|conf"):
        vote_keypoints(m, torch.zeros(4, 8, 8), None, VotingConfig(), gen(0), variant="cos-pvnet")
    with pytest.raises(PvbenchError, match="no pixel filter"):
        vote_keypoints(m, torch.zeros(4, 8, 8), None, VotingConfig(), gen(0), variant="nope")


@pytest.mark.parametrize(
    "kwargs",
    [{"n_hypotheses": 0}, {"inlier_threshold": 1.0}, {"inlier_threshold": 0.0}, {"confidence": 0.0},
     {"max_pixels": 1}, {"min_pixels": 1}, {"refine_iterations": -1}, {"df_sigma_scale": 0.0},
     {"cov_min_score_ratio": 1.5}, {"vc_conf_threshold": float("nan")}, {"max_rounds": 2.5}],
)
def test_config_validation(kwargs):
    with pytest.raises(PvbenchError):
        VotingConfig(**kwargs)


def test_config_from_kwargs_names_unknown_keys():
    assert VotingConfig.from_kwargs({"n_hypotheses": 64}).n_hypotheses == 64
    with pytest.raises(PvbenchError, match="hypotheses_count"):
        VotingConfig.from_kwargs({"hypotheses_count": 3})


# ----------------------------------------------------------------------------- variant filters


def test_filters_are_registered_and_variants_name_theirs():
    assert PIXEL_FILTERS.names()[:3] == ["plain", "pvnet-vc", "cos-pvnet"]
    assert not get_pixel_filter("plain").needs_conf
    assert get_pixel_filter("pvnet-vc").needs_conf and not get_pixel_filter("pvnet-vc").distance_filter
    assert get_pixel_filter("cos-pvnet").needs_conf and get_pixel_filter("cos-pvnet").distance_filter
    for name in VARIANTS.names():  # a variant name gives the filter its entry names
        assert get_pixel_filter(name) is PIXEL_FILTERS.get(get_variant(name).pixel_filter)
    assert get_pixel_filter("pvnet").name == "plain"
    with pytest.raises(PvbenchError, match="already registered"):
        register_pixel_filter("plain", needs_conf=False)(lambda conf, cfg: None)


def _corrupted_field(mask, fraction: float, seed: int):
    field = gt_vector_field(mask, KP, angular_noise_deg=1.0, outlier_fraction=fraction, generator=gen(seed))
    return field, ~field.outliers & mask


@pytest.mark.parametrize(
    ("variant", "good", "bad"), [("pvnet-vc", 0.9, 0.1), ("cos-pvnet", 0.999, 0.2)]
)
def test_confidence_filters_drop_low_confidence_pixels(mask, variant, good, bad):
    """Low confidence exactly on the corrupted pixels: the filter drops them and the keypoints improve."""
    cfg = VotingConfig()
    err_plain, err_filtered = [], []
    for seed in range(3):
        field, clean = _corrupted_field(mask, 0.7, seed)
        conf = torch.where(clean, good, bad).to(torch.float32).expand(len(KP), H, W).contiguous()
        plain = vote_keypoints(mask, field.vertex, None, cfg, gen(50 + seed))
        filtered = vote_keypoints(mask, field.vertex, conf, cfg, gen(50 + seed), variant=variant)
        assert (plain.n_pixels_used == int(mask.sum())).all()
        assert (filtered.n_pixels_used == int(clean.sum())).all()
        err_plain.append(kp_error(plain).mean())
        err_filtered.append(kp_error(filtered).mean())
    assert np.mean(err_filtered) < 0.7 * np.mean(err_plain), (err_filtered, err_plain)


def test_confidence_threshold_is_per_keypoint(mask):
    field = gt_vector_field(mask, KP)
    conf = torch.ones(len(KP), H, W)
    conf[2, :, :64] = 0.0  # keypoint 2 loses the left half of the mask
    conf[5] = 0.0  # keypoint 5 loses every pixel
    cfg = VotingConfig(conf_keep_fraction=0.0)  # the threshold alone, no floor
    votes = vote_keypoints(mask, field.vertex, conf, cfg, gen(0), variant="pvnet-vc")
    assert int(votes.n_pixels_used[2]) == int(mask[:, 64:].sum())
    assert int(votes.n_pixels_used[0]) == int(mask.sum())
    assert not bool(votes.valid[5]) and "pvnet-vc" in votes.reasons[5]
    assert votes.valid[[0, 1, 2, 3, 4, 6, 7, 8]].all()
    assert np.delete(kp_error(votes), 5).max() < 1e-3


def test_distance_filter_reduces_error_of_far_noisy_pixels(mask):
    """Far pixels' vectors are noisy, near ones clean: the cos-pvnet distance filter weights the near ones."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    conf = torch.ones(len(KP), H, W)  # every pixel selected: only the distance filter differs
    err_plain, err_df = [], []
    for seed in range(4):
        g = gen(seed)
        field = gt_vector_field(mask, KP)
        v = field.vertex.clone().view(len(KP), 2, H, W).double()
        for k, (kx, ky) in enumerate(KP):
            far = (torch.hypot(xs - kx, ys - ky) > 20) & mask
            ang = torch.randn(H, W, generator=g, dtype=torch.float64) * math.radians(6.0) * far
            vx, vy = v[k, 0].clone(), v[k, 1].clone()
            v[k, 0], v[k, 1] = torch.cos(ang) * vx - torch.sin(ang) * vy, torch.sin(ang) * vx + torch.cos(ang) * vy
        v = v.view(-1, H, W).float()
        plain = vote_keypoints(mask, v, None, VotingConfig(), gen(100 + seed))
        df = vote_keypoints(mask, v, conf, VotingConfig(), gen(100 + seed), variant="cos-pvnet")
        err_plain.append(kp_error(plain).mean())
        err_df.append(kp_error(df).mean())
    assert np.mean(err_df) < 0.8 * np.mean(err_plain), (err_df, err_plain)


# ----------------------------------------------------------------------------- distributions


def test_weighted_cov_is_count_weighted_around_the_mean():
    hyps = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 4.0], [100.0, 100.0]]])
    scores = torch.tensor([[10.0, 10.0, 20.0, 4.0]])  # the last one: under half the best, left out
    mean = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    cov, hyp_mean = weighted_cov(hyps, scores, mean, 0.5)
    w = np.array([10.0, 10.0, 20.0]) / 40.0
    h = hyps[0, :3].double().numpy()
    d = h - [1.0, 1.0]
    assert np.allclose(cov[0].numpy(), (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0))
    assert np.allclose(hyp_mean[0].numpy(), (w[:, None] * h).sum(0))
    cov0, _ = weighted_cov(hyps, scores, mean, 0.0)  # ratio 0: every positive score counts
    assert float(cov0[0, 0, 0]) > 100 * float(cov[0, 0, 0])


def test_covariance_is_elongated_along_the_rays_of_a_far_keypoint():
    """A keypoint far from a small blob: the rays are nearly parallel, so the hypotheses spread along them."""
    mask = blob_mask(cx=30.0, cy=48.0, a=10.0, b=10.0)
    kp = np.array([[120.0, 50.0], [31.0, 47.0]])
    field = gt_vector_field(mask, kp, angular_noise_deg=2.0, generator=gen(3))
    votes = vote_keypoints(mask, field.vertex, None, VotingConfig(n_hypotheses=512), gen(4))
    cov = votes.cov.numpy()
    assert np.allclose(cov, np.swapaxes(cov, 1, 2))
    lam, vecs = np.linalg.eigh(cov[0])
    assert lam[0] >= 0 and lam[1] > 4 * lam[0]
    assert abs(vecs[0, 1]) > 0.9  # principal axis along x, the direction from the blob
    assert np.trace(cov[0]) > 10 * np.trace(cov[1])  # the far keypoint is the uncertain one


@pytest.mark.parametrize("variant", ["pvnet-vc", "cos-pvnet"])
def test_confidence_floor_keeps_the_most_confident_fraction(mask, variant):
    """Every confidence under the threshold: the floor keeps the most confident quarter, not nothing."""
    field = gt_vector_field(mask, KP)
    n = int(mask.sum())
    ramp = torch.rand(H, W, generator=gen(3)) * 0.4  # all below both thresholds
    conf = ramp.expand(len(KP), H, W).contiguous()
    votes = vote_keypoints(mask, field.vertex, conf, VotingConfig(), gen(0), variant=variant)
    want = -(-n // 4)  # ceil(0.25 n)
    assert (votes.n_pixels_used == want).all()
    assert votes.valid.all() and kp_error(votes).max() < 1e-3
    # the kept pixels are the most confident ones: the same count at the threshold just below the quarter
    kth = torch.sort(ramp[mask], descending=True).values[want - 1].item()
    cfg = VotingConfig(conf_keep_fraction=0.0, vc_conf_threshold=kth, cos_weight_threshold=kth)
    alone = vote_keypoints(mask, field.vertex, conf, cfg, gen(0), variant=variant)
    assert (alone.n_pixels_used == want).all()
    off = vote_keypoints(mask, field.vertex, conf, VotingConfig(conf_keep_fraction=0.0), gen(0), variant=variant)
    assert not off.valid.any()


def test_confidence_floor_is_checked():
    with pytest.raises(PvbenchError, match="conf_keep_fraction"):
        VotingConfig(conf_keep_fraction=1.5)
