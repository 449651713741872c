"""ONNX export and the onnxruntime runtime: equality with torch, the metadata, int8, the plain example, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import cli

pytest.importorskip("onnxruntime")

from pvbench.dataset.images import read_rgb  # noqa: E402
from pvbench.dataset.reader import BopDataset  # noqa: E402
from pvbench.errors import PvbenchError  # noqa: E402
from pvbench.pvnet.export import OnnxNetwork, export_onnx, read_metadata  # noqa: E402
from pvbench.pvnet.predict import Predictor, _split_object  # noqa: E402
from pvbench.pvnet.voting import vote_keypoints  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "onnx_pose.py"
VARIANTS = ("pvnet", "pvnet-vc", "cos-pvnet")


def _ok(p: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert p.returncode == 0, p.stderr[-2000:]
    return p


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A small duck set and a short two-stage run of every variant (object-centric 64x64 crops)."""
    root = tmp_path_factory.mktemp("export")
    data = root / "duck"
    _ok(cli("render", "--objects", "duck", "--occlusion", "0:0.4", "--split", "train,test", "--count", "12",
            "--out", str(data), "--no-check", "--workers", "1"))
    models = {}
    for v in VARIANTS:
        out = root / v
        _ok(cli("train", "--variant", v, "--objects", "duck", "--profile", "tiny", "--steps", "80", "--data", str(data),
                "--object-crop", "64", "--out", str(out), "--no-progress"))
        models[v] = out
    return root, data, models


def _network_inputs(predictor: Predictor, images) -> list[torch.Tensor]:
    """The inputs the predictor gives its network for ``images`` (every pass)."""
    seen, net = [], predictor.model

    def recording(x):
        seen.append(x.clone())
        return net(x)

    predictor.model = recording
    for rgb, camera in images:
        predictor.predict(rgb, camera)
    predictor.model = net
    return seen


@pytest.mark.parametrize("variant", VARIANTS)
def test_onnx_matches_torch_on_rendered_images(trained, variant, tmp_path) -> None:
    root, data, models = trained
    path = tmp_path / f"{variant}.onnx"
    meta = export_onnx(models[variant], path)
    assert meta["meta"]["variant"] == variant and meta["pipeline"] == "two-stage"
    assert set(meta["outputs"]) == ({"seg", "vertex", "conf"} if variant != "pvnet" else {"seg", "vertex"})
    torch_p = Predictor(models[variant], device="cpu")
    onnx_p = Predictor(path, runtime="onnx", threads=1)
    assert onnx_p.label == torch_p.label + ":onnx"
    ds = BopDataset(data, "test")
    images = [(read_rgb(lab.rgb_path), lab.camera) for lab in ds.labels[:5]]
    inputs = _network_inputs(torch_p, images)
    assert len(inputs) >= 10 and {tuple(x.shape[2:]) for x in inputs} > {(64, 64)}  # whole images and crops
    k = torch_p.meta.num_keypoints
    diffs = []
    for x in inputs:
        with torch.no_grad():
            a = torch_p.model(x)
        b = onnx_p.model(x)
        for name in a:
            assert (a[name] - b[name]).abs().max().item() < 1e-4, name
        # the same outputs give the same votes (same seed)
        votes = []
        for out in (a, b):
            view = _split_object(out, 0, k, 1)
            mask = view["seg"][1] > view["seg"][0]
            g = torch.Generator().manual_seed(0)
            votes.append(vote_keypoints(mask, view["vertex"], view.get("conf") if torch_p.filter.needs_conf else None,
                                        torch_p.voting, g, variant=torch_p.filter).mean.numpy())
        assert np.array_equal(np.isfinite(votes[0]), np.isfinite(votes[1]))
        ok = np.isfinite(votes[0]).all(axis=1)
        diffs += np.abs(votes[0][ok] - votes[1][ok]).max(axis=1).tolist()
    # RANSAC's winner is a discrete choice: on these barely trained networks (a first pass may call most of
    # the image the object) a borderline inlier can flip it and move a keypoint by up to a few pixels (seen:
    # 2 px, 1 keypoint in 30, with 2 threads); on a trained network every keypoint agreed within 2e-5 px
    # (docs/deploy.md). Here nine in ten must agree within 0.01 px, and the median within 0.001 px.
    diffs = np.array(diffs)
    assert len(diffs) >= 50 and np.mean(diffs < 0.01) >= 0.9 and np.median(diffs) < 1e-3


