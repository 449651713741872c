"""Helpers shared by several test modules (the tests folder is on sys.path, see conftest)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from pvbench.geometry.transforms import make_transform

#: 9 keypoints of a 10 x 7 x 5 cm object: the centre and 8 spread surface points (metres).
KEYPOINTS_3D = np.array(
    [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [-0.05, 0.0, 0.0], [0.0, 0.035, 0.0], [0.0, -0.035, 0.0],
     [0.03, 0.02, 0.018], [-0.03, -0.018, 0.02], [0.025, -0.02, -0.02], [-0.025, 0.02, -0.018]]
)
#: A pose 0.7 m in front of the camera.
T_TRUE = make_transform(cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0], [0.03, -0.02, 0.7])


def cli(*args: str) -> subprocess.CompletedProcess:
    """Run ``pvbench ARGS`` in a subprocess, as a user would."""
    return subprocess.run([sys.executable, "-m", "pvbench.cli", *args], capture_output=True, text=True, timeout=600)


def tree_digest(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root``, by relative path."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def make_bop_folder(root: Path, scenes: list[list[int]], n_images: int = 2, seed: int = 0) -> Path:
    """A small BOP test split without OpenGL: scene ``k`` holds ``n_images`` images, each annotating
    every object id of ``scenes[k]`` (one id per scene: LINEMOD-like; several: LM-O-like)."""
    from pvbench.dataset.models import open_models
    from pvbench.dataset.synthetic import DEPTH_SCALE, make_sample
    from pvbench.dataset.writer import SceneWriter, write_camera_json
    from pvbench.geometry.camera import LINEMOD_CAMERA

    models = open_models()
    models.subset(sorted({i for ids in scenes for i in ids})).write(root / "models")
    write_camera_json(root, LINEMOD_CAMERA, DEPTH_SCALE)
    for scene_id, ids in enumerate(scenes):
        writer = SceneWriter(root, "test", scene_id)
        for im in range(n_images):
            sample = make_sample(models, ids, im, seed + scene_id)
            sample.label.split, sample.label.scene_id = "test", scene_id
            writer.add(sample)
        writer.flush()
    return root


#: BOP19 results CSV header (bop_toolkit's format).
BOP19_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def parse_bop19(path: Path):
    """Read a BOP19 results CSV by the format's rules alone, asserting them on every line:
    7 fields, R 9 numbers (orthonormal within 1e-6, det 1), t 3 numbers, one time per image (> 0 or -1).

    Returns a DataFrame with ``scene_id, im_id, obj_id, score``, ``R`` (3, 3), ``t_mm`` (3,) and ``time`` (s).
    """
    import pandas as pd

    lines = path.read_text().splitlines()
    assert lines[0] == BOP19_HEADER, path
    rows = []
    for n, line in enumerate(lines[1:], 2):
        fields = line.split(",")
        assert len(fields) == 7, (path, n, line)
        scene, im, obj = (int(f) for f in fields[:3])
        R = np.array([float(v) for v in fields[4].split()])
        t = np.array([float(v) for v in fields[5].split()])
        assert R.shape == (9,) and t.shape == (3,), (path, n)
        R = R.reshape(3, 3)
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-6 and abs(np.linalg.det(R) - 1) < 1e-6, (path, n)
        rows.append({"scene_id": scene, "im_id": im, "obj_id": obj, "score": float(fields[3]), "R": R, "t_mm": t,
                     "time": float(fields[6])})
    df = pd.DataFrame(rows)
    assert len(df), f"{path}: no estimate"
    assert (df.groupby(["scene_id", "im_id"])["time"].nunique() == 1).all(), f"{path}: several times for one image"
    assert ((df["time"] > 0) | (df["time"] == -1)).all(), path
    return df
