"""Voting against the true keypoints, compared with an independent PVNet reference.

The fields are synthetic: an ellipse mask, keypoints inside and outside it,
unit vectors to them with independent angular noise per pixel and, in one
case, a share of outlier pixels pointing anywhere. The reference is PVNet's
scheme written plainly in numpy: hypotheses from pairs of pixels, the one
with the most inliers among 512 pairs (cosine > 0.99 over every pixel), then one
least-squares step over that hypothesis' inliers. pvbench's default voting
must land at least as close to the true keypoints (median over keypoints and
seeds), so a cheaper or more elaborate default can never drift from the
scheme it stands for.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pvbench.pvnet.voting import VotingConfig, vote_keypoints

H, W = 120, 160
#: keypoints (x, y): the centre and points inside, on the edge of and outside the ellipse
KEYPOINTS = np.array([[80.0, 60.0], [95.0, 52.0], [62.0, 70.0], [118.0, 60.0], [80.0, 28.0],
                      [140.0, 75.0], [20.0, 40.0], [100.0, 110.0], [45.0, 10.0]])


def _field(noise_deg: float, outliers: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``mask (H, W)`` bool and ``vertex (2K, H, W)`` float32 with angular noise and outliers."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    mask = ((xs - 80) / 42) ** 2 + ((ys - 60) / 30) ** 2 < 1
    vertex = np.zeros((2 * len(KEYPOINTS), H, W), np.float32)
    for k, (kx, ky) in enumerate(KEYPOINTS):
        ang = np.arctan2(ky - ys, kx - xs) + np.deg2rad(noise_deg) * rng.standard_normal((H, W))
        bad = rng.random((H, W)) < outliers
        ang[bad] = rng.uniform(-math.pi, math.pi, int(bad.sum()))
        vertex[2 * k] = np.cos(ang) * mask
        vertex[2 * k + 1] = np.sin(ang) * mask
    return mask, vertex


def reference_pvnet(mask: np.ndarray, vertex: np.ndarray, seed: int, n_hyp: int = 512,
                    threshold: float = 0.99) -> np.ndarray:
    """PVNet's voting: best-supported pair intersection, then one least-squares step on its inliers.

    Returns ``(K, 2)`` keypoints (x, y).
    """
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(mask)
    p = np.stack([xs, ys], 1).astype(np.float64)  # (N, 2)
    out = []
    for k in range(vertex.shape[0] // 2):
        v = np.stack([vertex[2 * k][ys, xs], vertex[2 * k + 1][ys, xs]], 1).astype(np.float64)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        i, j = rng.integers(len(p), size=(2, n_hyp))
        # p_i + s v_i = p_j + u v_j
        a = np.stack([v[i], -v[j]], 2)  # (n, 2, 2)
        det = np.linalg.det(a)
        ok = np.abs(det) > 1e-6
        s = np.linalg.solve(a[ok], (p[j] - p[i])[ok][..., None])[..., 0]
        hyp = p[i][ok] + s[:, :1] * v[i][ok]
        d = hyp[:, None, :] - p[None]  # (n, N, 2)
        cos = (d * v[None]).sum(-1) / np.linalg.norm(d, axis=-1).clip(1e-9)
        inl = cos > threshold
        best = int(np.argmax(inl.sum(1)))
        sel = inl[best]
        n = np.stack([v[sel, 1], -v[sel, 0]], 1)  # ray normals
        A = n.T @ n
        b = (n * (n * p[sel]).sum(1, keepdims=True)).sum(0)
        out.append(np.linalg.solve(A, b))
    return np.array(out)


@pytest.mark.parametrize("noise_deg, outliers", [(5.0, 0.0), (10.0, 0.0), (10.0, 0.2)])
def test_default_voting_no_worse_than_pvnet_reference(noise_deg: float, outliers: float) -> None:
    ours, ref = [], []
    for seed in range(12):
        mask, vertex = _field(noise_deg, outliers, seed)
        votes = vote_keypoints(torch.from_numpy(mask), torch.from_numpy(vertex), None, VotingConfig(),
                               torch.Generator().manual_seed(seed))
        ours.append(np.linalg.norm(votes.mean.double().numpy() - KEYPOINTS, axis=1))
        ref.append(np.linalg.norm(reference_pvnet(mask, vertex, seed) - KEYPOINTS, axis=1))
    ours_med, ref_med = float(np.median(ours)), float(np.median(ref))
    # a small tolerance for the reference's own sampling noise
    assert ours_med <= ref_med * 1.05 + 0.02, (
        f"default voting {ours_med:.3f} px from the true keypoints, PVNet's one-step scheme {ref_med:.3f} px "
        f"({noise_deg} deg noise, {outliers:.0%} outliers)"
    )


def test_reference_is_exact_on_a_clean_field() -> None:
    mask, vertex = _field(0.0, 0.0, 0)
    assert np.abs(reference_pvnet(mask, vertex, 0) - KEYPOINTS).max() < 1e-6


def _median_errors(config: VotingConfig, noise_deg: float, outliers: float, seeds: int = 10) -> tuple[float, float]:
    ours, ref = [], []
    for seed in range(seeds):
        mask, vertex = _field(noise_deg, outliers, seed)
        votes = vote_keypoints(torch.from_numpy(mask), torch.from_numpy(vertex), None, config,
                               torch.Generator().manual_seed(seed))
        ours.append(np.linalg.norm(votes.mean.double().numpy() - KEYPOINTS, axis=1))
        ref.append(np.linalg.norm(reference_pvnet(mask, vertex, seed) - KEYPOINTS, axis=1))
    return float(np.median(ours)), float(np.median(ref))


def test_angular_refinement_beats_perpendicular_distances() -> None:
    """Squared angles (power 2, the default) land much closer than PVNet's squared distances (power 0),
    which on their own match the reference scheme."""
    angular, ref = _median_errors(VotingConfig(), 5.0, 0.0)
    plain, _ = _median_errors(VotingConfig(refine_distance_power=0.0), 5.0, 0.0)
    assert abs(plain - ref) <= 0.1 * ref, f"power 0 {plain:.3f} px, PVNet's scheme {ref:.3f} px"
    assert angular <= 0.6 * plain, f"power 2 {angular:.3f} px against power 0 {plain:.3f} px (5 deg noise)"


@pytest.mark.parametrize("bad", [-1.0, 5.0, float("nan")])
def test_refine_distance_power_is_checked(bad: float) -> None:
    from pvbench.errors import PvbenchError

    with pytest.raises(PvbenchError, match="refine_distance_power"):
        VotingConfig(refine_distance_power=bad)
