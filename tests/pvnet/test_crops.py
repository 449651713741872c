"""Object-centric crops: the map, the training samples it gives, the two-stage predictor, the pretrained encoder."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from pvbench.dataset.reader import BopDataset
from pvbench.dataset.synthetic import make_dataset
from pvbench.errors import PvbenchError
from pvbench.pvnet.crops import (
    CropSpec,
    apply_affine,
    crop_affine,
    first_pass_scale,
    invert_affine,
    projected_diameter,
    warp_image,
    warp_labels,
)
from pvbench.pvnet.data import AugmentConfig, InputSpec, PoseDataset
from pvbench.pvnet.predict import FIRST_PASS_MASKS, Predictor, _crop_placement, mask_regions
from pvbench.pvnet.profiles import get_profile
from pvbench.pvnet.pretrain import (
    PretextData,
    PretextNet,
    PretrainConfig,
    encoder_record,
    load_encoder,
    partial_path,
    pretrain,
)
from pvbench.pvnet.registry import create_model
from pvbench.pvnet.train import TrainOptions, train

DUCK, CAT = 9, 6


@pytest.fixture(scope="module")
def duck_root(tmp_path_factory, models):
    root = tmp_path_factory.mktemp("crop_data")
    make_dataset(root, models, [DUCK, CAT], n_images=6, seed=11)
    return root


# --- the map ---------------------------------------------------------------------------------


def test_crop_affine_puts_the_object_at_the_crop_scale() -> None:
    spec = CropSpec(size=96, object_fraction=0.5)
    centre, extent = np.array([300.0, 200.0]), 120.0
    m, s = crop_affine(centre, extent, spec)
    assert s == pytest.approx(0.5 * 96 / 120)
    # the centre lands on the crop's centre; a diameter's length becomes 0.5 of the side
    c, e = apply_affine(np.array([centre, centre + [extent, 0.0]]), m)
    assert c.tolist() == pytest.approx([47.5, 47.5])
    assert np.linalg.norm(e - c) == pytest.approx(48.0)
    # jitter: scale, rotation about the centre, shift in crop pixels
    m2, s2 = crop_affine(centre, extent, spec, scale_mult=1.25, angle_deg=90.0, shift=(3.0, -2.0))
    c2, e2 = apply_affine(np.array([centre, centre + [extent, 0.0]]), m2)
    assert c2.tolist() == pytest.approx([50.5, 45.5])
    assert (e2 - c2).tolist() == pytest.approx([0.0, 60.0], abs=1e-9)
    back = apply_affine(apply_affine(np.array([[10.0, 20.0], [400.0, 300.0]]), m2), invert_affine(m2))
    assert np.allclose(back, [[10.0, 20.0], [400.0, 300.0]])


@pytest.mark.parametrize("bad", [dict(size=90), dict(size=8), dict(object_fraction=0.0), dict(object_fraction=3.0)])
def test_crop_spec_rejects_bad_values(bad) -> None:
    with pytest.raises(PvbenchError, match="crop"):
        CropSpec(**bad)


def test_crop_affine_rejects_a_bad_extent() -> None:
    with pytest.raises(PvbenchError, match="extent"):
        crop_affine(np.zeros(2), float("nan"), CropSpec())


def test_projected_diameter_and_first_pass_scale() -> None:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    assert projected_diameter(K, 0.1, 0.5) == pytest.approx(100.0)
    spec = CropSpec(size=96, object_fraction=0.5)
    assert first_pass_scale(spec, np.array([80.0, 96.0, 120.0])) == pytest.approx(0.5)
    assert first_pass_scale(spec, np.array([])) == 0.5


def test_warp_image_keeps_a_flat_image_flat_and_a_point_in_place() -> None:
    img = np.full((480, 640, 3), 100, np.uint8)
    img[240, 320] = 255  # one bright pixel at (x 320, y 240)
    spec = CropSpec(size=32, object_fraction=1.0)
    for extent in (16.0, 64.0):  # magnify, and shrink through the area pre-filter (s = 0.5)
        m, s = crop_affine(np.array([320.0, 240.0]), extent, spec)
        out = warp_image(img, m, s, 32, (0.0, 0.0, 0.0))
        assert out.shape == (32, 32, 3) and out.dtype == np.float32
        assert np.abs(out[:4, :4] - 100).max() < 1e-3  # far from the bright pixel: flat
        peak = np.unravel_index(np.argmax(out[..., 0]), (32, 32))
        assert abs(peak[0] - 15.5) <= 1 and abs(peak[1] - 15.5) <= 1
    labels = np.zeros((480, 640), np.uint8)
    labels[230:251, 310:331] = 1
    m, _ = crop_affine(np.array([320.0, 240.0]), 42.0, spec)
    lab = warp_labels(labels, m, 32)
    assert set(np.unique(lab)) == {0, 1} and lab[16, 16] == 1 and lab[0, 0] == 0


# --- training samples ------------------------------------------------------------------------


def test_pose_dataset_object_crops_fix_the_object_scale(duck_root) -> None:
    source = BopDataset(duck_root, "train")
    spec = CropSpec(size=64, object_fraction=0.5)
    plain = PoseDataset(source, [DUCK], InputSpec(0.5), None, AugmentConfig(enabled=False), object_crop=spec)
    assert plain.crop_hw == (64, 64)
    for i in range(len(plain)):
        item = plain[i]
        assert item["image"].shape == (3, 64, 64) and item["mask"].any()
        kp = item["keypoints_2d"].numpy()
        # no jitter: the centre keypoint is the crop's centre ...
        assert kp[0].tolist() == pytest.approx([31.5, 31.5], abs=1e-4)
        # ... and image distances scale by fraction * side / projected diameter
        lab = source.labels[plain.items[i].label_index]
        g = plain.items[i].gt_ids[0]
        full = source.keypoints_2d(lab, g, 8)
        t = lab.targets[g]
        s = 0.5 * 64 / projected_diameter(lab.camera.K, source.models.info(DUCK).diameter, t.T_m2c[2, 3])
        assert np.linalg.norm(kp[1] - kp[0]) == pytest.approx(s * np.linalg.norm(full[1] - full[0]), rel=1e-6)
    jittered = PoseDataset(source, [DUCK], InputSpec(0.5), None, AugmentConfig(), object_crop=spec, seed=4)
    a, b = jittered[0], jittered[0]
    assert torch.equal(a["image"], b["image"])  # seeded per sample
    assert not np.allclose(a["keypoints_2d"][0].numpy(), [31.5, 31.5])
    assert len(plain.projected_diameters()) == len(plain)


def test_pose_dataset_object_crop_must_match_the_training_crop(duck_root) -> None:
    with pytest.raises(PvbenchError, match="object-centric crops are 64x64"):
        PoseDataset(BopDataset(duck_root, "train"), [DUCK], InputSpec(0.5), (96, 96), object_crop=CropSpec(64))


def test_profile_checks_object_crop_settings() -> None:
    cpu = get_profile("tiny")
    with pytest.raises(PvbenchError, match="crop must match"):
        cpu.with_overrides(object_crop=64, crop=(96, 96))
    with pytest.raises(PvbenchError, match="crop object_fraction"):
        cpu.with_overrides(object_crop=64, crop=(64, 64), object_fraction=5.0)
    ok = cpu.with_overrides(object_crop=64, crop=(64, 64))
    assert ok.object_crop == 64


def test_crop_jitter_option_sets_the_object_crops_scale_jitter(duck_root, tmp_path, capsys) -> None:
    from pvbench.cli import main
    from pvbench.pvnet.checkpoint import load_checkpoint

    out = tmp_path / "m"
    argv = ["train", "--profile", "tiny", "--data", str(duck_root), "--steps", "1", "--object-crop", "64",
            "--crop-jitter", "0.85:1.2", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    augment = load_checkpoint(out / "checkpoint.pt").meta.train_config["profile"]["augment"]
    assert augment["crop_scale_range"] == [0.85, 1.2] and augment["rotation_deg"] == 30.0  # the rest kept
    capsys.readouterr()
    assert main([*argv[:-5], "--crop-jitter", "0.85:1.3", "--out", str(out), "--resume", "--no-progress"]) == 2
    assert "augment.crop_scale_range" in capsys.readouterr().err  # a resume with another jitter is refused
    for bad, why in (("1.2:0.8", "MIN <= MAX"), ("0:1", "must be positive"), ("fast", "MIN:MAX")):
        assert main([*argv[:-4], bad, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert f"--crop-jitter '{bad}'" in err and why in err
    assert not (tmp_path / "x").exists()
    assert main(["train", "--profile", "cpu", "--data", str(duck_root), "--steps", "1", "--object-crop", "0",
                 "--crop-jitter", "0.8:1.2", "--out", str(tmp_path / "z"), "--no-progress"]) == 2
    assert "has none (give --object-crop SIDE)" in capsys.readouterr().err  # the cpu profile's crops turned off
    assert main(["train", "--profile", "tiny", "--data", str(duck_root), "--steps", "1", "--crop-jitter", "0.8:1.2",
                 "--out", str(tmp_path / "y"), "--no-progress"]) == 2
    assert "has none (give --object-crop SIDE)" in capsys.readouterr().err


def test_background_crops_are_negatives_placed_off_the_object(duck_root, tmp_path, capsys) -> None:
    """A share of the object-centric crops centred anywhere in the image, at the object's scale; 0 changes nothing."""
    from pvbench.cli import main
    from pvbench.pvnet.checkpoint import load_checkpoint

    source, spec = BopDataset(duck_root, "train"), CropSpec(size=64, object_fraction=0.5)
    base = AugmentConfig(crop_shift=0.0, rotation_deg=0.0, crop_scale_range=(1.0, 1.0))
    on = PoseDataset(source, [DUCK], InputSpec(0.5), None, dataclasses.replace(base, background_crops=1.0),
                     object_crop=spec, seed=4)
    off = PoseDataset(source, [DUCK], InputSpec(0.5), None, base, object_crop=spec, seed=4)
    zero = PoseDataset(source, [DUCK], InputSpec(0.5), None, dataclasses.replace(base, background_crops=0.0),
                       object_crop=spec, seed=4)
    centres, empty = [], 0
    for i in range(len(on)):
        a, b = on[i], off[i]
        assert b["keypoints_2d"][0].tolist() == pytest.approx([31.5, 31.5], abs=1e-4)  # on the object
        assert torch.equal(zero[i]["image"], b["image"])  # 0: the same draws, the same crops
        kp = a["keypoints_2d"].numpy()
        # the same scale as the object's crop: the keypoints keep their distances, and the labels follow them
        assert np.linalg.norm(kp[1] - kp[0]) == pytest.approx(np.linalg.norm(b["keypoints_2d"][1] - b["keypoints_2d"][0]), rel=1e-5)
        centres.append(kp[0])
        empty += int(not a["mask"].any())
        if a["mask"].any():  # what is labelled as the object is where its keypoints say it is
            ys, xs = np.nonzero(a["mask"].numpy())
            assert np.hypot(xs.mean() - kp[0, 0], ys.mean() - kp[0, 1]) < 0.5 * 64
    shifts = np.linalg.norm(np.array(centres) - 31.5, axis=1)
    assert np.median(shifts) > 16 and empty >= 1  # mostly off the object, some without it at all
    with pytest.raises(PvbenchError, match="'background_crops' must be in \\[0, 1\\], got 1.5"):
        AugmentConfig(background_crops=1.5)
    out = tmp_path / "m"
    argv = ["train", "--profile", "tiny", "--data", str(duck_root), "--steps", "1", "--object-crop", "64",
            "--background-crops", "0.25", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    assert load_checkpoint(out / "checkpoint.pt").meta.train_config["profile"]["augment"]["background_crops"] == 0.25
    assert main(["train", "--profile", "tiny", "--data", str(duck_root), "--steps", "1", "--background-crops", "0.2",
                 "--out", str(tmp_path / "y"), "--no-progress"]) == 2
    assert "has none (give --object-crop SIDE)" in capsys.readouterr().err


def test_a_model_from_before_background_crops_and_colour_jitter_resumes(duck_root, tmp_path) -> None:
    """A checkpoint whose augmentation lacks the fields reads them as their defaults (off): no difference for a
    resume; a run that turns one on differs."""
    from pvbench.pvnet.train import added_setting_defaults, config_differences

    added = ("background_crops", "colour_prob", "colour_gain", "colour_offset", "saturation")
    new = {"profile": {"augment": {**AugmentConfig().to_dict()}}}
    old = {"profile": {"augment": {k: v for k, v in AugmentConfig().to_dict().items() if k not in added}}}
    assert config_differences(old, new, added_setting_defaults()) == []
    new["profile"]["augment"]["background_crops"] = 0.2
    assert config_differences(old, new, added_setting_defaults()) == ["profile.augment.background_crops: (unset) -> 0.2"]
    new["profile"]["augment"]["background_crops"] = 0.0
    new["profile"]["augment"]["colour_prob"] = 0.8
    assert config_differences(old, new, added_setting_defaults()) == ["profile.augment.colour_prob: (unset) -> 0.8"]


def test_the_colour_jitter_is_a_training_option_of_any_profile(duck_root, tmp_path, capsys) -> None:
    """``--colour-aug P`` needs no object-centric crops; it is recorded, and a bad share is refused by name before
    anything is written."""
    from pvbench.cli import main
    from pvbench.pvnet.checkpoint import load_checkpoint

    out = tmp_path / "m"
    assert main(["train", "--profile", "tiny", "--data", str(duck_root), "--steps", "1", "--colour-aug", "0.8",
                 "--out", str(out), "--no-progress"]) == 0
    augment = load_checkpoint(out / "checkpoint.pt").meta.train_config["profile"]["augment"]
    assert augment["colour_prob"] == 0.8 and augment["colour_gain"] == [0.6, 1.4]
    bad = tmp_path / "bad"
    assert main(["train", "--profile", "tiny", "--data", str(duck_root), "--steps", "1", "--colour-aug", "1.5",
                 "--out", str(bad), "--no-progress"]) == 2
    assert "augmentation 'colour_prob' must be in [0, 1], got 1.5" in capsys.readouterr().err
    assert not (bad / "checkpoint.pt").exists()


# --- the first pass places the crop ------------------------------------------------------------


class _Pose:
    def __init__(self, t):
        self.t = None if t is None else np.asarray(t, float)


def test_crop_placement_uses_the_centre_keypoint_and_the_first_pose_depth() -> None:
    from pvbench.geometry.camera import Camera

    cam = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)
    mask = np.zeros((240, 320), bool)
    mask[100:120, 150:170] = True  # at input scale 0.5
    kps = np.array([[330.0, 225.0], [0.0, 0.0]])
    centre, extent = _crop_placement(mask, np.array([True, True]), kps, _Pose([0, 0, 0.5]), cam, 0.1, np.array([2.0, 2.0]))
    assert centre.tolist() == [330.0, 225.0] and extent == pytest.approx(100.0)
    # no centre estimate and no pose: the mask's centroid and box, in image pixels
    centre, extent = _crop_placement(mask, np.array([False, True]), kps, _Pose(None), cam, 0.1, np.array([2.0, 2.0]))
    assert centre.tolist() == pytest.approx([(159.5 + 0.5) * 2 - 0.5, (109.5 + 0.5) * 2 - 0.5])
    assert extent == pytest.approx(1.1 * 40)
    assert _crop_placement(np.zeros((4, 4), bool), np.array([True]), kps, _Pose(None), cam, 0.1, np.ones(2)) is None


