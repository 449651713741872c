"""The floating layout's textured wall (`pvbench render --backdrop`): it changes the colour and the depth
behind the objects, never a label, and takes no draw from the image's own generator."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pvbench.cli import main
from pvbench.dataset import BopDataset
from helpers import tree_digest

BASE = ["render", "--objects", "duck,cat", "--size", "320x240", "--distance", "0.35:0.6", "--split", "train",
        "--occlusion", "0.3", "--count", "4", "--seed", "11", "--no-check", "--textures", "procedural",
        "--lights", "1:2", "--shadows"]


def test_the_backdrop_stands_behind_the_objects_and_keeps_every_label(tmp_path):
    plain, wall, wall2 = tmp_path / "plain", tmp_path / "wall", tmp_path / "wall2"
    assert main([*BASE, "--out", str(plain)]) == 0
    assert main([*BASE, "--backdrop", "--out", str(wall)]) == 0
    assert main([*BASE, "--backdrop", "--out", str(wall2), "--workers", "2"]) == 0
    assert tree_digest(wall) == tree_digest(wall2)  # byte-identical with 1 and 2 workers
    config = json.loads((wall / "pvbench_manifest.json").read_text())["config"]
    assert config["backdrop"] is True
    assert "backdrop" not in json.loads((plain / "pvbench_manifest.json").read_text())["config"]
    a, b = BopDataset(plain, "train"), BopDataset(wall, "train")
    covered = []
    for la, lb in zip(a.labels, b.labels):
        sa, sb = a.load(la), b.load(lb)
        for t in range(len(la.targets)):
            np.testing.assert_array_equal(la.targets[t].T_m2c, lb.targets[t].T_m2c)
            assert np.array_equal(sa.masks[t], sb.masks[t]) and np.array_equal(sa.masks_visib[t], sb.masks_visib[t])
        objects = sa.depth > 0
        assert np.array_equal(sa.depth[objects], sb.depth[objects])  # nothing in front of an object
        behind = sb.depth[~objects]
        covered.append(float((behind > 0).mean()))
        # the wall is farther than every object pixel of the image
        assert behind[behind > 0].min() > sa.depth[objects].max()
        assert not np.array_equal(sa.rgb, sb.rgb)
    assert min(covered) > 0.3, covered  # a wall, not a sliver


@pytest.mark.parametrize("flags, message", [
    (["--backdrop", "--layout", "tabletop"], "--backdrop: the floating layout's wall"),
    (["--backdrop", "--scene", "robot"], "--backdrop"),
])
def test_backdrop_input_errors(tmp_path, capsys, flags, message):
    assert main([*BASE[:-3], *flags, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
