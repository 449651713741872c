"""The contour fit: PnP's translation moved so the silhouette lies on the predicted mask's outline."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pvbench.errors import PvbenchError
from pvbench.geometry.raster import rasterize_silhouette
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.pvnet.contour import ContourConfig, fit_translation
from pvbench.pvnet.crops import CropSpec, crop_affine, projected_diameter

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
CROP = CropSpec(96, 0.6)


def _scene(duck, t_true, fine: int = 8):
    """The true pose's crop (placed as the predictor places it) and a smooth logit there, as a network's is:
    the signed distance (crop pixels, > 0 inside) to the silhouette's edge, from a raster ``fine`` times finer."""
    V, F, diameter = duck
    R = axis_angle_to_matrix(np.array([0.3, 1.0, 0.2]), 0.9)
    centre = (K @ t_true)[:2] / t_true[2]
    m, _ = crop_affine(centre, projected_diameter(K, diameter, t_true[2]), CROP)
    S = np.array([[fine, 0, (fine - 1) / 2], [0, fine, (fine - 1) / 2], [0, 0, 1]])
    T = np.block([[R, t_true[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    sil = rasterize_silhouette(S @ np.vstack([m, [0, 0, 1]]) @ K, T, V, F, CROP.size * fine, CROP.size * fine)
    u8 = sil.astype(np.uint8)
    sdf = (cv2.distanceTransform(u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
           - cv2.distanceTransform(1 - u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)) / fine
    logit = sdf.reshape(CROP.size, fine, CROP.size, fine).mean(axis=(1, 3))  # each crop pixel: its block's mean
    return R, m, logit.astype(np.float32)


def _rel_depth(t, t_true) -> float:
    return abs(t[2] - t_true[2]) / t_true[2]


def test_the_fit_recovers_depth_and_shift_that_pnp_missed(duck) -> None:
    t_true = np.array([0.03, -0.02, 0.8])
    R, m, logit = _scene(duck, t_true)
    t_pnp = t_true * 1.05 + np.array([0.002, -0.001, 0.0])  # 5% too far, and off sideways
    fit = fit_translation(R, t_pnp, K, m, logit, duck[0], duck[1])
    assert fit.accepted and fit.reason == ""
    assert _rel_depth(fit.t, t_true) < 0.004  # PnP's was 5%: ADD(-S)'s tolerance is about 1.4% here
    assert np.linalg.norm(fit.t[:2] - t_true[:2]) < 0.0015
    assert 0.94 < fit.scale < 0.96 and fit.inliers > 0.9 and fit.points > 50
    # the shift is said in image pixels: PnP's centre was off by about 3 px
    assert 1.0 < np.hypot(*fit.shift_px) < 5.0


def test_an_occluded_outline_still_sets_the_depth(duck) -> None:
    """A quarter of the object hidden: the mask's area is far too small, but its visible outline still
    about halves PnP's depth error (no better: the occluder's edge, where it meets the outline, pulls the fit
    by 1-2% in this case; docs/results.md measures the fit under occlusion)."""
    t_true = np.array([0.0, 0.01, 0.75])
    R, m, logit = _scene(duck, t_true)
    cols = np.nonzero((logit > 0).any(axis=0))[0]
    hidden = logit.copy()
    hidden[:, cols[0]: cols[0] + (cols[-1] - cols[0]) // 4] = -2.0  # an occluder over the left quarter
    area_depth = t_true[2] * np.sqrt((logit > 0).sum() / (hidden > 0).sum())  # depth from the mask's area
    assert area_depth / t_true[2] > 1.08
    for start in (0.96, 1.04):
        fit = fit_translation(R, t_true * start, K, m, hidden, duck[0], duck[1])
        assert fit.accepted and _rel_depth(fit.t, t_true) < 0.6 * _rel_depth(t_true * start, t_true)
        assert 0.5 < fit.inliers < 0.95  # the hidden outline points are outliers


def test_a_fit_that_fails_its_checks_keeps_pnps_translation(duck) -> None:
    t_true = np.array([0.0, 0.0, 0.8])
    R, m, logit = _scene(duck, t_true)
    V, F, _ = duck
    t_pnp = t_true * 1.3  # beyond the searched 1 +- 0.15
    fit = fit_translation(R, t_pnp, K, m, logit, V, F)
    assert not fit.accepted and "bound" in fit.reason and np.array_equal(fit.t, t_pnp)
    empty = fit_translation(R, t_true, K, m, np.full_like(logit, -1.0), V, F)
    assert not empty.accepted and "no outline" in empty.reason and np.array_equal(empty.t, t_true)
    behind = fit_translation(R, np.array([0.0, 0.0, -0.5]), K, m, logit, V, F)
    assert not behind.accepted and "in front of the camera" in behind.reason
    # a mask unrelated to the object (a small blob elsewhere): too little of the outline fits
    blob = np.full_like(logit, -2.0)
    blob[5:15, 5:15] = 2.0
    stray = fit_translation(R, t_true, K, m, blob, V, F)
    assert not stray.accepted and np.array_equal(stray.t, t_true)
    assert stray.as_dict()["accepted"] is False and len(stray.as_dict()["t"]) == 3


@pytest.mark.parametrize("field, value", [("tau", 0.0), ("scale_range", 0.95), ("supersample", 0), ("min_inliers", 1.5),
                                          ("rounds", 0), ("scale_step", 0.5)])
def test_bad_settings_are_refused_by_name(field: str, value) -> None:
    with pytest.raises(PvbenchError, match=f"contour fit: bad {field}={value!r}"):
        ContourConfig(**{field: value})
