"""Occluder kinds: the registry, and every registered kind placed at a requested occlusion."""

from __future__ import annotations

import numpy as np
import pytest

from pvbench.errors import PvbenchError
from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.occluders.kinds import (
    OCCLUDER_KINDS,
    Occluder3D,
    OccluderContext,
    OccluderKind,
    Patch,
    parse_kinds,
    primitive_meshes,
    register_kind,
)
from pvbench.occluders.occlusion import OcclusionSpec
from pvbench.registry import Registry

KINDS = OCCLUDER_KINDS.names()
SMALL = LINEMOD_CAMERA.resized(320, 240)


def _context() -> OccluderContext:
    def texture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
        return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)

    return OccluderContext({"obj-5": 0.1, "obj-6": 0.2}, {"prim-box-0": 1.0}, texture)


def test_kinds_are_a_registry_of_the_built_in_kinds():
    assert isinstance(OCCLUDER_KINDS, Registry)
    assert KINDS[:3] == ["objects", "primitives", "patches"]
    assert all(isinstance(OCCLUDER_KINDS.get(n), OccluderKind) and OCCLUDER_KINDS.get(n).name == n for n in KINDS)


def test_register_kind_adds_one_and_refuses_a_duplicate():
    @register_kind("test-dots", is_3d=False)
    def dots(rng, ctx, width, height):
        return Patch(np.ones((int(height), int(width)), bool), np.zeros((int(height), int(width), 3), np.uint8))

    try:
        assert parse_kinds("patches,test-dots") == ("patches", "test-dots")
        assert OCCLUDER_KINDS.get("test-dots").make is dots
        with pytest.raises(PvbenchError, match="occluder kind 'test-dots' is already registered"):
            register_kind("test-dots", is_3d=False)(dots)
    finally:
        OCCLUDER_KINDS.unregister("test-dots")
    assert "test-dots" not in OCCLUDER_KINDS


@pytest.mark.parametrize(
    "text, message",
    [("smoke", "unknown kind smoke; known kinds: objects, primitives, patches"),
     (" , ", "unknown kind (none given)")],
)
def test_parse_kinds_names_the_known_ones(text, message):
    with pytest.raises(PvbenchError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_kinds(text)


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_makes_an_occluder(kind):
    entry = OCCLUDER_KINDS.get(kind)
    rng = np.random.default_rng(0)
    if entry.is_3d:
        occ = entry.make(rng, _context())
        assert isinstance(occ, Occluder3D) and occ.diameter > 0
        assert np.allclose(occ.R @ occ.R.T, np.eye(3))
        empty = OccluderContext({}, {}, _context().texture)
        assert entry.make(rng, empty) is None  # nothing to draw from
    else:
        patch = entry.make(rng, _context(), 30.0, 20.0)
        assert isinstance(patch, Patch)
        assert patch.mask.shape == (20, 30) and patch.rgb.shape == (20, 30, 3) and patch.mask.any()


def test_primitive_pool_is_deterministic():
    a, b = primitive_meshes(), primitive_meshes()
    assert [k for k, _ in a] == [k for k, _ in b] and len(a) == 12
    for (_, m1), (_, m2) in zip(a, b):
        np.testing.assert_array_equal(m1.vertices, m2.vertices)
        np.testing.assert_array_equal(m1.colors, m2.colors)


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_reaches_the_requested_occlusion(kind, models):
    """The object scene with this kind alone: every target's measured occlusion is within tolerance."""
    from pvbench.render.config import RenderConfig
    from pvbench.render.scenes import make_scene

    cfg = RenderConfig(objects=("duck", "cat"), occlusion=OcclusionSpec(0.35, 0.35), occluder_kinds=(kind,),
                       camera=SMALL, seed=3)
    scene = make_scene(cfg, models)
    try:
        for index in range(2):
            sample = scene.render("train", index)
            for t in sample.label.targets:
                assert t.occlusion_requested == 0.35
                assert abs(t.occlusion_measured - t.occlusion_requested) <= cfg.tolerance, (kind, index)
    finally:
        scene.close()
