"""The CI profile: render, train every variant (tiny), evaluate, write the tables.

Runs the CLI as a user would, in a fresh workspace. Floors, measured on this
2-core machine after the `tiny` profile (8 unoccluded test images of duck,
in-plane rotations within +-45 degrees, 2026-12-13, session 3): pvnet reached
mean mask IoU 0.60 and keypoint error 41 px, pvnet-vc 0.36 and 40 px,
cos-pvnet 0.21 and 81 px. The floors sit at about half the IoU and 1.5-1.7x
the error. cos-pvnet's depends on the profile's ramp of the pixel-weight loss
(``e_rampup``): with its full weight from the first step it predicted no
object pixel at all after 200 steps.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pvbench.benchmark.results import read_results

VARIANTS = ("pvnet", "pvnet-vc", "cos-pvnet")
#: variant -> (mean mask IoU above, mean keypoint error in px below), on `lm`
FLOORS = {"pvnet": (0.3, 70.0), "pvnet-vc": (0.18, 70.0), "cos-pvnet": (0.1, 130.0)}


def pv(ws: Path, *args: str, timeout: int = 900) -> str:
    env = dict(os.environ, PVBENCH_WORKSPACE=str(ws))
    proc = subprocess.run([sys.executable, "-m", "pvbench.cli", *args], capture_output=True, text=True, env=env, timeout=timeout)
    assert proc.returncode == 0, f"pvbench {' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    ws = tmp_path_factory.mktemp("e2e")
    data = ws / "datasets" / "duck-train"
    pv(ws, "render", "--objects", "duck", "--occlusion", "0:0.4", "--split", "train", "--count", "48", "--out", str(data), "--no-check")
    for v in VARIANTS:
        pv(ws, "train", "--variant", v, "--objects", "duck", "--profile", "tiny", "--data", str(data), "--no-progress")
    pv(ws, "evaluate", "--protocols", "lm,lmo", "--count", "8", "--overlays", "2")
    pv(ws, "tables", "--quiet")
    return ws


def test_tables_have_every_method_object_and_protocol(workspace):
    tables = workspace / "results" / "tables"
    for protocol in ("lm", "lmo"):
        for metric in ("proj2d", "add", "cm5deg"):
            md = (tables / f"{protocol}-{metric}.md").read_text()
            for method in ("oracle", *VARIANTS):
                assert f"{method} (measured)" in md, (protocol, metric, method)
            assert "| duck |" in md and "| mean |" in md
            for ext in ("csv", "tex"):
                assert (tables / f"{protocol}-{metric}.{ext}").is_file()
    index = (workspace / "results" / "index.md").read_text()
    assert "## Protocol `lm`" in index and "## Protocol `lmo`" in index and "## Speed" in index
    assert "reported: OURS=pvnet-vc (robot T.IV)" in (tables / "lmo-add.md").read_text()
    figures = workspace / "results" / "figures"
    for f in ("lm-curves.png", "lmo-occlusion.png", "lm-overlays.png"):
        assert (figures / f).stat().st_size > 1000, f


def test_oracle_is_perfect_on_unoccluded_data(workspace):
    df = read_results(workspace / "results" / "results.csv")
    oracle = df[(df["variant"] == "oracle") & (df["protocol"] == "lm")]
    assert len(oracle) == 8
    assert oracle["add_pass"].all() and oracle["proj_pass"].all() and oracle["cm5deg_pass"].all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_trained_variants_score_above_the_floor(workspace, variant):
    df = read_results(workspace / "results" / "results.csv")
    rows = df[(df["variant"] == variant) & (df["protocol"] == "lm")]
    assert len(rows) == 8
    iou_floor, kp_floor = FLOORS[variant]
    assert rows["mask_iou"].mean() > iou_floor, rows["mask_iou"].describe()
    assert rows["kp_err_px"].mean() < kp_floor, rows["kp_err_px"].describe()


def test_tables_are_byte_identical_on_a_fixed_results_file(workspace, tmp_path):
    env = dict(os.environ, PVBENCH_WORKSPACE=str(workspace))
    results = workspace / "results" / "results.csv"
    for out in ("a", "b"):
        subprocess.run([sys.executable, "-m", "pvbench.cli", "tables", "--results", str(results), "--out", str(tmp_path / out), "--quiet"],
                       check=True, capture_output=True, env=env)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_evaluate_and_tables_bad_input(workspace, tmp_path):
    env = dict(os.environ, PVBENCH_WORKSPACE=str(workspace))

    def fail(*args, ws=None):
        e = dict(env, PVBENCH_WORKSPACE=str(ws or workspace))
        proc = subprocess.run([sys.executable, "-m", "pvbench.cli", *args], capture_output=True, text=True, env=e)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        return proc.stderr

    assert "unknown protocol 'nope'; known protocols: lm, lmo" in fail("evaluate", "--protocols", "nope")
    assert "no trained model in" in fail("evaluate", ws=tmp_path / "empty") and "pvbench train" in fail("evaluate", ws=tmp_path / "empty")
    assert "unknown variant" in fail("evaluate", "--variants", "yolo")
    # a real BOP folder (here a small cat-only one) that lacks the trained object
    from pvbench.dataset.models import open_models
    from pvbench.dataset.synthetic import make_dataset

    cats = tmp_path / "lmo"
    make_dataset(cats, open_models(), [6], n_images=2, split="test")
    err = fail("evaluate", "--protocols", "lm", "--objects", "duck", "--bop-dir", str(cats), "--count", "2")
    assert "has no duck; it contains: cat" in err
    bad = tmp_path / "bad.csv"
    bad.write_text("variant,object\npvnet,duck\n")
    assert "missing columns" in fail("tables", "--results", str(bad))


def test_predict_writes_json_and_overlays(workspace, tmp_path):
    import json

    image = sorted((workspace / "protocols" / "lm" / "duck" / "test" / "000000" / "rgb").glob("*.png"))[0]
    out_json = tmp_path / "pred.json"
    pv(workspace, "predict", "--checkpoint", str(workspace / "models" / "pvnet-duck-tiny"), str(image),
       "--overlay", str(tmp_path), "--json", str(out_json))
    data = json.loads(out_json.read_text())
    assert len(data) == 1 and data[0]["variant"] == "pvnet"
    obj = data[0]["objects"][0]
    assert obj["object"] == "duck" and obj["obj_id"] == 9
    assert set(obj["timings_ms"]) == {"prepare", "network", "voting", "pnp"}
    assert len(obj["keypoints_2d"]) == 9 and len(obj["keypoint_covariances_px2"]) == 9
    assert obj["pose_found"] == (obj["R"] is not None) and (obj["pose_found"] or obj["reason"])
    assert (tmp_path / f"{image.stem}_overlay.png").stat().st_size > 1000


def test_evaluate_refuses_a_test_set_of_older_settings_until_rerender(workspace, tmp_path):
    import json
    import shutil

    ws = tmp_path / "old"
    shutil.copytree(workspace / "models" / "pvnet-duck-tiny", ws / "models" / "pvnet-duck-tiny")
    old = ws / "protocols" / "lm" / "duck"
    pv(ws, "render", "--objects", "duck", "--occlusion", "0", "--one-per-image", "--seed", "1009", "--split", "test",
       "--count", "2", "--inplane", "180", "--out", str(old), "--no-check")
    args = ("evaluate", "--protocols", "lm", "--objects", "duck", "--variants", "pvnet", "--count", "2", "--overlays", "0")
    env = dict(os.environ, PVBENCH_WORKSPACE=str(ws))
    proc = subprocess.run([sys.executable, "-m", "pvbench.cli", *args], capture_output=True, text=True, env=env)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "protocol 'lm': the test set of duck" in proc.stderr and "max_inplane_deg: 180.0 -> 45.0" in proc.stderr
    assert "--rerender" in proc.stderr
    assert json.loads((old / "pvbench_manifest.json").read_text())["config"]["max_inplane_deg"] == 180.0  # untouched
    pv(ws, *args, "--rerender")
    assert json.loads((old / "pvbench_manifest.json").read_text())["config"]["max_inplane_deg"] == 45.0
