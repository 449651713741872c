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


def fake_results(seed: int = 0):
    """A results table of the oracle and three variants on two objects and protocols (one seed each)."""
    import numpy as np
    import pandas as pd

    from pvbench import __version__
    from pvbench.benchmark.results import RESULTS_FORMAT

    rng = np.random.default_rng(seed)
    rows = []
    for protocol in ("lm", "lmo"):
        for variant, skill in (("oracle", 1.0), ("pvnet", 0.5), ("pvnet-vc", 0.6), ("cos-pvnet", 0.7)):
            for obj, obj_id in (("cat", 6), ("duck", 9)):
                for im in range(30):
                    occ = 0.0 if protocol == "lm" else rng.uniform(0.2, 0.7)
                    ok = variant == "oracle" or rng.random() < skill * (1 - occ / 2)
                    err = 0.001 if ok else 0.05
                    rows.append({
                        "results_format": RESULTS_FORMAT, "pvbench_version": __version__, "variant": variant,
                        "model": f"{variant}-{obj}", "object": obj, "obj_id": obj_id, "protocol": protocol,
                        "scene_id": 0, "im_id": im, "gt_id": 0, "symmetric": False, "diameter_m": 0.1, "occlusion": occ,
                        "pose_found": True, "reason": "", "add_m": err, "adds_m": err, "addss_m": err, "proj_px": 1.0 if ok else 9.0,
                        "re_deg": 1.0, "te_m": 0.01, "kp_err_px": 0.5, "mask_iou": 0.9, "add_pass": ok, "proj_pass": ok,
                        "cm5deg_pass": ok, "net_ms": 50.0, "vote_ms": 2.0, "pnp_ms": 0.5, "other_ms": 1.0, "device": "cpu",
                        "reference": {"lm": "LINEMOD", "lmo": "LM-O"}[protocol],
                        "R_est": "1 0 0 0 1 0 0 0 1", "t_est_m": "0.01 -0.02 0.7", "time_s": 0.0535,
                        "pose_accepted": True, "filter": {"oracle": "", "pvnet": "plain"}.get(variant, variant),
                        "method": variant,
                        "train_seed": None if variant == "oracle" else 0, "model_notes": "",
                        "depth_err_rel": 0.002 if ok else 0.06, "addss_true_t_m": 0.001 if ok else 0.02,
                        "addss_true_r_m": err, "refinement": "",
                        "first_crop_off": np.nan if variant == "oracle" else (0.05 if ok else 1.5),
                        "first_crop_scale": np.nan if variant == "oracle" else 1.0,
                    })
    return pd.DataFrame(rows)
