"""The CI profile: render, train every variant (tiny), evaluate, write the tables.

Runs the CLI as a user would, in a fresh workspace. Floors, measured on a
2-core machine after the `tiny` profile (8 unoccluded test images of duck,
in-plane rotations within +-45 degrees; pvnet-vc as its paper trains it, the
last layer of the trained pvnet): pvnet reached mean mask IoU 0.71 and
keypoint error 23 px, pvnet-vc 0.71 and 27 px, cos-pvnet 0.69 and 31 px.
The floors sit at about half the IoU and twice the error. cos-pvnet's depends
on the profile's ramp of the pixel-weight loss (``e_rampup``): with its full
weight from the first step it predicted no object pixel at all after 200 steps.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import make_bop_folder, parse_bop19

from pvbench.benchmark.bop19 import ORACLE_METHOD
from pvbench.benchmark.results import read_results

VARIANTS = ("pvnet", "pvnet-vc", "cos-pvnet")
#: variant -> (mean mask IoU above, mean keypoint error in px below), on `lm`
FLOORS = {"pvnet": (0.35, 45.0), "pvnet-vc": (0.35, 50.0), "cos-pvnet": (0.3, 60.0)}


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
    for v in VARIANTS:  # pvnet-vc as its paper trains it: the last layer of the trained pvnet
        head = ["--strategy", "vc-head", "--init-from", str(ws / "models" / "pvnet-duck-tiny")] if v == "pvnet-vc" else []
        pv(ws, "train", "--variant", v, "--objects", "duck", "--profile", "tiny", "--data", str(data), "--no-progress", *head)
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
    # where ADD(-S) fails: the oracle passes with either half of its pose alone
    assert "| oracle | 8 | 100.0 | 100.0 | 100.0 |" in (tables / "lm-errors.md").read_text()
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
    rows = df[(df["method"] == variant) & (df["protocol"] == "lm")]
    assert len(rows) == 8
    iou_floor, kp_floor = FLOORS[variant]
    assert rows["mask_iou"].mean() > iou_floor, rows["mask_iou"].describe()
    assert rows["kp_err_px"].mean() < kp_floor, rows["kp_err_px"].describe()


def test_filter_ablation_rows_and_the_plain_filter_votes_with_every_pixel(workspace):
    df = read_results(workspace / "results" / "results.csv")
    lm = df[df["protocol"] == "lm"]
    assert set(lm["method"]) == {"oracle", "pvnet", "pvnet-vc", "pvnet-vc/plain", "cos-pvnet", "cos-pvnet/plain"}
    assert set(lm.loc[lm["method"] == "pvnet-vc/plain", "filter"]) == {"plain"}
    assert set(lm.loc[lm["method"] == "pvnet-vc", "filter"]) == {"pvnet-vc"}
    # the same network: the same masks, whichever filter votes
    a = lm[lm["method"] == "pvnet-vc"].sort_values("im_id")["mask_iou"].to_numpy()
    b = lm[lm["method"] == "pvnet-vc/plain"].sort_values("im_id")["mask_iou"].to_numpy()
    assert (a == b).all()

    from pvbench.dataset.reader import BopDataset
    from pvbench.pvnet.predict import Predictor

    ds = BopDataset(workspace / "protocols" / "lm" / "duck", "test")
    sample = ds.load(0, depth=False)
    ckpt = workspace / "models" / "pvnet-vc-duck-tiny"
    plain = Predictor(ckpt, device="cpu", pixel_filter="plain").predict(sample.rgb, ds.labels[0].camera)[0]
    own = Predictor(ckpt, device="cpu").predict(sample.rgb, ds.labels[0].camera)[0]
    assert plain.mask.sum() > 0
    assert (plain.n_pixels_used == plain.mask.sum()).all(), (plain.n_pixels_used, plain.mask.sum())
    assert (own.n_pixels_used <= plain.n_pixels_used).all()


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

    assert "unknown protocol 'nope'; known: lm, lmo" in fail("evaluate", "--protocols", "nope")
    assert "give --bop-dir too" in fail("evaluate", "--bop-reference", "LM-O")
    assert "--bop-reference 'ycbv': expected LINEMOD, LM-O, none or auto" in fail("evaluate", "--bop-reference", "ycbv")
    assert "no trained model in" in fail("evaluate", ws=tmp_path / "empty") and "pvbench train" in fail("evaluate", ws=tmp_path / "empty")
    assert "unknown variant" in fail("evaluate", "--variants", "yolo")
    err = fail("evaluate", "--models", "pvnet-duck-tiny,nope")
    assert "no model named nope in" in err and "models there: cos-pvnet-duck-tiny, pvnet-duck-tiny, pvnet-vc-duck-tiny" in err
    assert "unknown pixel filter nope; known: plain" in fail("evaluate", "--filter", "nope")
    assert "needs the two-stage pipeline" in fail("evaluate", "--refine", "contour", "--protocols", "lm", "--count", "1")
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


def test_evaluate_models_replaces_only_their_rows(workspace, tmp_path):
    import shutil

    out = tmp_path / "results"
    out.mkdir()
    shutil.copy(workspace / "results" / "results.csv", out / "results.csv")
    before = read_results(out / "results.csv")
    pv(workspace, "evaluate", "--models", "pvnet-duck-tiny", "--protocols", "lm", "--count", "8", "--overlays", "0",
       "--no-oracle", "--out", str(out))
    after = read_results(out / "results.csv")
    key = ["protocol", "method", "im_id"]
    assert len(after) == len(before)
    assert sorted(map(tuple, after[key].to_numpy())) == sorted(map(tuple, before[key].to_numpy()))
    # the same model, images and seed: the re-scored rows equal the old ones; the others are kept as they were
    cols = ["protocol", "method", "im_id", "add_pass", "proj_pass", "kp_err_px"]
    a = after[cols].sort_values(key).reset_index(drop=True)
    b = before[cols].sort_values(key).reset_index(drop=True)
    assert a.equals(b)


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
    assert obj["pose_accepted"] in (True, False) and (obj["pose_accepted"] or obj["reason"])
    assert data[0]["pixel_filter"] == "plain" and len(obj["voting_pixels"]) == 9
    assert (tmp_path / f"{image.stem}_overlay.png").stat().st_size > 1000
    # a filter that needs the confidence output pvnet does not have: a clear error
    env = dict(os.environ, PVBENCH_WORKSPACE=str(workspace))
    proc = subprocess.run([sys.executable, "-m", "pvbench.cli", "predict", "--checkpoint",
                           str(workspace / "models" / "pvnet-duck-tiny"), str(image), "--filter", "pvnet-vc"],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 2 and "pixel filter 'pvnet-vc' needs the 'conf' output" in proc.stderr, proc.stderr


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


def test_bop19_files_follow_the_format_and_match_the_results(workspace):
    df = read_results(workspace / "results" / "results.csv")
    folder = workspace / "results" / "bop19"
    names = sorted(p.name for p in folder.iterdir())
    assert f"{ORACLE_METHOD}_pvbenchlm-test.csv" in names and f"{ORACLE_METHOD}_pvbenchlmo-test.csv" in names
    for name in names:
        method, rest = name.removesuffix(".csv").split("_")
        dataset, split = rest.split("-")
        assert split == "test" and dataset in ("pvbenchlm", "pvbenchlmo"), name
        label = "oracle" if method == ORACLE_METHOD else method.removeprefix("pvbench-").replace(".", "/")
        rows = df[(df["method"] == label) & (df["protocol"] == dataset.removeprefix("pvbench")) & df["pose_found"]]
        got = parse_bop19(folder / name)
        assert len(got) == len(rows), name
        merged = got.merge(rows.assign(scene_id=1000 * rows["obj_id"] + rows["scene_id"]), on=["scene_id", "im_id", "obj_id"],
                           validate="one_to_one")
        for t_mm, t_m in zip(merged["t_mm"], merged["t_est_m"]):
            assert abs(t_mm - [1000 * float(v) for v in t_m.split()]).max() < 1e-6
        assert (abs(merged["time"] - merged["time_s"]) < 1e-6).all()  # one model, one target per image


def test_bop_dir_alone_evaluates_that_set_and_its_reference_comes_from_its_content(workspace, tmp_path):
    """``bop-lm-o`` holds one object per image (LINEMOD-like), ``lm`` several (LM-O-like)."""
    single = make_bop_folder(tmp_path / "bop-lm-o", [[9], [9]])
    several = make_bop_folder(tmp_path / "lm", [[9, 6]])
    out = tmp_path / "res"
    common = ("--objects", "duck", "--variants", "pvnet", "--out", str(out), "--overlays", "0")
    pv(workspace, "evaluate", "--bop-dir", str(single), *common)
    df = read_results(out / "results.csv")
    assert set(df["protocol"]) == {"bop-bop-lm-o"} and set(df["reference"]) == {"LINEMOD"}
    assert len(df) == 2 * 4  # pvnet and the oracle on 4 images
    pv(workspace, "evaluate", "--bop-dir", str(several), "--protocols", "lm", "--count", "2", *common)
    df = read_results(out / "results.csv")
    refs = df.groupby("protocol")["reference"].unique().map(list).to_dict()
    assert refs == {"bop-bop-lm-o": ["LINEMOD"], "bop-lm": ["LM-O"], "lm": ["LINEMOD"]}
    pv(workspace, "tables", "--results", str(out / "results.csv"), "--quiet")
    tables = out / "tables"
    assert "reported: BB8 (robot T.I)" in (tables / "bop-bop-lm-o-proj2d.md").read_text()
    lmo = (tables / "bop-lm-add.md").read_text()
    assert "reported: OURS=pvnet-vc (robot T.IV)" in lmo and "real LM-O" in lmo
    assert (out / "bop19" / f"{ORACLE_METHOD}_lm-test.csv").is_file()  # bop-lm-o: LINEMOD's BOP name
    assert (out / "bop19" / f"{ORACLE_METHOD}_lmo-test.csv").is_file()  # lm: LM-O's
    pv(workspace, "evaluate", "--bop-dir", str(several), "--bop-reference", "none", *common)
    df = read_results(out / "results.csv")
    assert set(df[df["protocol"] == "bop-lm"]["reference"]) == {""}
    pv(workspace, "tables", "--results", str(out / "results.csv"), "--quiet")
    assert "reported:" not in (tables / "bop-lm-add.md").read_text()


def _relabel(src: Path, dst: Path, name: str, obj_id: int) -> None:
    """A copy of the model in ``src`` that says it predicts ``name`` (a second model of the same variant)."""
    import torch

    ck = torch.load(src / "checkpoint.pt", weights_only=True)
    ck["meta"]["objects"] = [{"name": name, "id": obj_id}]
    ck["meta"]["data"] = {k: v for k, v in ck["meta"]["data"].items() if k != "root"}  # keypoints: bundled models
    dst.mkdir(parents=True)
    torch.save(ck, dst / "checkpoint.pt")


def test_overlays_are_saved_and_gridded_per_model(workspace, tmp_path):
    import shutil

    import cv2

    ws = tmp_path / "two"
    shutil.copytree(workspace / "models" / "pvnet-duck-tiny", ws / "models" / "pvnet-duck-tiny")
    _relabel(workspace / "models" / "pvnet-duck-tiny", ws / "models" / "pvnet-cat-tiny", "cat", 6)
    shutil.copytree(workspace / "protocols" / "lm" / "duck", ws / "protocols" / "lm" / "duck")
    pv(ws, "evaluate", "--protocols", "lm", "--count", "2", "--overlays", "2")
    overlays = ws / "results" / "overlays" / "lm"
    for model, obj in (("pvnet-duck-tiny", "duck"), ("pvnet-cat-tiny", "cat")):
        files = sorted((overlays / "pvnet" / model).glob("*.png"))
        assert len(files) == 2 and all(f.name.startswith(f"{obj}_") for f in files), (model, files)
    assert len(list((overlays / "oracle" / "oracle").glob("*.png"))) == 4
    assert not list((overlays / "pvnet").glob("*.png"))
    pv(ws, "tables", "--quiet")
    grid = cv2.imread(str(ws / "results" / "figures" / "lm-overlays.png"))
    assert grid.shape[:2] == (4 * 480, 2 * 640)  # cat and duck rows; oracle and pvnet columns
    for row in range(4):  # every pvnet tile is an overlay (a missing one is black below its label)
        assert grid[row * 480 + 60 : (row + 1) * 480, 640:].any(), row
