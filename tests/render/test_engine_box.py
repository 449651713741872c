"""Passes confined to the shown models' screen box give the full-frame pixels, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.geometry.rotations import random_view_rotation
from pvbench.geometry.transforms import make_transform


@pytest.fixture(scope="module")
def engine(models):
    from pvbench.render.engine import Engine

    eng = Engine(LINEMOD_CAMERA, antialias=True)
    for obj_id in models.infos:
        eng.add_mesh(f"obj-{obj_id}", models.mesh(obj_id))
    yield eng
    eng.close()


def _poses(rng):
    """(key, T, scale) sets: in view, cut by the right and the top border, out of view, scaled, two models."""
    R = [random_view_rotation(rng, upper_hemisphere=False) for _ in range(5)]
    return [
        [("obj-9", make_transform(R[0], [0.02, -0.01, 0.7]), 1.0)],
        [("obj-9", make_transform(R[1], [0.30, 0.0, 0.6]), 1.0)],
        [("obj-6", make_transform(R[2], [0.0, -0.22, 0.55]), 1.0)],
        [("obj-9", make_transform(R[3], [2.0, 0.0, 0.7]), 1.0)],
        [("obj-9", make_transform(R[3], [0.05, 0.02, 0.8]), 1.0), ("obj-1", make_transform(R[4], [-0.03, 0.0, 0.45]), 1.7)],
    ]


@pytest.mark.parametrize("case", range(5))
def test_box_passes_equal_full_frame_passes(engine, case):
    rng = np.random.default_rng(7)
    shown = _poses(rng)[case]
    engine.hide_all()
    for key, T, scale in shown:
        engine.place(key, T, scale)
    keys = [k for k, _, _ in shown]
    out = {}
    for box in (True, False):
        engine.scissor = box
        colour, depth = engine.render(keys)
        out[box] = (engine.render_mask(keys), engine.render_depth(keys), colour, depth)
    engine.scissor = True
    for a, b in zip(out[True], out[False]):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b)
    mask = out[False][0]
    box = engine.screen_box(keys)
    if case == 3:
        assert not mask.any() and box == (0, 0, 0, 0)
    else:
        assert mask.any()
        x0, y0, x1, y1 = box
        inside = np.zeros_like(mask)
        inside[y0:y1, x0:x1] = True
        assert not (mask & ~inside).any(), "a covered pixel lies outside the screen box"
        assert (x1 - x0) * (y1 - y0) < mask.size  # the box is smaller than the frame
