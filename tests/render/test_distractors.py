"""Distractors (`pvbench render --distractor-count`, `--distractors DIR`): unlabelled, clear of the targets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pvbench.cli import main
from pvbench.dataset import BopDataset
from helpers import tree_digest

BASE = ["render", "--objects", "duck", "--size", "320x240", "--distance", "0.35:0.6", "--split", "train",
        "--occlusion", "0.3", "--count", "4", "--seed", "9", "--no-check"]


@pytest.mark.slow
def test_distractors_change_the_image_but_not_the_labels(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.torus(40.0, 12.0).export(meshes / "ring.ply")  # millimetres, no colour: tinted
    trimesh.creation.box((0.05, 0.03, 0.08)).export(meshes / "brick.obj")  # metres
    clean, busy = tmp_path / "clean", tmp_path / "busy"
    assert main([*BASE, "--out", str(clean)]) == 0
    args = [*BASE, "--distractor-count", "3:5", "--distractors", str(meshes), "--out", str(busy)]
    assert main(args) == 0
    assert main([*args[:-1], str(tmp_path / "again"), "--workers", "2"]) == 0
    assert tree_digest(tmp_path / "again") == tree_digest(busy)
    a, b = BopDataset(clean, "train"), BopDataset(busy, "train")
    for la, lb in zip(a.labels, b.labels):
        sa, sb = a.load(la, depth=False), b.load(lb, depth=False)
        assert len(lb.targets) == 1 and lb.targets[0].obj_id == la.targets[0].obj_id
        # the distractors never touch a target: every mask as in the clean image, the pose too
        assert np.array_equal(sa.masks[0], sb.masks[0]) and np.array_equal(sa.masks_visib[0], sb.masks_visib[0])
        np.testing.assert_allclose(lb.targets[0].T_m2c, la.targets[0].T_m2c)
    changed = sum(not np.array_equal(a.load(x, depth=False).rgb, b.load(y, depth=False).rgb)
                  for x, y in zip(a.labels, b.labels))
    assert changed == 4
    manifest = json.loads((busy / "pvbench_manifest.json").read_text())
    assert manifest["config"]["distractors"] == [3, 5]


def test_distractor_input_errors(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*BASE, "--distractor-count", "2", "--distractors", str(empty), "--out", str(tmp_path / "x")]) == 2
    assert "no mesh file" in capsys.readouterr().err
    assert main([*BASE, "--distractors", str(empty), "--out", str(tmp_path / "x")]) == 2
    assert "--distractor-count" in capsys.readouterr().err
    assert main([*BASE, "--distractor-count", "2", "--scene", "robot", "--out", str(tmp_path / "x")]) == 2
    assert "object scene" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
