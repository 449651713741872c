"""Pieces of the object scene and the engine that the end-to-end render tests rely on."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pvbench.dataset import images
from pvbench.render.object_scene import shift_mask


def test_shift_mask_moves_pixels_and_drops_what_leaves_the_image():
    m = np.zeros((6, 8), bool)
    m[1, 2] = m[4, 7] = True
    s = shift_mask(m, 3, 1)
    assert s[2, 5] and s.sum() == 1  # (7, 4) moved to (10, 5): outside, dropped
    back = shift_mask(m, -2, -1)
    assert back[0, 0] and back[3, 5] and back.sum() == 2
    assert not shift_mask(m, 8, 0).any() and not shift_mask(m, 0, -6).any()
    assert (shift_mask(m, 0, 0) == m).all()


@pytest.mark.parametrize("shape,dtype", [((48, 64, 3), np.uint8), ((48, 64), np.uint16), ((48, 64), np.uint8)])
def test_png_settings_are_lossless(shape, dtype):
    rng = np.random.default_rng(0)
    a = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)
    a[:10] = 0  # a flat band, as in masks and depth maps
    back = cv2.imdecode(np.frombuffer(images.encode_png(a), np.uint8), cv2.IMREAD_UNCHANGED)
    if a.ndim == 3:
        back = back[..., ::-1]  # the file is BGR
    assert back.dtype == a.dtype and (back == a).all()


def test_default_antialias_adds_nothing_to_the_identity():
    """The default antialiasing (msaa) adds nothing to a config's identity, so its hash is that of a config without it."""
    from pvbench.render.config import RenderConfig

    assert "antialias" not in RenderConfig(objects=("duck",)).identity()
    assert RenderConfig(objects=("duck",), antialias="edges").identity()["antialias"] == "edges"


def test_edge_antialias_touches_only_depth_steps():
    from pvbench.render.antialias import antialias_edges

    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)
    depth = np.zeros((40, 50))
    depth[10:30, 15:35] = 0.6
    depth[15:25, 20:30] = 0.6 + 0.005  # a step under the 1 cm threshold: not an edge
    out = antialias_edges(rgb, depth)
    changed = (out != rgb).any(axis=2)
    ring = np.zeros((40, 50), bool)
    ring[9:31, 14:36] = True
    ring[11:29, 16:34] = False  # the pixels next to the object's outline
    assert changed.any() and not (changed & ~ring).any()
