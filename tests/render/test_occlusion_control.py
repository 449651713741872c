"""The scenes' shared occlusion control and labelling, without a renderer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.occluders.kinds import Patch
from pvbench.render import labelling
from pvbench.render import occlusion_control as oc

H, W = 40, 60


@dataclass
class _T:
    occ: float
    full: np.ndarray
    px_all: int
    visible: np.ndarray
    obj_id: int = 1
    T: np.ndarray | None = None


def _target(x0: int, x1: int, occ: float, beyond: int = 0) -> _T:
    full = np.zeros((H, W), bool)
    full[10:30, x0:x1] = True
    return _T(occ, full, int(full.sum()) + beyond, full.copy())


def test_hide_targets_places_every_share_and_keeps_clear_of_the_others():
    a, b = _target(2, 22, 0.4), _target(30, 50, 0.3)
    calls = []

    def place(t, need, others):
        assert not (others & t.full).any() and (others == (a.full | b.full) & ~t.full).all()
        calls.append(need)
        ys, xs = np.nonzero(t.visible)
        t.visible[ys[:need], xs[:need]] = False  # hide exactly what is asked
        return True

    assert oc.hide_targets(np.random.default_rng(0), [a, b], (1, 2), place, "hidden") is None
    for t in (a, b):
        assert 1 - t.visible.sum() / t.px_all == pytest.approx(t.occ, abs=1 / t.px_all)
    assert all(n > 0 for n in calls)


def test_hide_targets_reports_why_it_fails():
    rng = np.random.default_rng(0)
    truncated = _target(2, 22, 0.2, beyond=400)  # half of it beyond the border
    assert oc.hide_targets(rng, [truncated], (1, 1), lambda *a: True, "truncated") == "truncated (0.50 > 0.20)"
    assert oc.hide_targets(rng, [_target(2, 22, 0.4)], (1, 1), lambda *a: False, "x") == \
        "no occluder placement covered the wanted share"
    untouched = _target(2, 22, 0.01)
    assert oc.hide_targets(rng, [untouched], (1, 1), lambda *a: pytest.fail("nothing to hide"), "x") is None


def test_aim_box_and_redraws():
    t = _target(2, 22, 0.4)
    aim = oc.aim_at(t)
    assert aim.tol == max(1, int(oc.AIM * t.px_all)) and aim.extent == 20.0
    assert aim.centre == pytest.approx((11.5, 19.5))
    t.visible[:] = False
    assert oc.aim_at(t) is None
    uv = np.array([[5.0, 5.0], [20.0, 15.0]])
    assert oc.box_apart(uv, [], W, H) == (5.0, 5.0, 20.0, 15.0)
    assert oc.box_apart(uv, [(10.0, 10.0, 30.0, 30.0)], W, H) is None  # overlaps
    assert oc.box_apart(uv - 5.0, [], W, H) is None  # touches the border
    results = iter(["a", "b", 7])
    assert oc.first_success(lambda: next(results)) == 7
    assert oc.first_success(lambda: "never", attempts=3) == "never"
    assert "after 40 draws (why)" in str(oc.unreachable("image 3 of test", 0.05, "why"))


def test_patches_are_pasted_in_order_and_masked():
    a = Patch(np.ones((4, 4), bool), np.full((4, 4, 3), 10, np.uint8))
    b = Patch(np.eye(4, dtype=bool), np.full((4, 4, 3), 200, np.uint8))
    patches = [(a, 1, 1), (b, 2, 2), (a, W - 2, -2)]  # the last one mostly outside
    rgb = np.zeros((H, W, 3), np.uint8)
    labelling.paste_patches(rgb, patches)
    mask = labelling.patch_mask(patches, (H, W))
    assert (mask == rgb.any(axis=2)).all() and mask.sum() == 16 + 1 + 4  # b adds (5, 5); the third keeps a 2x2 corner
    assert (rgb[2, 2] == 200).all() and (rgb[1, 1] == 10).all() and (rgb[3, 2] == 10).all()


def test_depth_to_raw_and_pixels_beyond_border(models):
    depth = np.array([[0.0, 0.5], [1.23456, 7.0]])
    raw = labelling.depth_to_raw(depth, depth_scale=0.1)  # 0.1 mm units
    assert raw.dtype == np.uint16 and raw.tolist() == [[0, 5000], [12346, 0]]  # 7 m overflows uint16
    inside = np.zeros((H, W), bool)
    inside[5:10, 5:10] = True
    assert labelling.pixels_beyond_border(LINEMOD_CAMERA, models, 1, np.eye(4), inside) == 0
    assert labelling.image_targets([4, 5, 6], 4, one_per_image=True) == [5]
    assert labelling.image_targets([4, 5, 6], 4, one_per_image=False) == [4, 5, 6]


def test_measure_targets_refuses_an_occlusion_off_its_request(models):
    t = _target(2, 22, 0.5)
    t.T = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.7], [0, 0, 0, 1]])
    vis = t.full.copy()
    vis[10:20] = False  # half hidden
    labels, masks, visibs = labelling.measure_targets([t], [vis], 0.05, LINEMOD_CAMERA, models)
    assert labels[0].occlusion_requested == 0.5 and labels[0].keypoints_2d.shape[1] == 2
    assert masks[0] is t.full and visibs[0] is vis
    labelling.fill_gt_info(labels, masks, visibs, [t.px_all], np.ones((H, W), np.uint16))
    assert labels[0].visib_fract == 0.5 and labels[0].occlusion_measured == 0.5
    t.occ = 0.2
    assert labelling.measure_targets([t], [vis], 0.05, LINEMOD_CAMERA, models) == \
        "measured occlusion 0.500 vs requested 0.200"