def test_predict_gives_the_same_json_with_either_runtime_and_the_metadata_stands_alone(trained, tmp_path) -> None:
    root, data, models = trained
    path = tmp_path / "m.onnx"
    p = _ok(cli("export", "--checkpoint", str(models["pvnet"]), "--out", str(path)))
    assert "-> " in p.stdout and path.is_file()
    image = next((data / "test").rglob("rgb/*.png"))
    outs = {}
    for runtime, ckpt in (("torch", models["pvnet"]), ("onnx", path)):
        p = _ok(cli("predict", "--runtime", runtime, "--checkpoint", str(ckpt), str(image), "--json",
                    str(tmp_path / f"{runtime}.json"), "--overlay", str(tmp_path / runtime)))
        outs[runtime] = json.loads((tmp_path / f"{runtime}.json").read_text())[0]
    assert outs["onnx"]["runtime"] == "onnx" and outs["torch"]["runtime"] == "torch"
    assert set(outs["onnx"]) == set(outs["torch"])
    assert set(outs["onnx"]["objects"][0]) == set(outs["torch"]["objects"][0])
    meta = read_metadata(path)
    assert meta["camera"].startswith("OpenCV pinhole") and len(meta["keypoints_3d"]["9"]) == 9
    assert meta["voting"]["filter"] == "plain" and meta["inputs"]["image"]["layout"] == "NCHW"
    # the training set gone, the export still predicts: keypoints and box travel in the file
    alone = Predictor(path, runtime="onnx", threads=1)
    assert np.allclose(alone.keypoints_3d[9], np.array(meta["keypoints_3d"]["9"]))
    # the contour fit runs on either runtime's outputs, and the JSON keeps PnP's translation beside it
    refined = {}
    for runtime, ckpt in (("torch", models["pvnet"]), ("onnx", path)):
        _ok(cli("predict", "--runtime", runtime, "--checkpoint", str(ckpt), str(image), "--refine", "contour",
                "--json", str(tmp_path / f"{runtime}-refined.json")))
        refined[runtime] = json.loads((tmp_path / f"{runtime}-refined.json").read_text())[0]["objects"][0]
    for r in refined.values():
        assert "refine" in r["timings_ms"] and (r["refinement"] is None) == (not r["pose_found"])
        if r["pose_found"]:
            assert len(r["t_pnp_m"]) == 3 and r["refinement"]["accepted"] == (r["t_m"] != r["t_pnp_m"])
    if all(r["pose_found"] for r in refined.values()):
        assert refined["onnx"]["refinement"]["accepted"] == refined["torch"]["refinement"]["accepted"]


def test_int8_export_is_calibrated_and_labelled(trained, tmp_path) -> None:
    root, data, models = trained
    path = tmp_path / "q.onnx"
    meta = export_onnx(models["pvnet"], path, int8=True, calibrate=data, calibration_images=4)
    assert meta["int8"] is True
    fp32 = tmp_path / "f.onnx"
    export_onnx(models["pvnet"], fp32)
    assert path.stat().st_size < 0.5 * fp32.stat().st_size  # int8 weights
    q = Predictor(path, runtime="onnx", threads=1)
    assert q.label.endswith(":onnx-int8")
    x = torch.zeros(1, 3, 64, 64)
    out = q.model(x)
    assert out["vertex"].shape == (1, 18, 64, 64) and torch.isfinite(out["vertex"]).all()


