"""Texture sets (`pvbench render --textures procedural|DIR`): procedural PBR-like maps and a user's folder."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pvbench.cli import main
from pvbench.errors import PvbenchError
from pvbench.render.textures import (
    TEXTURE_KINDS,
    TEXTURE_SIZE,
    height_to_normal,
    load_texture_folder,
    procedural_bank,
    procedural_texture,
)
from helpers import tree_digest

BASE = ["render", "--objects", "duck", "--size", "320x240", "--distance", "0.35:0.6", "--split", "train",
        "--occlusion", "0.4", "--count", "4", "--seed", "3", "--occluders", "primitives,patches"]


def test_procedural_sets_are_deterministic_and_have_relief():
    a, b = procedural_bank(1), procedural_bank(1)
    assert [t.name for t in a] == list(TEXTURE_KINDS)
    for x, y in zip(a, b):
        assert np.array_equal(x.base, y.base) and np.array_equal(x.normal, y.normal)
        assert x.base.shape == (TEXTURE_SIZE, TEXTURE_SIZE, 3) and x.roughness.shape == (TEXTURE_SIZE,) * 2
        assert x.base.dtype == x.roughness.dtype == x.normal.dtype == np.uint8
        # relief: the normal map leans away from +z somewhere, and the colour varies
        assert (x.normal[..., 2] < 250).mean() > 0.01, x.name
        assert x.base.std() > 5, x.name
    seeds = [procedural_texture("wood", np.random.default_rng(s)).base for s in (1, 2)]
    assert not np.array_equal(*seeds)
    with pytest.raises(PvbenchError, match="texture kind 'glass'"):
        procedural_texture("glass", np.random.default_rng(0))


def test_a_height_ramp_gives_a_tilted_normal_with_opengl_y():
    ramp = np.tile(np.linspace(0, 1, 32, dtype=np.float32)[:, None], (1, 32))  # rises downwards (rows)
    n = height_to_normal(ramp, 32.0).astype(float) / 255 * 2 - 1
    mid = n[16, 16]
    assert abs(mid[0]) < 0.02 and mid[1] > 0.3 and mid[2] > 0.5  # facing +v (up the texture), where it is lower


def test_a_texture_folder_finds_each_material_and_its_maps(tmp_path):
    rng = np.random.default_rng(0)
    wood = tmp_path / "Wood051"
    wood.mkdir()
    cv2.imwrite(str(wood / "Wood051_1K_Color.jpg"), rng.integers(0, 255, (64, 64, 3), np.uint8))
    cv2.imwrite(str(wood / "Wood051_1K_Roughness.png"), np.full((64, 64), 50, np.uint8))
    dx = np.zeros((64, 64, 3), np.uint8)
    dx[..., 1] = 40  # BGR order: green 40 in the DirectX map
    cv2.imwrite(str(wood / "Wood051_1K_NormalDX.png"), dx)
    cv2.imwrite(str(tmp_path / "poster.png"), np.full((20, 30, 3), 200, np.uint8))
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "readme.txt").write_text("no images")
    sets = load_texture_folder(tmp_path)
    assert [s.name for s in sets] == ["Wood051", "poster"]
    w, p = sets
    assert w.base.shape == (TEXTURE_SIZE, TEXTURE_SIZE, 3) and int(w.roughness.mean()) == 50
    assert int(w.normal[..., 1].mean()) == 255 - 40  # flipped to the OpenGL convention
    assert int(p.roughness.mean()) == 204 and tuple(p.normal[0, 0]) == (128, 128, 255)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PvbenchError, match="no material in it"):
        load_texture_folder(empty)
    with pytest.raises(PvbenchError, match="not a folder"):
        load_texture_folder(tmp_path / "missing")


@pytest.mark.slow
def test_textured_primitives_render_the_same_bytes_and_pass_the_check(tmp_path):
    args = [*BASE, "--textures", "procedural", "--distractor-count", "1:3"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0  # with the dataset check at the end
    assert main([*args, "--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    assert tree_digest(tmp_path / "one") == tree_digest(tmp_path / "two")
    assert json.loads((tmp_path / "one" / "pvbench_manifest.json").read_text())["config"]["textures"] == "procedural"
    assert main([*BASE, "--out", str(tmp_path / "plain"), "--no-check"]) == 0
    assert "textures" not in json.loads((tmp_path / "plain" / "pvbench_manifest.json").read_text())["config"]


def test_texture_input_errors(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*BASE, "--textures", str(empty), "--out", str(tmp_path / "x")]) == 2
    assert "no material in it" in capsys.readouterr().err
    assert main([*BASE, "--textures", "procedural", "--scene", "robot", "--out", str(tmp_path / "x")]) == 2
    assert "--textures: the object scene's" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
