"""Every registered scene: a cheap config check, deterministic renders, the ``--scene`` choices."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pvbench.errors import PvbenchError
from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.occluders.occlusion import OcclusionSpec
from pvbench.registry import Registry
from pvbench.render.config import RenderConfig
from pvbench.render.scenes import SCENES, check_scene, make_scene, register_scene

SMALL = LINEMOD_CAMERA.resized(320, 240)


def _config(scene: str) -> RenderConfig:
    return RenderConfig(objects=("duck", "cat"), occlusion=OcclusionSpec(0.3, 0.3), camera=SMALL,
                        distance=(0.4, 0.6), scene=scene, seed=11)


def _renders(scene: str, models) -> list:
    renderer = make_scene(_config(scene), models)
    try:
        assert renderer.cfg == _config(scene)
        return [renderer.render("train", i) for i in range(2)]
    finally:
        renderer.close()


@pytest.mark.parametrize("scene", SCENES.names())
def test_scene_passes_its_check_and_renders_deterministically(scene, models):
    check_scene(_config(scene), models)
    first, second = _renders(scene, models), _renders(scene, models)  # two renderers, same seed
    for a, b in zip(first, second):
        assert a.rgb.shape == (SMALL.height, SMALL.width, 3) and a.rgb.dtype == np.uint8
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
        assert all(np.array_equal(m, n) for m, n in zip(a.masks, b.masks))
        assert all(np.array_equal(m, n) for m, n in zip(a.masks_visib, b.masks_visib))
        assert [t.obj_id for t in a.label.targets] == [t.obj_id for t in b.label.targets]
        for s, t in zip(a.label.targets, b.label.targets):
            np.testing.assert_array_equal(s.T_m2c, t.T_m2c)
            assert abs(s.occlusion_measured - s.occlusion_requested) <= _config(scene).tolerance
    assert not np.array_equal(first[0].rgb, first[1].rgb)  # each image has its own seed


def test_scenes_are_a_registry_and_the_cli_offers_each():
    import argparse

    from pvbench.commands.render import add_arguments

    assert isinstance(SCENES, Registry) and SCENES.names()[:2] == ["object", "robot"]
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    scene = next(a for a in parser._actions if a.dest == "scene")
    assert list(scene.choices) == SCENES.names() and scene.default == "object"


def test_registry_and_checks_stay_cheap():
    """Importing the registry loads no scene; no check needs GL (run in a fresh interpreter)."""
    code = (
        "import sys\n"
        "from pvbench.render.scenes import SCENES\n"
        "assert not {'numpy', 'cv2', 'pyrender', 'mujoco'} & set(sys.modules), sorted(sys.modules)\n"
        "from pvbench.dataset.models import open_models\n"
        "from pvbench.render.config import RenderConfig\n"
        "models = open_models()\n"
        "for name in SCENES:\n"
        "    SCENES.get(name).check(RenderConfig(objects=('duck',), scene=name), models)\n"
        "assert not {'OpenGL', 'pyrender', 'mujoco'} & set(sys.modules), sorted(sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_unknown_scene_lists_the_available_ones(models):
    with pytest.raises(PvbenchError, match="unknown scene 'moon'; available: object, robot"):
        check_scene(RenderConfig(objects=("duck",), scene="moon"), models)
    with pytest.raises(PvbenchError, match="unknown scene 'moon'"):
        make_scene(RenderConfig(objects=("duck",), scene="moon"), models)


def test_a_registered_scene_is_checked_and_built(models):
    built = []

    def check(config, models):
        if config.seed < 0:
            raise PvbenchError("seed must be >= 0")

    def build(config, models):
        built.append(config)
        return "renderer"

    register_scene("test-empty", check, build)
    try:
        cfg = RenderConfig(objects=("duck",), scene="test-empty")
        check_scene(cfg, models)
        assert make_scene(cfg, models) == "renderer" and built == [cfg]
        with pytest.raises(PvbenchError, match="seed must be >= 0"):
            check_scene(RenderConfig(objects=("duck",), scene="test-empty", seed=-1), models)
        with pytest.raises(PvbenchError, match="already registered"):
            register_scene("test-empty", check, build)
    finally:
        SCENES.unregister("test-empty")


def test_a_scene_that_cannot_be_built_in_a_worker_reports_on_first_use(models, monkeypatch):
    import multiprocessing

    def build(config, models):
        raise PvbenchError("no such world")

    register_scene("test-broken", lambda c, m: None, build)
    try:
        cfg = RenderConfig(objects=("duck",), scene="test-broken")
        with pytest.raises(PvbenchError, match="no such world"):
            make_scene(cfg, models)  # in the main process: at once
        monkeypatch.setattr(multiprocessing, "parent_process", lambda: object())
        stand_in = make_scene(cfg, models)  # in a worker: a stand-in, so the pool does not respawn forever
        assert stand_in.cfg == cfg and stand_in.gl_info() == {}
        with pytest.raises(PvbenchError, match="no such world"):
            stand_in.render("train", 0)
    finally:
        SCENES.unregister("test-broken")
