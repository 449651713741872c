"""`pvbench render`: label accuracy, occlusion control, determinism, resume, bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pvbench.cli import main
from pvbench.dataset import BopDataset
from pvbench.geometry.raster import mask_iou, rasterize_silhouette
from pvbench.render import backends
from helpers import cli, tree_digest

BASE = ["render", "--objects", "duck,cat", "--size", "320x240", "--distance", "0.35:0.6", "--split", "train"]



@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "ref"
    assert main([*BASE, "--count", "10", "--seed", "5", "--out", str(out)]) == 0
    return out


def full_mask_ious(root: Path) -> list[float]:
    ds = BopDataset(root, "train")
    ious = []
    for lab in ds.labels:
        s = ds.load(lab, depth=False)
        for gt_id, t in enumerate(lab.targets):
            mesh = ds.models.mesh(t.obj_id)
            sil = rasterize_silhouette(lab.camera.K, t.T_m2c, mesh.vertices, mesh.faces, lab.camera.width, lab.camera.height)
            ious.append(mask_iou(sil, s.masks[gt_id]))
    return ious


def test_full_masks_match_reprojected_models_egl(reference):
    ious = full_mask_ious(reference)
    assert len(ious) == 20
    assert min(ious) >= 0.98, ious


@pytest.mark.skipif("osmesa" not in backends.available_backends(), reason="OSMesa not installed")
def test_full_masks_match_reprojected_models_osmesa(tmp_path):
    out = tmp_path / "osm"
    proc = cli(*BASE, "--count", "4", "--backend", "osmesa", "--out", str(out), "--no-check")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "pvbench_manifest.json").read_text())["renderer"]["backend"] == "osmesa"
    assert min(full_mask_ious(out)) >= 0.98


def test_requested_occlusion_is_reached(reference):
    ds = BopDataset(reference, "train")
    occ = np.array([1 - t.px_count_visib / t.px_count_all for lab in ds.labels for t in lab.targets])
    stored = np.array([t.occlusion_measured for lab in ds.labels for t in lab.targets])
    np.testing.assert_allclose(occ, stored, atol=1e-12)
    assert np.mean(np.abs(occ - 0.4) <= 0.05) >= 0.95, occ
    # measured from the masks on disk too
    for lab in ds.labels[:3]:
        s = ds.load(lab, depth=False)
        for gt_id, t in enumerate(lab.targets):
            assert s.masks_visib[gt_id].sum() == t.px_count_visib
            assert not (s.masks_visib[gt_id] & ~s.masks[gt_id]).any()


def test_occlusion_range_is_covered(tmp_path):
    out = tmp_path / "range"
    assert main([*BASE, "--objects", "duck", "--occlusion", "0.2:0.6", "--count", "16", "--out", str(out), "--no-check"]) == 0
    ds = BopDataset(out, "train")
    occ = np.array([t.occlusion_measured for lab in ds.labels for t in lab.targets])
    req = np.array([t.occlusion_requested for lab in ds.labels for t in lab.targets])
    assert np.all(np.abs(occ - req) <= 0.05)
    assert occ.min() < 0.3 and occ.max() > 0.5, occ
    assert np.all((req >= 0.2) & (req <= 0.6))


def test_no_occlusion_means_no_occluders(tmp_path):
    out = tmp_path / "clear"
    assert main([*BASE, "--occlusion", "0", "--count", "3", "--out", str(out), "--no-check"]) == 0
    ds = BopDataset(out, "train")
    for lab in ds.labels:
        for t in lab.targets:
            assert t.px_count_visib == t.px_count_all


def test_same_seed_same_bytes_and_one_vs_two_workers(reference, tmp_path):
    again = tmp_path / "again"
    assert main([*BASE, "--count", "10", "--seed", "5", "--out", str(again), "--no-check"]) == 0
    assert tree_digest(again) == tree_digest(reference)
    two = tmp_path / "two"
    proc = cli(*BASE, "--count", "10", "--seed", "5", "--out", str(two), "--workers", "2", "--no-check")
    assert proc.returncode == 0, proc.stderr
    assert tree_digest(two) == tree_digest(reference)
    other = tmp_path / "other"
    assert main([*BASE, "--count", "2", "--seed", "6", "--out", str(other), "--no-check"]) == 0
    assert tree_digest(other)["train/000000/rgb/000000.png"] != tree_digest(reference)["train/000000/rgb/000000.png"]


def test_killed_run_resumes_to_the_same_dataset(reference, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "pvbench.cli", *BASE, "--count", "10", "--seed", "5", "--out", str(out), "--no-check"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        rgb = out / "train" / "000000" / "rgb"
        if rgb.is_dir() and len(list(rgb.glob("*.png"))) >= 4:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(list((out / "train" / "000000" / "rgb").glob("*.png"))) < 10, "killed too late to test resuming"
    resumed = cli(*BASE, "--count", "10", "--seed", "5", "--out", str(out), "--no-check")
    assert resumed.returncode == 0, resumed.stderr
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]
    assert tree_digest(out) == tree_digest(reference)


def test_rerun_does_nothing_on_a_complete_dataset_and_completes_a_larger_count(reference, tmp_path, capsys):
    before = {p: p.stat().st_mtime_ns for p in reference.rglob("*.png")}
    assert main([*BASE, "--count", "10", "--seed", "5", "--out", str(reference), "--no-check"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in reference.rglob("*.png")} == before
    bigger = tmp_path / "bigger"
    assert main([*BASE, "--count", "6", "--seed", "5", "--out", str(bigger), "--no-check"]) == 0
    assert main([*BASE, "--count", "10", "--seed", "5", "--out", str(bigger), "--no-check"]) == 0
    ref, big = tree_digest(reference), tree_digest(bigger)
    assert {k: v for k, v in big.items() if k != "pvbench_manifest.json"} == {k: v for k, v in ref.items() if k != "pvbench_manifest.json"}


def test_different_config_is_refused_unless_overwrite(reference, tmp_path, capsys):
    digest = tree_digest(reference)
    assert main([*BASE, "--count", "10", "--seed", "5", "--occlusion", "0.3", "--out", str(reference)]) == 2
    err = capsys.readouterr().err
    assert "different config" in err and "occlusion" in err and "--overwrite" in err
    assert tree_digest(reference) == digest  # nothing damaged
    copy = tmp_path / "copy"
    assert main([*BASE, "--count", "2", "--seed", "5", "--out", str(copy), "--no-check"]) == 0
    assert main([*BASE, "--count", "2", "--seed", "5", "--occlusion", "0.3", "--out", str(copy), "--overwrite", "--no-check"]) == 0
    assert json.loads((copy / "pvbench_manifest.json").read_text())["config"]["occlusion"] == "0.3"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--objects", "duck,dog"], "unknown object 'dog'; known objects: ape, can, cat"),
        (["--occlusion", "1.2"], "outside [0, 1)"),
        (["--occlusion", "-0.1"], "outside [0, 1)"),
        (["--occlusion", "1"], "outside [0, 1)"),
        (["--occlusion", "0.6:0.2"], "low end 0.6 exceeds its high end 0.2"),
        (["--occlusion", "a:b"], "expected a fraction"),
        (["--occlusion", "0.1:0.2:0.3"], "expected a fraction"),
        (["--size", "640"], "WIDTHxHEIGHT"),
        (["--count", "0"], "--count must be >= 1"),
        (["--occluders", "smoke"], "unknown kind smoke; known kinds: objects, primitives, patches"),
        (["--inplane", "200"], "--inplane 200: expected degrees in [0, 180]"),
        (["--inplane", "-5"], "--inplane -5: expected degrees in [0, 180]"),
    ],
)
def test_bad_input_is_one_clear_line(tmp_path, extra, message):
    out = tmp_path / "bad"
    proc = cli(*BASE, "--count", "1", "--out", str(out), *extra)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pvbench render: error:") and message in lines[0], proc.stderr
    assert not out.exists() or not any(out.iterdir())


def test_background_folder_without_images(tmp_path):
    empty = tmp_path / "bg"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    proc = cli(*BASE, "--count", "1", "--out", str(tmp_path / "o"), "--backgrounds", str(empty))
    assert proc.returncode == 2 and "no images found" in proc.stderr and str(empty) in proc.stderr


def test_user_backgrounds_are_used(tmp_path):
    import cv2

    bg = tmp_path / "bg"
    bg.mkdir()
    cv2.imwrite(str(bg / "a.png"), np.full((300, 400, 3), (10, 200, 30), np.uint8))
    out = tmp_path / "o"
    assert main([*BASE, "--objects", "duck", "--count", "1", "--out", str(out), "--backgrounds", str(bg), "--no-check"]) == 0
    s = BopDataset(out, "train").load(0)
    assert tuple(s.rgb[0, 0]) == (30, 200, 10)  # BGR on disk -> RGB in memory


def test_unwritable_output_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = cli(*BASE, "--count", "1", "--out", str(blocker / "sub"))
    assert proc.returncode == 2 and "cannot be written" in proc.stderr and "Traceback" not in proc.stderr
    assert blocker.read_text() == "x"


def test_not_a_pvbench_folder_is_left_alone(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    proc = cli(*BASE, "--count", "1", "--out", str(out), "--overwrite")
    assert proc.returncode == 2 and "not a pvbench dataset" in proc.stderr
    assert (out / "thesis.tex").read_text() == "precious"


def test_unavailable_backend_names_the_others(monkeypatch):
    from pvbench.errors import PvbenchError

    real = backends.probe

    def fake(name):
        return "libOSMesa not found (install: apt-get install libosmesa6)" if name == "osmesa" else real(name)

    monkeypatch.setattr(backends, "probe", fake)
    with pytest.raises(PvbenchError, match=r"backend 'osmesa' is not available: libOSMesa not found \(install: apt-get install libosmesa6\); available: egl"):
        backends.resolve("osmesa")
    with pytest.raises(PvbenchError, match="unknown backend 'vulkan'"):
        backends.resolve("vulkan")


def test_a_prefetched_probe_is_the_one_probe_waits_for(monkeypatch):
    """`prefetch` starts the probe early; `probe` then waits for that process (it starts none) and reports
    what a probe of its own reports; a prefetched probe never asked for is stopped at exit."""
    import subprocess

    backends.probe.cache_clear()
    expected = backends.probe("egl")
    backends.probe.cache_clear()
    started = []
    real_start = backends._start_probe

    def counting(backend):
        started.append(backend)
        return real_start(backend)

    monkeypatch.setattr(backends, "_start_probe", counting)
    try:
        backends.prefetch("auto")  # auto asks EGL first
        backends.prefetch("egl")  # already pending: not started twice
        assert started == ["egl"] and set(backends._PENDING) == {"egl"}
        assert backends.probe("egl") == expected and started == ["egl"] and not backends._PENDING
        backends.prefetch("vulkan")  # not a backend: nothing started
        assert started == ["egl"]
        backends.probe.cache_clear()
        backends.prefetch("egl")
        proc = backends._PENDING["egl"]
        backends._stop_pending()  # what exit does
        assert proc.poll() is not None and not backends._PENDING
        assert isinstance(proc, subprocess.Popen)
    finally:
        backends._stop_pending()
        backends.probe.cache_clear()


def test_render_ends_with_the_check_and_writes_a_preview(tmp_path, capsys):
    out = tmp_path / "p"
    sheet = tmp_path / "sheet.png"
    assert main([*BASE, "--count", "3", "--out", str(out), "--preview", str(sheet)]) == 0
    text = capsys.readouterr().out
    assert "pvbench check" in text and "OK: 0 errors" in text
    import cv2

    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[0] > 100 and img.std() > 10


def test_truncation_lets_targets_cross_the_border_and_counts_it_as_occlusion(tmp_path):
    out = tmp_path / "truncated"
    assert main(["render", "--objects", "duck", "--size", "320x240", "--distance", "0.3:0.45", "--split", "train",
                 "--occlusion", "0:0.7", "--truncation", "0.5", "--count", "8", "--seed", "2", "--out", str(out)]) == 0
    ds = BopDataset(out, "train")
    crossing = 0
    for lab in ds.labels:
        sample = ds.load(lab, depth=False)
        for gt_id, t in enumerate(lab.targets):
            full = sample.masks[gt_id]
            crossing += t.px_count_all > full.sum() + 5
            assert abs((1 - sample.masks_visib[gt_id].sum() / t.px_count_all) - t.occlusion_requested) <= 0.05 + 1e-9
    assert crossing >= 1
    assert main(["render", "--objects", "duck", "--truncation", "1.5", "--out", str(tmp_path / "bad")]) == 2
