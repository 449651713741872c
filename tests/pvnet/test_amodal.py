"""The amodal mask (``--amodal``): the network's extra output, its labels, its loss, training, and the rotation
search scoring against it."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pvbench.dataset.reader import BopDataset
from pvbench.dataset.synthetic import make_dataset
from pvbench.errors import PvbenchError
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.pvnet.checkpoint import CHECKPOINT_FILE, LOG_FILE, MODEL_JSON, load_model
from pvbench.pvnet.augment import AugmentConfig
from pvbench.pvnet.crops import CropSpec
from pvbench.pvnet.data import InputSpec, PoseDataset, resize_bit_masks
from pvbench.pvnet.joint import JointConfig, fit_pose, surface_points
from pvbench.pvnet.losses import LossWeights, total_loss
import pvbench.pvnet.predict as predict_module
from pvbench.pvnet.predict import Predictor
from pvbench.pvnet.registry import create_model
from pvbench.pvnet.search import SearchConfig, search_pose
from pvbench.pvnet.train import TrainOptions, train

from test_contour import K, _scene
from test_joint import _angle, _project

DUCK = 9


@pytest.fixture(scope="module")
def data(tmp_path_factory, models) -> Path:
    root = tmp_path_factory.mktemp("amodal_duck")
    make_dataset(root, models, [DUCK], n_images=12, seed=5)  # each target has a 30x40 block hidden
    return root


def test_the_network_adds_one_amodal_channel_per_object_before_the_vectors() -> None:
    torch.manual_seed(0)
    plain = create_model("pvnet-vc", width=0.25, num_keypoints=9).eval()
    net = create_model("pvnet-vc", width=0.25, num_keypoints=9, num_classes=2, amodal=True).eval()
    assert net.split_names == ["seg", "amodal", "vertex", "conf"] and net.split_sizes == [3, 2, 36, 18]
    out = net(torch.zeros(1, 3, 32, 48))
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "seg": (1, 3, 32, 48), "amodal": (1, 2, 32, 48), "vertex": (1, 36, 32, 48), "conf": (1, 18, 32, 48)}
    assert plain.split_names == ["seg", "vertex", "conf"] and "amodal" not in plain(torch.zeros(1, 3, 32, 48))
    # the head still reads at least as many channels as it writes
    assert net.head.in_channels >= max(32, sum(net.split_sizes))
    with pytest.raises(PvbenchError, match="'amodal' must be true or false"):
        create_model("pvnet", width=0.25, amodal="yes")


def test_the_dataset_s_amodal_label_is_the_whole_silhouette_warped_as_the_image(data: Path, models) -> None:
    source = BopDataset(data, "train")
    crop = CropSpec(64, 0.6)
    ds = PoseDataset(source, [DUCK], InputSpec(0.5), None, None, seed=1, object_crop=crop, amodal=True)
    flat = PoseDataset(source, [DUCK], InputSpec(0.5), None, None, seed=1, object_crop=crop)
    hidden = 0
    for i in range(len(ds)):
        s, p = ds[i], flat[i]
        assert set(s) == set(p) | {"amodal"} and s["amodal"].shape == (1, 64, 64) and s["amodal"].dtype == torch.bool
        assert torch.equal(s["mask"], p["mask"]) and torch.equal(s["image"], p["image"])  # nothing else changes
        a, v = s["amodal"][0], s["mask"]
        assert bool((a | ~v).all())  # every visible pixel is in the amodal mask
        hidden += int((a & ~v).sum())
    assert hidden > 100  # the hidden blocks are in it
    # the whole image at the input scale, augmented: the same warp as the visible mask's
    assert AugmentConfig().enabled
    aug = PoseDataset(source, [DUCK], InputSpec(0.5), (64, 64), AugmentConfig(), seed=2, amodal=True)
    for i in range(4):
        s = aug[i]
        assert s["amodal"].shape == (1, 64, 64) and bool((s["amodal"][0] | ~s["mask"]).all())
    # several objects' masks overlap: kept as bits, each resized on its own
    bits = np.zeros((40, 40), np.uint8)
    bits[:20, :30] |= 1
    bits[10:, 10:] |= 2
    small = resize_bit_masks(bits, (20, 20), 2)
    assert small[2, 2] == 1 and small[15, 15] == 2 and small[7, 7] == 3 and small[15, 2] == 0
    with pytest.raises(PvbenchError, match="at most 8 objects"):
        PoseDataset(source, list(range(1, 10)), InputSpec(0.5), amodal=True)


def test_the_loss_learns_the_amodal_mask_and_checks_its_label() -> None:
    torch.manual_seed(0)
    b, h, w = 2, 16, 16
    mask = torch.zeros(b, h, w, dtype=torch.bool)
    mask[:, 4:10, 4:10] = True
    amodal = mask.clone()
    amodal[:, 4:12, 4:12] = True
    batch = {"mask": mask, "vertex": torch.zeros(b, 18, h, w), "keypoints_2d": torch.zeros(b, 9, 2), "amodal": amodal[:, None]}
    out = {"seg": torch.zeros(b, 2, h, w), "vertex": torch.zeros(b, 18, h, w), "amodal": torch.zeros(b, 1, h, w)}
    terms = total_loss("pvnet", out, batch)
    assert abs(float(terms["amodal"]) - float(np.log(2))) < 1e-6  # logits 0: log 2 per pixel
    w = LossWeights()  # the amodal term weighs as the visible mask's
    assert torch.isclose(terms["total"], w.l_vec * terms["vec"] + w.l_sem * (terms["sem"] + terms["amodal"]))
    good = {**out, "amodal": torch.where(amodal[:, None], 8.0, -8.0)}
    assert float(total_loss("pvnet", good, batch)["amodal"]) < 1e-3
    with pytest.raises(PvbenchError, match="lacks 'amodal'"):
        total_loss("pvnet", out, {k: v for k, v in batch.items() if k != "amodal"})
    with pytest.raises(PvbenchError, match="batch 'amodal'"):
        total_loss("pvnet", out, {**batch, "amodal": amodal})


def _opts(data: Path, out: Path, variant: str = "pvnet", **kw) -> TrainOptions:
    overrides = {"steps": 3, "batch_size": 4, "crop": (32, 32), **kw.pop("overrides", {})}
    return TrainOptions(variant=variant, objects=("duck",), data=data, profile="tiny", out=out,
                        overrides=overrides, progress=False, **kw)


def test_training_with_amodal_records_it_and_the_last_layer_carries_it_over(data: Path, tmp_path: Path,
                                                                            monkeypatch) -> None:
    out = tmp_path / "pvnet"
    train(_opts(data, out, overrides={"amodal": True}))
    log = [json.loads(line) for line in (out / LOG_FILE).read_text().splitlines()]
    assert all("amodal" in r and np.isfinite(r["amodal"]) for r in log)
    meta = json.loads((out / MODEL_JSON).read_text())
    assert meta["model_config"]["amodal"] is True
    model, _ = load_model(out / CHECKPOINT_FILE)
    assert "amodal" in model(torch.zeros(1, 3, 32, 32))
    vc = tmp_path / "vc"
    train(_opts(data, vc, variant="pvnet-vc", strategy="vc-head", init_from=out / CHECKPOINT_FILE,
                overrides={"amodal": True}))
    head = torch.load(out / CHECKPOINT_FILE, weights_only=True)["model"]["head.weight"]
    vc_model, _ = load_model(vc / CHECKPOINT_FILE)
    assert vc_model.split_names == ["seg", "amodal", "vertex", "conf"]
    assert vc_model.head.weight.shape[0] == head.shape[0] + 9
    with pytest.raises(PvbenchError, match="predicts amodal masks by rows of its head and this one does not"):
        train(_opts(data, tmp_path / "vc-plain", variant="pvnet-vc", strategy="vc-head", init_from=out / CHECKPOINT_FILE))
    # the predictor fits and scores the amodal mask by default, the visible one on request
    crops = tmp_path / "crops"
    train(_opts(data, crops, overrides={"amodal": True, "object_crop": 32, "crop": (32, 32)}))
    ds = BopDataset(data, "train")
    lab = ds.labels[0]
    rgb = ds.load(lab, depth=False).rgb
    # a 3-step network finds no pose: give PnP's the true one, so the refinement runs, and record what the
    # search is handed as the amodal mask
    vote_and_solve, handed = predict_module.Predictor._vote_and_solve, []

    def with_a_pose(self, *args, **kwargs):
        mask, votes, kps, cov, pose, times = vote_and_solve(self, *args, **kwargs)
        T = lab.targets[0].T_m2c
        return mask, votes, kps, cov, dataclasses.replace(pose, R=T[:3, :3], t=T[:3, 3]), times

    def search(*args, **kwargs):
        handed.append(args[15])
        return search_pose(*args, **kwargs)

    monkeypatch.setattr(predict_module.Predictor, "_vote_and_solve", with_a_pose)
    monkeypatch.setattr(predict_module, "search_pose", search)
    for mask, key in (("auto", "amodal"), ("amodal", "amodal"), ("visible", None)):
        predictor = Predictor(crops, device="cpu", refine="search", choice_mask=mask)
        assert predictor.choice_amodal == (key is not None)
        pred = predictor.predict(rgb, lab.camera)[0]
        assert pred.refinement["kind"] == "search" and pred.refinement.get("choice_mask") == key
        assert (handed[-1] is not None) == (key is not None)  # the network's amodal logit, or none
        if key:
            assert tuple(handed[-1].shape) == (32, 32) and handed[-1].dtype == torch.float32
        # the rows say which network and which mask: the amodal network's search choosing by its visible mask apart
        assert predictor.label_for("plain", "none") == "pvnet+amodal"
        assert predictor.label_for("plain", "joint") == "pvnet+amodal:joint"
        assert predictor.label == ("pvnet+amodal:search" if key else "pvnet+amodal:search:visible-choice")
    with pytest.raises(PvbenchError, match="unknown choice_mask 'outline'"):
        Predictor(crops, device="cpu", choice_mask="outline")
    # a run without it is the run it always was: no amodal term, no model-config key
    plain = tmp_path / "plain"
    train(_opts(data, plain))
    assert "amodal" not in json.loads((plain / LOG_FILE).read_text().splitlines()[0])
    assert "amodal" not in json.loads((plain / MODEL_JSON).read_text())["model_config"]
    with pytest.raises(PvbenchError, match="choice_mask 'amodal' needs a network that predicts amodal masks"):
        Predictor(plain, device="cpu", choice_mask="amodal")


def _occluded(duck, t_true):
    """The synthetic crop with the duck's right half hidden: (R, view map, visible logit, amodal logit)."""
    R, m, logit = _scene(duck, t_true)
    visible = logit.copy()
    cols = np.nonzero((logit > 0).any(0))[0]
    visible[:, (cols.min() + cols.max()) // 2:] = -1.0
    return R, m, visible, logit


def test_the_search_chooses_by_the_amodal_mask_and_fits_the_visible_outline(duck, duck_keypoints) -> None:
    """Half the duck hidden, the joint fit held 60 degrees off: with the amodal mask the same hypotheses are
    screened and fitted (on the visible mask and its outline, as without it), and only the choice scores
    against the amodal mask."""
    t_true = np.array([0.01, 0.0, 0.8])
    R, m, visible, amodal = _occluded(duck, t_true)
    V, F, _ = duck
    surface = surface_points(V, F, 8000)
    uv = _project(R, t_true, duck_keypoints)
    cov = np.tile(np.eye(2) * 4.0, (len(duck_keypoints), 1, 1))
    R_off = axis_angle_to_matrix(np.array([1.0, 0.3, 0.0]), np.radians(60.0)) @ R
    stuck = fit_pose(R_off, t_true, K, m, visible, V, F, duck_keypoints, uv, cov,
                     config=JointConfig(max_rotation_deg=1.0), surface=surface)
    plain = search_pose(stuck, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, surface=surface)
    chose = search_pose(stuck, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, surface=surface,
                        amodal=torch.from_numpy(amodal))
    assert chose.accepted and _angle(chose.R, R) < 8 and np.linalg.norm(chose.t - t_true) < 0.02
    assert [c["hypothesis"] for c in chose.candidates] == [c["hypothesis"] for c in plain.candidates]
    for a, b in zip(chose.candidates, plain.candidates):  # the same fitted poses and visible-mask terms
        assert a["R"] == b["R"] and a["t"] == b["t"] and (a["miss"], a["extra"]) == (b["miss"], b["extra"])
        assert 0 <= a["amodal_miss"] <= 1 and 0 <= a["amodal_extra"] <= 1 and "amodal_miss" not in b
        assert abs(a["score"] - (a["amodal_miss"] + a["amodal_extra"] + 0.01 * np.log1p(a["keypoints"]))) < 1e-12
    assert chose.score == min(c["score"] for c in chose.candidates)
    # the silhouette beyond the visible half: excused against the visible mask, not against the amodal one
    assert all(c["amodal_extra"] < c["extra"] for c in chose.candidates)
    # the visible mask given as the amodal one: the same terms, the same choice
    same = search_pose(stuck, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, surface=surface, amodal=visible)
    assert all(c["amodal_miss"] == c["miss"] and c["amodal_extra"] == c["extra"] for c in same.candidates)
    assert np.array_equal(same.R, plain.R) and np.array_equal(same.t, plain.t)
    # an empty amodal mask (the network sees no object) leaves the choice to the visible mask
    empty = search_pose(stuck, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, surface=surface,
                        amodal=np.full_like(amodal, -1.0))
    assert np.array_equal(empty.R, plain.R) and [c["score"] for c in empty.candidates] == [c["score"] for c in plain.candidates]
    assert not any("amodal_miss" in c for c in empty.candidates)
    with pytest.raises(PvbenchError, match=r"amodal logit of shape \(4, 4\)"):
        search_pose(stuck, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, amodal=np.zeros((4, 4)))


def test_the_amodal_weight_is_the_search_s_own(duck, duck_keypoints) -> None:
    t_true = np.array([0.0, 0.0, 0.8])
    R, m, visible, amodal = _occluded(duck, t_true)
    V, F, _ = duck
    uv = _project(R, t_true, duck_keypoints)
    cov = np.tile(np.eye(2), (len(duck_keypoints), 1, 1))
    joint = fit_pose(R, t_true, K, m, visible, V, F, duck_keypoints, uv, cov)
    base = search_pose(joint, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, amodal=amodal)
    heavy = search_pose(joint, 1.0, K, m, visible, V, F, duck_keypoints, uv, cov, amodal=amodal,
                        config=SearchConfig(amodal_extra_weight=3.0, extra_weight=0.0))
    first, again = base.candidates[0], heavy.candidates[0]  # the joint fit's pose: the same parts, scored otherwise
    assert again["amodal_miss"] == first["amodal_miss"]
    assert abs(again["score"] - (first["score"] + 2.0 * first["amodal_extra"])) < 1e-12
    with pytest.raises(PvbenchError, match="amodal_extra_weight=-1"):
        SearchConfig(amodal_extra_weight=-1.0)


def test_a_plain_network_starts_an_amodal_one_whose_amodal_mask_starts_as_the_visible_one(
        data: Path, tmp_path: Path) -> None:
    from pvbench.pvnet.strategies import init_from

    plain_dir = tmp_path / "plain"
    train(_opts(data, plain_dir, variant="pvnet-vc"))
    plain, _ = load_model(plain_dir / CHECKPOINT_FILE)
    amodal = create_model("pvnet-vc", **{**dataclasses.asdict(plain.config), "amodal": True})
    init_from(amodal, plain_dir / CHECKPOINT_FILE, objects=("duck",), num_keypoints=plain.num_keypoints)
    plain.eval(), amodal.eval()
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = plain(x), amodal(x)
    for name in ("seg", "vertex", "conf"):  # every plain row in its place
        assert torch.equal(a[name], b[name]), name
    visible = torch.softmax(a["seg"], dim=1)[:, 1:]
    assert torch.allclose(torch.sigmoid(b["amodal"]), visible, atol=1e-5)
    # and training it so: the last layer, with the amodal loss
    out = tmp_path / "amodal-head"
    train(_opts(data, out, strategy="vc-head", init_from=plain_dir / CHECKPOINT_FILE, variant="pvnet-vc",
                overrides={"amodal": True}))
    assert load_model(out / CHECKPOINT_FILE)[0].split_names == ["seg", "amodal", "vertex", "conf"]


def test_the_amodal_branch_is_trained_by_the_amodal_loss_alone() -> None:
    torch.manual_seed(3)
    plain = create_model("pvnet", width=0.25, num_keypoints=9)
    torch.manual_seed(3)
    net = create_model("pvnet", width=0.25, num_keypoints=9, amodal=True, amodal_branch=True)
    # the head keeps the plain layout; the branch's output comes second, as the head's amodal rows would
    assert net.split_names == ["seg", "vertex"] and net.output_names == ("seg", "amodal", "vertex")
    # every layer but the branch starts as the plain network's (the branch draws from a generator of its own)
    own = net.state_dict()
    assert all(torch.equal(v, own[k]) for k, v in plain.state_dict().items())
    assert any(k.startswith("amodal_branch.") for k in own)
    out = net(torch.rand(2, 3, 32, 48))
    assert list(out) == ["seg", "amodal", "vertex"] and tuple(out["amodal"].shape) == (2, 1, 32, 48)
    # its loss reaches the branch only; the pose losses never reach it
    out["amodal"].sum().backward()
    for name, p in net.named_parameters():
        has = p.grad is not None and bool(p.grad.abs().sum() > 0)
        assert has == name.startswith("amodal_branch."), name
    net.zero_grad(set_to_none=True)
    out = net(torch.rand(2, 3, 32, 48))
    (out["seg"].sum() + out["vertex"].sum()).backward()
    assert all(p.grad is None for n, p in net.named_parameters() if n.startswith("amodal_branch."))
    with pytest.raises(PvbenchError, match="'amodal_branch' predicts the amodal mask: it needs 'amodal'"):
        create_model("pvnet", width=0.25, amodal_branch=True)


def test_a_branch_trained_on_a_finished_network_changes_nothing_else(data: Path, tmp_path: Path) -> None:
    plain_dir = tmp_path / "plain"
    train(_opts(data, plain_dir))
    before = torch.load(plain_dir / CHECKPOINT_FILE, weights_only=True)["model"]
    out = tmp_path / "branch"
    train(_opts(data, out, strategy="amodal-branch", init_from=plain_dir / CHECKPOINT_FILE,
                overrides={"amodal": True, "amodal_branch": True}))
    model, _ = load_model(out / CHECKPOINT_FILE)
    after = model.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())  # weights and BN statistics alike
    start = create_model("pvnet", **{**dataclasses.asdict(model.config)}).state_dict()
    assert any(not torch.equal(start[k], after[k]) for k in after if k.startswith("amodal_branch."))
    meta = json.loads((out / MODEL_JSON).read_text())
    assert meta["model_config"]["amodal_branch"] is True
    log = [json.loads(line) for line in (out / LOG_FILE).read_text().splitlines()]
    assert all(np.isfinite(r["amodal"]) for r in log)
    # a pvnet-vc from it keeps the branch, and the strategy needs a branch and a checkpoint
    vc = tmp_path / "vc"
    train(_opts(data, vc, variant="pvnet-vc", strategy="vc-head", init_from=out / CHECKPOINT_FILE,
                overrides={"amodal": True, "amodal_branch": True}))
    vc_state = load_model(vc / CHECKPOINT_FILE)[0].state_dict()
    assert all(torch.equal(vc_state[k], after[k]) for k in after if k.startswith("amodal_branch."))
    # ONNX carries the branch's output too, in the network's order
    if importlib.util.find_spec("onnxruntime") is not None:
        from pvbench.pvnet.export import export_onnx

        meta = export_onnx(out, tmp_path / "branch.onnx")
        assert list(meta["outputs"]) == ["seg", "amodal", "vertex"]
        onnx = Predictor(tmp_path / "branch.onnx", runtime="onnx", threads=1).model
        x = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(1))
        with torch.no_grad():
            a = model.eval()(x)
        b = onnx(x)
        assert all((a[n] - b[n]).abs().max().item() < 1e-4 for n in a)
    with pytest.raises(PvbenchError, match="strategy 'amodal-branch' trains the amodal branch alone"):
        train(_opts(data, tmp_path / "x", strategy="amodal-branch", init_from=plain_dir / CHECKPOINT_FILE))
    with pytest.raises(PvbenchError, match="strategy 'amodal-branch' trains the amodal branch alone"):
        train(_opts(data, tmp_path / "y", strategy="amodal-branch", overrides={"amodal": True, "amodal_branch": True}))
