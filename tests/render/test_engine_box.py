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


def test_a_tinted_primitive_shows_its_tint_and_its_pattern():
    """A primitive registered with ``color_factor`` renders its vertex-colour
    pattern times the tint set per image (pyrender's ``from_trimesh`` given a
    material drops vertex colours and copies the material, so the tint once
    changed nothing and every primitive rendered white)."""
    from pvbench.occluders.kinds import primitive_meshes
    from pvbench.render.engine import Engine

    key, mesh = next(iter(primitive_meshes()))
    eng = Engine(LINEMOD_CAMERA, antialias=False)
    try:
        eng.add_mesh(key, mesh, color_factor=True)
        eng.set_lights([], [1.0, 1.0, 1.0])  # ambient only: the pixel is the surface colour
        eng.place(key, make_transform(np.eye(3), [0.0, 0.0, 0.4 + mesh.diameter]))
        shots = {}
        for name, tint in (("red", [0.9, 0.1, 0.1, 1.0]), ("blue", [0.1, 0.1, 0.9, 1.0])):
            eng.set_tint(key, tint)
            colour, _ = eng.render([key])
            mask = eng.render_mask([key])
            assert mask.sum() > 500
            shots[name] = colour[mask].astype(np.float64)
    finally:
        eng.close()
    red, blue = shots["red"].mean(0), shots["blue"].mean(0)
    assert red[0] > 2 * red[2] and blue[2] > 2 * blue[0], (red, blue)
    # the pattern: the vertex colours vary over the surface (a white mesh under ambient light would not)
    assert shots["red"][:, 0].std() > 3.0