def test_the_plain_example_runs_without_pvbench_or_torch(trained, tmp_path) -> None:
    root, data, models = trained
    path = tmp_path / "m.onnx"
    export_onnx(models["pvnet"], path)
    lab = BopDataset(data, "test").labels[0]
    K = lab.camera.K
    code = ("import runpy, sys; sys.modules['pvbench'] = None; sys.modules['torch'] = None; "
            f"sys.argv = ['onnx_pose.py'] + sys.argv[1:]; runpy.run_path({str(EXAMPLE)!r}, run_name='__main__')")
    p = subprocess.run([sys.executable, "-c", code, str(path), str(lab.rgb_path),
                        f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    pose = json.loads(p.stdout)
    R = np.array(pose["R"])
    assert pose["object"] == "duck" and np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isfinite(pose["t_m"]).all()
    assert np.array(pose["keypoints_px"]).shape == (9, 2)
    assert len(EXAMPLE.read_text().splitlines()) <= 45


def test_export_and_runtime_bad_input_is_a_clear_error(trained, tmp_path, monkeypatch) -> None:
    root, data, models = trained
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint")
    p = cli("export", "--checkpoint", str(bad), "--out", str(tmp_path / "x.onnx"))
    assert p.returncode == 2 and str(bad / "checkpoint.pt") in p.stderr and not (tmp_path / "x.onnx").exists()
    with pytest.raises(PvbenchError, match=r"\.onnx"):
        export_onnx(models["pvnet"], tmp_path / "x.pt")
    with pytest.raises(PvbenchError, match="--calibrate"):
        export_onnx(models["pvnet"], tmp_path / "x.onnx", int8=True)
    path = tmp_path / "fixed.onnx"
    export_onnx(models["pvnet"], path, fixed_size=(64, 64))
    with pytest.raises(PvbenchError, match="runtime onnx"):
        Predictor(path)  # an export given to torch
    with pytest.raises(PvbenchError, match="pvbench export"):
        Predictor(models["pvnet"], runtime="onnx")  # a checkpoint given to onnxruntime
    net = OnnxNetwork(path, threads=1)
    assert net(torch.zeros(1, 3, 64, 64))["seg"].shape == (1, 2, 64, 64)
    # the pool's threads sleep after a run (voting follows on the same cores); PVBENCH_ORT_SPIN=1 lets them spin
    spin = "session.intra_op.allow_spinning"
    assert net.session.get_session_options().get_session_config_entry(spin) == "0"
    monkeypatch.setenv("PVBENCH_ORT_SPIN", "1")
    with pytest.raises(RuntimeError, match="does not have configuration"):  # onnxruntime's default: spinning
        OnnxNetwork(path, threads=2).session.get_session_options().get_session_config_entry(spin)
    with pytest.raises(PvbenchError, match="exported for 64x64 inputs, got 96x128"):
        net(torch.zeros(1, 3, 96, 128))
    other = tmp_path / "other.onnx"  # an ONNX model that pvbench did not write
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    onnx.save(model, str(other))
    with pytest.raises(PvbenchError, match="without pvbench's metadata"):
        read_metadata(other)
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    p = cli("predict", "--runtime", "onnx", "--checkpoint", str(tmp_path / "junk.onnx"),
            str(next((data / "test").rglob("rgb/*.png"))))
    assert p.returncode == 2 and "not a readable ONNX model" in p.stderr


def test_unknown_variant_checkpoint_is_refused(trained, tmp_path) -> None:
    root, data, models = trained
    from pvbench.pvnet.checkpoint import read_checkpoint

    raw = read_checkpoint(models["pvnet"] / "checkpoint.pt", "cpu")
    raw["meta"]["variant"] = "no-such-net"
    (tmp_path / "u").mkdir()
    torch.save(raw, tmp_path / "u" / "checkpoint.pt")
    p = cli("export", "--checkpoint", str(tmp_path / "u"), "--out", str(tmp_path / "u.onnx"))
    assert p.returncode == 2 and "no-such-net" in p.stderr and not (tmp_path / "u.onnx").exists()


def test_bench_infer_times_every_runtime_and_scores_each(trained, tmp_path) -> None:
    root, data, models = trained
    protos = tmp_path / "protocols"
    for name in ("lm", "lmo"):
        (protos / name).mkdir(parents=True)
        (protos / name / "duck").symlink_to(data)
    out = tmp_path / "infer.json"
    p = _ok(cli("bench", "infer", "--model", str(models["cos-pvnet"]), "--protocols-dir", str(protos),
                "--threads", "1", "--count", "2", "--accuracy-count", "5", "--json", str(out)))
    result = json.loads(out.read_text())
    assert [r["runtime"] for r in result["rows"]] == ["torch-fp32", "torch-bf16", "onnx-fp32", "onnx-int8"]
    for r in result["rows"]:
        assert r["fps"] > 0 and r["pipeline"] == "two-stage" and r["network_640x480_ms"] > 0
        assert r["ms"]["total"] >= r["ms"]["network"] > 0 and r["ms"]["decode"] > 0 and r["tracking_fps"] > 0
    acc = result["accuracy"]
    assert set(acc) == {"torch-fp32", "torch-bf16", "onnx-fp32", "onnx-int8"}
    assert acc["onnx-fp32"]["lm"]["targets"] == acc["torch-fp32"]["lm"]["targets"] == 5  # the first 5 of 12
    assert acc["torch-fp32"]["lm"]["add_change"] == 0.0 and acc["torch-fp32"]["keypoint_diff_px_median"] == 0.0
    assert "| onnx-int8 | 1 |" in p.stdout and "lmo ADD(-S) %" in p.stdout
    from pvbench.benchmark.speed_infer import InferBenchOptions

    for bad, field in (({"count": 0}, "--count"), ({"accuracy_count": 0}, "--accuracy-count")):
        with pytest.raises(PvbenchError, match=f"{field} must be at least 1, got 0"):
            InferBenchOptions(model=models["cos-pvnet"], **bad).check()
    with pytest.raises(PvbenchError, match="--refine: unknown 'icp'; known: none, contour, joint, search"):
        InferBenchOptions(model=models["cos-pvnet"], refine="icp").check()


def test_bench_infer_times_and_scores_the_refined_pipeline(trained, tmp_path) -> None:
    root, data, models = trained
    protos = tmp_path / "protocols"
    (protos / "lm").mkdir(parents=True)
    (protos / "lm" / "duck").symlink_to(data)
    out = tmp_path / "infer.json"
    p = _ok(cli("bench", "infer", "--model", str(models["pvnet"]), "--protocols-dir", str(protos), "--protocols", "lm",
                "--runtimes", "torch-fp32,onnx-fp32", "--threads", "1", "--count", "2", "--accuracy-count", "3",
                "--refine", "joint", "--json", str(out)))
    result = json.loads(out.read_text())
    assert result["refine"] == "joint"
    for r in result["rows"]:
        ms = r["ms"]
        assert ms["refine"] > 0 and ms["total"] >= ms["network"] + ms["refine"]
    assert "| refine |" in p.stdout and "poses refined by `joint`" in p.stdout
    assert result["accuracy"]["onnx-fp32"]["lm"]["targets"] == result["accuracy"]["torch-fp32"]["lm"]["targets"] == 3
