"""pvbench.occluders.placement, function by function (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.occluders.placement import (
    choose_shift,
    max_cover,
    overlap_map,
    paste_region,
    pixels_to_hide,
    share_goals,
)

H, W = 60, 80


def _disc(cx: float, cy: float, r: float, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r**2


def _rect(x0: int, y0: int, x1: int, y1: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


def _shifted(mask: np.ndarray, dx: int, dy: int) -> np.ndarray:
    out = np.zeros_like(mask)
    ri, ci, rp, cp = paste_region(mask, dx, dy, mask.shape)
    out[ri, ci] = mask[rp, cp]
    return out


# --- paste_region -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "x, y",
    [(0, 0), (5, 7), (-3, -4), (W - 2, H - 3), (-9, H - 1), (W + 5, 0), (0, -20), (-12, -12)],
)
def test_paste_region_stays_in_bounds_and_pastes_what_overlaps(x, y):
    patch = np.arange(10 * 12).reshape(10, 12)
    ri, ci, rp, cp = paste_region(patch, x, y, (H, W))
    for image_slice, patch_slice, n, m in ((ri, rp, H, 10), (ci, cp, W, 12)):
        length = len(range(n)[image_slice])
        assert length == len(range(m)[patch_slice])
        assert 0 <= image_slice.start <= image_slice.stop <= n
    image = np.full((H, W), -1)
    image[ri, ci] = patch[rp, cp]
    # every image pixel (u, v) that the patch covers holds patch[v - y, u - x]; the rest is untouched
    for v in range(H):
        for u in range(W):
            inside = 0 <= v - y < 10 and 0 <= u - x < 12
            assert image[v, u] == (patch[v - y, u - x] if inside else -1)


def test_paste_region_of_a_patch_wholly_outside_is_empty():
    patch = np.ones((4, 4), bool)
    ri, ci, rp, cp = paste_region(patch, W + 1, 2, (H, W))
    image = np.zeros((H, W), bool)
    image[ri, ci] = patch[rp, cp]
    assert not image.any()


# --- overlap_map and max_cover ------------------------------------------------------------


def test_overlap_map_counts_covered_pixels_for_every_placement():
    rng = np.random.default_rng(3)
    target = rng.random((9, 11)) < 0.5
    template = rng.random((3, 4)) < 0.7
    R = overlap_map(target, template)
    h, w = template.shape
    assert R.shape == (9 + h - 1, 11 + w - 1) and R.dtype == np.float32
    for y in range(R.shape[0]):
        for x in range(R.shape[1]):
            x0, y0 = x - w + 1, y - h + 1  # the template's top-left corner in the image
            placed = np.zeros((9, 11), bool)
            ri, ci, rp, cp = paste_region(template, x0, y0, target.shape)
            placed[ri, ci] = template[rp, cp]
            assert R[y, x] == (placed & target).sum()


def test_max_cover_is_the_best_any_shift_does():
    visible = _rect(20, 20, 30, 30)  # 100 pixels
    assert max_cover(visible, _rect(0, 0, 5, 5)) == 25
    assert max_cover(visible, _rect(0, 0, 40, 40)) == 100
    assert max_cover(visible, np.zeros((H, W), bool)) == 0


# --- choose_shift --------------------------------------------------------------------------


@pytest.mark.parametrize("share", [0.1, 0.3, 0.5, 0.8])
def test_shift_reaches_the_requested_share(share):
    rng = np.random.default_rng(int(share * 100))
    visible = _disc(40, 30, 14)
    silhouette = _disc(14, 14, 13)
    goal = int(round(share * visible.sum()))
    tol = 3
    for _ in range(5):
        p = choose_shift(rng, visible, silhouette, goal, tol)
        assert p is not None
        moved = _shifted(silhouette, p.dx, p.dy)
        covered = int((moved & visible).sum())
        assert covered == p.covered  # the prediction is the exact count for a rigid shift
        assert abs(covered - goal) <= tol


def test_shift_keeps_clear_of_forbidden_pixels():
    rng = np.random.default_rng(0)
    visible = _rect(30, 20, 50, 40)
    other = _rect(51, 20, 70, 40)  # another target, just right of this one
    silhouette = _rect(0, 0, 8, 8)
    for _ in range(20):
        p = choose_shift(rng, visible, silhouette, goal=40, tolerance=4, forbidden=other)
        assert p is not None
        moved = _shifted(silhouette, p.dx, p.dy)
        assert not (moved & other).any()
        assert abs(int((moved & visible).sum()) - 40) <= 4


def test_shift_is_none_when_every_good_shift_hits_forbidden_pixels():
    visible = _rect(30, 20, 40, 30)
    forbidden = np.ones((H, W), bool) & ~visible
    silhouette = _rect(0, 0, 12, 12)  # larger than the target: any cover touches the forbidden ring
    assert choose_shift(np.random.default_rng(0), visible, silhouette, 50, 5, forbidden=forbidden) is None


def test_shift_is_none_for_an_unreachable_goal_or_empty_masks():
    rng = np.random.default_rng(0)
    visible = _rect(30, 20, 40, 30)
    assert choose_shift(rng, visible, _rect(0, 0, 3, 3), goal=50, tolerance=2) is None  # at most 9 pixels
    assert choose_shift(rng, visible, np.zeros((H, W), bool), 5, 2) is None
    assert choose_shift(rng, np.zeros((H, W), bool), _rect(0, 0, 3, 3), 5, 2) is None


def test_shift_limits_max_shift_dy_band_and_nearest():
    visible = _rect(10, 26, 70, 34)  # a long strip, 8 pixels tall
    silhouette = _rect(36, 26, 44, 34)  # inside the target: 64 pixels covered as placed
    rng = np.random.default_rng(1)
    for _ in range(10):
        p = choose_shift(rng, visible, silhouette, goal=32, tolerance=2, max_shift=10.0)
        assert p is not None and p.dx**2 + p.dy**2 <= 100
        p = choose_shift(rng, visible, silhouette, goal=32, tolerance=2, dy_band=(-1.2, 0.4))
        assert p is not None and -2 <= p.dy <= 1
    every = [choose_shift(np.random.default_rng(i), visible, silhouette, 32, 2) for i in range(40)]
    near = [choose_shift(np.random.default_rng(i), visible, silhouette, 32, 2, nearest=True) for i in range(40)]
    shortest = min(np.hypot(q.dx, q.dy) for q in every + near)
    assert all(np.hypot(q.dx, q.dy) <= 1.5 * shortest + 3.0 + 1e-9 for q in near)
    assert np.mean([np.hypot(q.dx, q.dy) for q in near]) < np.mean([np.hypot(q.dx, q.dy) for q in every])


def test_shift_is_deterministic_for_a_seed():
    visible, silhouette = _disc(40, 30, 14), _disc(10, 10, 9)
    a = choose_shift(np.random.default_rng(7), visible, silhouette, 200, 5)
    b = choose_shift(np.random.default_rng(7), visible, silhouette, 200, 5)
    assert a == b


# --- share_goals and pixels_to_hide ---------------------------------------------------------


@pytest.mark.parametrize("per_target", [(1, 1), (1, 2), (2, 4)])
def test_share_goals_rise_to_the_requested_occlusion(per_target):
    rng = np.random.default_rng(5)
    for _ in range(20):
        goals = share_goals(rng, hidden=0.1, occlusion=0.5, per_target=per_target)
        assert per_target[0] <= len(goals) <= per_target[1]
        assert goals == sorted(goals) and goals[0] > 0.1
        assert goals[-1] == pytest.approx(0.5)


def test_pixels_to_hide():
    # 1000 pixels in the image, 1200 projected: 200 beyond the border, 900 still visible
    assert pixels_to_hide(0.5, n_full=1000, px_all=1200, n_visible=900) == 300
    # already hidden enough: nothing more (or a negative count)
    assert pixels_to_hide(0.2, n_full=1000, px_all=1200, n_visible=900) <= 0
    n_visible = 900 - pixels_to_hide(0.5, 1000, 1200, 900)
    assert 1 - n_visible / 1200 == pytest.approx(0.5)