# --- end to end: a crop-trained model predicts in two stages --------------------------------------


@pytest.fixture(scope="module")
def crop_model(duck_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("crop_model")
    train(TrainOptions(variant="pvnet", objects=("duck",), profile="tiny", data=duck_root, out=out,
                       overrides={"steps": 3, "object_crop": 64, "crop": (64, 64)}, progress=False))
    return out


def test_two_stage_prediction(crop_model, duck_root) -> None:
    meta = json.loads((crop_model / "model.json").read_text())
    assert meta["pipeline"] == "two-stage" and meta["object_crop"] == {"size": 64, "object_fraction": 0.6}
    ds = BopDataset(duck_root, "train")
    sample = ds.load(0, depth=False)
    cam = ds.labels[0].camera
    two = Predictor(crop_model, device="cpu")
    full = Predictor(crop_model, device="cpu", pipeline="full")
    assert two.pipeline == "two-stage" and full.pipeline == "full"
    assert two.label == "pvnet" and full.label == "pvnet:full"
    for p in (two.predict(sample.rgb, cam)[0], full.predict(sample.rgb, cam)[0]):
        assert p.keypoints.shape == (9, 2) and p.covariances.shape == (9, 2, 2)
        assert set(p.timings_ms) >= {"prepare", "network", "voting", "pnp"}
    p2 = two.predict(sample.rgb, cam)[0]
    # the second pass's mask comes back at the image's size (or the first pass found nothing)
    assert p2.mask.shape == (480, 640) or "first pass" in p2.reason


def test_the_first_crop_is_recorded_and_scored_against_the_target(crop_model, duck_root, tmp_path) -> None:
    from pvbench.benchmark.evaluate import evaluate
    from pvbench.benchmark.results import read_results, write_results

    ds = BopDataset(duck_root, "train")
    lab, sample = ds.labels[0], ds.load(0, depth=False)
    gt = next(i for i, t in enumerate(lab.targets) if t.obj_id == DUCK)
    T = lab.targets[gt].T_m2c
    two = Predictor(crop_model, device="cpu")
    # a prior at the true pose places the first crop on the target's true centre, at its true size
    p = two.predict(sample.rgb, lab.camera, prior={DUCK: T})[0]
    assert 1 <= len(p.crops) <= two.second_passes  # one placement per crop pass, the first first
    centre, extent = p.crops[0]
    assert np.allclose(centre, ds.keypoints_2d(lab, gt, 8)[0], atol=1e-6)
    assert extent == pytest.approx(projected_diameter(lab.camera.K, ds.models.info(DUCK).diameter, T[2, 3]))
    assert p.as_dict()["crops"][0]["diameter_px"] == pytest.approx(extent)
    full = Predictor(crop_model, device="cpu", pipeline="full")
    assert full.predict(sample.rgb, lab.camera)[0].crops == ()
    rows = evaluate(ds, DUCK, "lm", [("pvnet", "two", two), ("pvnet", "full", full)], count=2, progress=False)
    write_results(tmp_path / "r.csv", pd.DataFrame(rows))
    df = read_results(tmp_path / "r.csv")
    assert df.loc[df["method"].isin(["oracle", "pvnet:full"]), ["first_crop_off", "first_crop_scale"]].isna().all().all()
    mine = df[df["method"] == "pvnet"]
    assert len(mine) == 2
    for r in mine.itertuples():  # the whole-image pass placed a crop, or found no object pixel
        lab_r = next(lb for lb in ds.labels if (lb.scene_id, lb.im_id) == (r.scene_id, r.im_id))
        q = two.predict(ds.load(ds.labels.index(lab_r), depth=False).rgb, lab_r.camera)[0]
        if q.crops:
            t = lab_r.targets[r.gt_id]
            true_extent = projected_diameter(lab_r.camera.K, ds.models.info(DUCK).diameter, t.T_m2c[2, 3])
            want = np.linalg.norm(q.crops[0][0] - ds.keypoints_2d(lab_r, r.gt_id, 8)[0]) / true_extent
            assert r.first_crop_off == pytest.approx(want, rel=1e-6) and r.first_crop_scale == pytest.approx(q.crops[0][1] / true_extent, rel=1e-6)
        else:
            assert np.isnan(r.first_crop_off) and "first pass" in r.reason


def test_first_pass_scale_sets_the_whole_image_input_only(crop_model, duck_root) -> None:
    ds = BopDataset(duck_root, "train")
    sample, cam = ds.load(0, depth=False), ds.labels[0].camera
    p = Predictor(crop_model, device="cpu", first_pass_scale=0.2)
    assert p.first_input.input_scale == 0.2 and p.label == "pvnet:first0.2"
    assert p.meta.input.input_scale != 0.2  # the crops keep the training scale
    seen = []
    real = p._network
    p._network = lambda x: (seen.append(tuple(x.shape[2:])), real(x))[1]
    p.predict(sample.rgb, cam)
    assert seen[0][0] <= 0.2 * 480 + 8 and seen[0][1] <= 0.2 * 640 + 8  # padded to a multiple of 8
    assert all(shape == (64, 64) for shape in seen[1:])
    with pytest.raises(PvbenchError, match="first_pass_scale must be"):
        Predictor(crop_model, device="cpu", first_pass_scale=5.0)
    with pytest.raises(PvbenchError, match="whole-image pass of a two-stage model"):
        Predictor(crop_model, device="cpu", pipeline="full", first_pass_scale=0.3)


def test_mask_regions_are_the_largest_first() -> None:
    mask = torch.zeros(40, 60, dtype=torch.bool)
    mask[2:6, 2:6] = True  # 16 pixels
    mask[10:20, 30:40] = True  # 100
    mask[30:35, 5:10] = True  # 25
    mask[35, 10] = True  # touches the 25-pixel region diagonally: 8-connected, so it joins it
    regions = mask_regions(mask, 2)
    assert [int(r.sum()) for r in regions] == [100, 26]
    assert all(not (r & ~mask).any() for r in regions)
    assert [int(r.sum()) for r in mask_regions(mask, 9)] == [100, 26, 16]
    one = torch.zeros(8, 8, dtype=torch.bool)
    assert mask_regions(one, 4)[0] is one  # an empty mask: itself
    one[1:3, 1:3] = True
    assert mask_regions(one, 4)[0] is one


def _fake_network(p: Predictor, bright_centre: tuple[float, float], blob_centre: tuple[float, float], k: int):
    """A network for ``p``. The whole-image pass sees a large region at ``blob_centre`` and a small one at
    ``bright_centre``, each voting for its own centre; a crop pass sees a disc at its centre, whose pixels vote
    for that centre when it is bright and in random directions otherwise."""
    gen = torch.Generator().manual_seed(0)

    def towards(xs: torch.Tensor, ys: torch.Tensor, cx: float, cy: float) -> torch.Tensor:
        d = torch.stack([cx - xs, cy - ys])
        return (d / d.norm(dim=0).clamp_min(1e-6)).repeat(k, 1, 1)[None]

    def run(x: torch.Tensor) -> dict[str, torch.Tensor]:
        h, w = x.shape[2:]
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        if (h, w) != (p.crop.size, p.crop.size):  # the whole image, at the first pass's scale
            s = p.first_input.input_scale
            big = (xs - blob_centre[0] * s) ** 2 + (ys - blob_centre[1] * s) ** 2 < (60 * s) ** 2
            small = (xs - bright_centre[0] * s).abs().le(20 * s) & (ys - bright_centre[1] * s).abs().le(20 * s)
            fg = big | small
            vertex = torch.where(big[None, None], towards(xs, ys, blob_centre[0] * s, blob_centre[1] * s),
                                 towards(xs, ys, bright_centre[0] * s, bright_centre[1] * s))
        else:
            c = (p.crop.size - 1) / 2
            fg = (xs - c) ** 2 + (ys - c) ** 2 < 15 ** 2
            bright = float(x[0, :, int(c), int(c)].mean()) > 1.0
            vertex = towards(xs, ys, c, c) if bright else torch.randn(1, 2 * k, h, w, generator=gen)
        seg = torch.stack([(~fg).float(), fg.float()])[None] * 10
        return {"seg": seg, "vertex": vertex}
    return run


def test_verified_first_pass_places_the_crop_on_the_region_that_votes(crop_model, duck_root) -> None:
    cam = BopDataset(duck_root, "train").labels[0].camera
    rgb = np.full((cam.height, cam.width, 3), 100, np.uint8)
    bright, blob = (500.0, 240.0), (150.0, 240.0)
    rgb[220:261, 480:521] = 255
    first_crops = {}
    for mode in FIRST_PASS_MASKS:
        p = Predictor(crop_model, device="cpu", first_pass_mask=mode)
        p._network = _fake_network(p, bright, blob, p.meta.num_keypoints)
        places = []
        real = p._crop_view
        def spy(rgb, c, place, shared, *rest, real=real, places=places):
            places.append(place[0])
            return real(rgb, c, place, shared, *rest)

        p._crop_view = spy
        pred = p.predict(rgb, cam)[0]
        first_crops[mode] = places
        assert p.label == ("pvnet" if mode == "all" else f"pvnet:first-{mode}")
        if mode == "verified":  # a crop per region, then the re-centred one
            assert len(places) == 3
            assert np.linalg.norm(pred.keypoints[0] - bright) < 3.0
    # the largest region, which also has the most votes in the whole image, is not the object
    assert np.linalg.norm(first_crops["largest"][0] - blob) < 3 and np.linalg.norm(first_crops["voted"][0] - blob) < 3
    assert len(first_crops["all"]) == len(first_crops["largest"]) == len(first_crops["voted"]) == 2
    with pytest.raises(PvbenchError, match="unknown first_pass_mask"):
        Predictor(crop_model, device="cpu", first_pass_mask="biggest")


@pytest.mark.parametrize("command", ["evaluate", "predict"])
def test_cli_first_pass_mask_choices_are_the_predictors(command: str) -> None:
    """The CLI writes its choices out (it does not import torch); they must stay the Predictor's."""
    from pvbench.cli import build_parser

    parser = build_parser([command])
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    option = next(a for a in sub._actions if "--first-pass-mask" in a.option_strings)
    assert tuple(option.choices) == FIRST_PASS_MASKS
    assert option.default == FIRST_PASS_MASKS[0] == "all"


def test_two_stage_needs_a_crop_model(tmp_path, duck_root) -> None:
    out = tmp_path / "m"
    train(TrainOptions(variant="pvnet", objects=("duck",), profile="tiny", data=duck_root, out=out,
                       overrides={"steps": 1}, progress=False))
    with pytest.raises(PvbenchError, match="object-centric crops"):
        Predictor(out, device="cpu", pipeline="two-stage")
    with pytest.raises(PvbenchError, match="unknown pipeline"):
        Predictor(out, device="cpu", pipeline="sideways")


# --- the pretrained encoder ---------------------------------------------------------------------


def test_pretrain_writes_an_encoder_every_variant_loads(duck_root, tmp_path) -> None:
    cfg = PretrainConfig(width=0.25, crop=CropSpec(32, 0.6), steps=3, batch_size=2, min_visible_pixels=20)
    data = PretextData(duck_root, "train", cfg)
    assert data.obj_ids == [CAT, DUCK]
    batch = data.batch(np.random.default_rng(0), 2)
    assert batch["image"].shape == (2, 3, 32, 32) and batch["coords"].shape == (2, 3, 32, 32)
    obj = batch["seg"] > 0
    assert obj.any() and batch["depth_valid"][obj].all()
    # object coordinates are points of the object (within half a diameter of its frame's origin, plus slack)
    assert batch["coords"].permute(0, 2, 3, 1)[obj].norm(dim=-1).max() < 1.0
    path = tmp_path / "enc.pt"
    summary = pretrain(data, path, cfg, log=lambda line: None)
    assert path.is_file() and summary["config"]["steps"] == 3
    net = PretextNet(0.25, 2)
    for variant in ("pvnet", "pvnet-vc", "cos-pvnet"):
        model = create_model(variant, width=0.25, num_keypoints=9)
        meta = load_encoder(model.encoder, path)
        assert meta["objects"] == [CAT, DUCK]
        state = torch.load(path, weights_only=True)["state_dict"]
        key = "layer1.0.conv1.weight"
        assert torch.equal(model.encoder.state_dict()[key], state[key].float())
    wrong = create_model("pvnet", width=0.5, num_keypoints=9)
    with pytest.raises(PvbenchError, match="does not fit"):
        load_encoder(wrong.encoder, path)
    del net


def test_pretrain_in_parts_gives_the_uninterrupted_encoder(duck_root, tmp_path) -> None:
    import dataclasses

    def quiet(line: str) -> None:
        pass

    cfg = PretrainConfig(width=0.25, crop=CropSpec(32, 0.6), steps=4, batch_size=2, min_visible_pixels=20, amp=False)
    data = PretextData(duck_root, "train", cfg)
    whole, parts = tmp_path / "whole.pt", tmp_path / "new" / "folder" / "parts.pt"  # folders made as needed
    assert pretrain(data, whole, cfg, log=quiet)["config"]["steps"] == 4 and not partial_path(whole).exists()
    assert pretrain(data, parts, cfg, log=quiet, stop_after=2) is None
    assert partial_path(parts).is_file() and not parts.exists()
    with pytest.raises(PvbenchError, match="unfinished pretraining run is there; --resume continues it"):
        pretrain(data, parts, cfg, log=quiet)
    with pytest.raises(PvbenchError, match="other settings or data .*lr: 0.001 there, 0.002 now"):
        pretrain(data, parts, dataclasses.replace(cfg, lr=2e-3), log=quiet, resume=True)
    summary = pretrain(data, parts, cfg, log=quiet, resume=True)
    assert not partial_path(parts).exists()
    a, b = (torch.load(p, weights_only=True)["state_dict"] for p in (whole, parts))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert summary["parts"] == [{"first_step": 1, "last_step": 2, "amp": False},
                                {"first_step": 3, "last_step": 4, "amp": False}]
    # a snapshot every checkpoint_every steps; a corrupt one is named
    assert pretrain(data, tmp_path / "c.pt", cfg, log=quiet, checkpoint_every=1, stop_after=1) is None
    partial_path(tmp_path / "c.pt").write_bytes(b"junk")
    with pytest.raises(PvbenchError, match=r"c\.pt\.partial: not a readable pretraining snapshot"):
        pretrain(data, tmp_path / "c.pt", cfg, log=quiet, resume=True)


def test_encoder_record_errors(tmp_path) -> None:
    assert encoder_record("") is None
    with pytest.raises(PvbenchError, match="not found"):
        encoder_record(str(tmp_path / "missing.pt"))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    rec = encoder_record(str(bad))
    assert rec["sha256"] and rec["name"] == str(bad)
    with pytest.raises(PvbenchError, match="not a readable encoder file"):
        load_encoder(create_model("pvnet", width=0.25).encoder, Path(rec["path"]))


def test_train_starts_from_the_encoder(duck_root, tmp_path) -> None:
    cfg = PretrainConfig(width=0.25, crop=CropSpec(32, 0.6), steps=1, batch_size=2, min_visible_pixels=20)
    enc = tmp_path / "enc.pt"
    pretrain(PretextData(duck_root, "train", cfg), enc, cfg, log=lambda line: None)
    out = tmp_path / "m"
    res = train(TrainOptions(variant="pvnet", objects=("duck",), profile="tiny", data=duck_root, out=out,
                             overrides={"steps": 1, "lr": 1e-12, "encoder": str(enc)}, progress=False))
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    state = ckpt["model"]
    enc_state = torch.load(enc, weights_only=True)["state_dict"]
    key = "layer2.0.conv1.weight"
    # one step at lr 1e-12: the encoder is (to fp16 rounding) the pretrained one
    assert torch.allclose(state[f"encoder.{key}"].float(), enc_state[key].float(), atol=1e-3)
    meta = json.loads((out / "model.json").read_text())
    assert meta["encoder"] == str(enc)
    assert res is not None


def test_pretrain_command(duck_root, tmp_path, capsys) -> None:
    from pvbench.cli import main

    out = tmp_path / "enc.pt"
    assert main(["pretrain", "--data", str(duck_root), "--steps", "2", "--batch-size", "2", "--width", "0.25",
                 "--crop", "32", "--out", str(out), "--amp", "none", "--resume"]) == 0  # nothing to resume: a new run
    state = torch.load(out, weights_only=True)
    assert state["format"] == 1 and json.loads(state["meta"])["config"]["steps"] == 2
    assert json.loads(state["meta"])["config"]["amp"] is False
    assert main(["pretrain", "--data", str(duck_root), "--steps", "0", "--out", str(out)]) != 0
    assert "--steps and --batch-size must be positive" in capsys.readouterr().err


def test_pretrain_records_its_data_without_this_machines_paths(tmp_path, monkeypatch) -> None:
    from pvbench.commands.pretrain import source_label

    ws, here, elsewhere = tmp_path / "ws", tmp_path / "project", tmp_path / "other" / "set"
    for d in (ws / "datasets" / "pretrain-522", here / "data" / "mine", elsewhere):
        d.mkdir(parents=True)
    monkeypatch.setenv("PVBENCH_WORKSPACE", str(ws))
    monkeypatch.chdir(here)
    assert source_label(ws / "datasets" / "pretrain-522") == "$PVBENCH_WORKSPACE/datasets/pretrain-522"
    assert source_label(Path("data/mine")) == "data/mine"
    assert source_label(here / "data" / "mine") == "data/mine"
    assert source_label(elsewhere) == str(elsewhere)  # outside both: as given


def test_the_packaged_encoder_fits_every_variant_of_the_cpu_profile() -> None:
    cpu = get_profile("cpu")
    assert cpu.encoder == "geometry" and cpu.object_crop == 96
    rec = encoder_record(cpu.encoder)
    assert Path(rec["path"]).stat().st_size < 10 * 2**20  # ships as a package asset
    for variant in ("pvnet", "pvnet-vc", "cos-pvnet"):
        model = create_model(variant, width=cpu.width, num_keypoints=9)
        meta = load_encoder(model.encoder, Path(rec["path"]))
        assert meta["config"]["width"] == cpu.width and len(meta["objects"]) == 8


# --- the contour fit after PnP ---------------------------------------------------------------


def test_refine_contour_scores_both_poses_from_one_network_run(crop_model, duck_root) -> None:
    from pvbench.benchmark.evaluate import evaluate

    ds = BopDataset(duck_root, "train")
    plain, refined = Predictor(crop_model, device="cpu"), Predictor(crop_model, device="cpu", refine="contour")
    assert (plain.label, refined.label, refined.label_for("plain", "none")) == ("pvnet", "pvnet:contour", "pvnet")
    sample, cam = ds.load(0, depth=False), ds.labels[0].camera
    a = {p.obj_id: p for p in plain.predict(sample.rgb, cam)}
    b = {p.obj_id: p for p in refined.predict(sample.rgb, cam)}
    for obj_id, p in b.items():
        # the same network and votes: PnP's pose is the unrefined predictor's, the rotation is kept
        assert a[obj_id].refinement is None and np.array_equal(a[obj_id].t_pnp, a[obj_id].t)
        if p.has_pose:
            assert np.allclose(p.t_pnp, a[obj_id].t) and np.allclose(p.R, a[obj_id].R)
            assert set(p.refinement) >= {"accepted", "reason", "scale", "shift_px", "inliers"}
            # a refused fit keeps PnP's translation, an accepted one moves it
            assert np.array_equal(p.t, p.t_pnp) == (not p.refinement["accepted"])
            assert p.as_dict()["refinement"] == p.refinement and len(p.as_dict()["t_pnp_m"]) == 3
    rows = evaluate(ds, DUCK, "lm", [("pvnet", "m", refined)], oracle=False, count=3, progress=False)
    by = {}
    for r in rows:
        by.setdefault(r["method"], []).append(r)
    assert set(by) == {"pvnet", "pvnet:contour"} and len(by["pvnet"]) == len(by["pvnet:contour"]) == 3
    assert all(r["refinement"] == "" for r in by["pvnet"])
    assert all(r["refinement"].startswith("contour") for r in by["pvnet:contour"] if r["pose_found"])
    for r0, r1 in zip(by["pvnet"], by["pvnet:contour"]):  # the same rotation; PnP's own row without the fit's time
        assert r0["R_est"] == r1["R_est"] and r0["pnp_ms"] <= r1["pnp_ms"]
    with pytest.raises(PvbenchError, match="unknown refine 'icp'; known: none, contour, joint"):
        Predictor(crop_model, device="cpu", refine="icp")
    with pytest.raises(PvbenchError, match="needs the two-stage pipeline"):
        Predictor(crop_model, device="cpu", refine="contour", pipeline="full")


def test_refine_joint_moves_the_rotation_and_scores_pnps_pose_beside_it(crop_model, duck_root) -> None:
    from pvbench.benchmark.evaluate import evaluate

    ds = BopDataset(duck_root, "train")
    plain, joint = Predictor(crop_model, device="cpu"), Predictor(crop_model, device="cpu", refine="joint")
    assert (joint.label, joint.label_for("plain", "none"), joint.label_for("plain", "contour")) == \
        ("pvnet:joint", "pvnet", "pvnet:contour")
    sample, cam = ds.load(0, depth=False), ds.labels[0].camera
    a = {p.obj_id: p for p in plain.predict(sample.rgb, cam)}
    for p in joint.predict(sample.rgb, cam):
        if not p.has_pose:
            continue
        assert np.allclose(p.R_pnp, a[p.obj_id].R) and np.allclose(p.t_pnp, a[p.obj_id].t)
        ref = p.refinement
        assert ref["kind"] == "joint" and {"accepted", "reason", "rotation_deg", "contour", "first", "first_ms"} <= set(ref)
        # accepted: the fit's rotation; refused: PnP's, with the contour fit's translation when that one held
        assert np.allclose(p.R, ref["R"])
        if not ref["accepted"]:
            assert np.array_equal(p.R, p.R_pnp)
        assert np.allclose(p.t, ref["t"])
        d = p.as_dict()
        assert len(d["R_pnp"]) == 3 and d["refinement"]["kind"] == "joint"
    rows = evaluate(ds, DUCK, "lm", [("pvnet", "m", joint)], oracle=False, count=3, progress=False)
    by = {}
    for r in rows:
        by.setdefault(r["method"], []).append(r)
    # one network run, three rows per target: the joint fit, its first stage (the contour fit) and PnP's pose
    assert set(by) == {"pvnet", "pvnet:contour", "pvnet:joint"} and all(len(v) == 3 for v in by.values())
    assert all(r["refinement"].startswith("joint") for r in by["pvnet:joint"] if r["pose_found"])
    assert all(r["refinement"].startswith("contour") for r in by["pvnet:contour"] if r["pose_found"])
    assert all(r["refinement"] == "" for r in by["pvnet"])
    for r0, r1, r2 in zip(by["pvnet"], by["pvnet:contour"], by["pvnet:joint"]):
        assert r0["R_est"] == r1["R_est"]  # the contour fit keeps PnP's rotation
        assert r0["pnp_ms"] <= r1["pnp_ms"] <= r2["pnp_ms"]
        if r2["refinement"] == "joint":  # an accepted joint fit turned it
            assert r2["R_est"] != r0["R_est"]


@pytest.mark.parametrize("command", ["evaluate", "predict", "bench infer"])
def test_cli_refine_choices_are_the_predictors(command: str) -> None:
    from pvbench.cli import build_parser
    from pvbench.pvnet.contour import REFINEMENTS

    words = command.split()
    parser = build_parser(words[:1])
    sub = next(a for a in parser._actions if a.dest == "command").choices[words[0]]
    for word in words[1:]:  # "bench infer": the benchmark's own parser
        sub = next(a for a in sub._actions if a.dest == "benchmark").choices[word]
    option = next(a for a in sub._actions if "--refine" in a.option_strings)
    assert tuple(option.choices) == REFINEMENTS and option.default == REFINEMENTS[0] == "none"


def test_refine_search_scores_the_joint_fit_and_its_stages_beside_it(crop_model, duck_root) -> None:
    from pvbench.benchmark.evaluate import evaluate

    ds = BopDataset(duck_root, "train")
    search = Predictor(crop_model, device="cpu", refine="search")
    assert (search.label, search.label_for("plain", "joint")) == ("pvnet:search", "pvnet:joint")
    sample, cam = ds.load(0, depth=False), ds.labels[0].camera
    for p in search.predict(sample.rgb, cam):
        if not p.has_pose:
            continue
        ref = p.refinement
        assert ref["kind"] == "search" and {"accepted", "chosen", "score", "joint", "joint_ms", "first"} <= set(ref)
        assert np.allclose(p.R, ref["R"]) and np.allclose(p.t, ref["t"])
        if not ref["accepted"]:  # the joint fit's pose stands
            assert np.allclose(p.R, ref["joint"]["R"]) and np.allclose(p.t, ref["joint"]["t"])
    rows = evaluate(ds, DUCK, "lm", [("pvnet", "m", search)], oracle=False, count=2, progress=False)
    by = {}
    for r in rows:
        by.setdefault(r["method"], []).append(r)
    assert set(by) == {"pvnet", "pvnet:contour", "pvnet:joint", "pvnet:search"} and all(len(v) == 2 for v in by.values())
    assert all(r["refinement"].startswith("search") for r in by["pvnet:search"] if r["pose_found"])
    assert all(r["refinement"].startswith("joint") for r in by["pvnet:joint"] if r["pose_found"])
    for r1, r2, r3 in zip(by["pvnet:contour"], by["pvnet:joint"], by["pvnet:search"]):
        assert r1["pnp_ms"] <= r2["pnp_ms"] <= r3["pnp_ms"]
        if r3["refinement"].startswith("search: kept the joint fit"):
            assert r3["R_est"] == r2["R_est"] and r3["t_est_m"] == r2["t_est_m"]
